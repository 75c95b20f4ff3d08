"""Latency and optimality of one gradient-MPC control step (docs/method.md §6) vs MPPI, IPOPT.

    python eval/bench_mpc.py [--steps 50] [--dtype float32] [--frozen] [--no-casadi]
                             [--no-compile] [--no-sequential] [--adam-iterations 500]
                             [--batch 25] [--out eval/results/bench_mpc.json]

Paper settings: B = 1 episode, H = 20, D = 2, Q = 0.2, R = 0.6, Q_H = 17, the shipped RBF
identifier (adaptive: updated after every step; ``--frozen`` keeps its pretrained weights)
and the actuator limits of ``ControlLimits`` (motor angle given, so the motor range is kept).
Everything runs on one CPU thread (``torch.set_num_threads(1)``), as the paper's table.

A closed loop of ``--steps`` control steps (at most 199) tracks the start of the horizontal
oval (200 points) on the simulated plant (``I2RISPlant.pretrained()``, seeded noise,
measurement feedback, the paper's held target). Every solver solves the *same* problem at
every step (same state, target, motor angle and identifier weights), each warm-started from
its own previous solution, in an order that rotates from step to step; the plant is driven
by GradientMPC (L-BFGS, eager). Solvers:

* GradientMPC L-BFGS with the parallel line search (the default, docs/method.md §6) and
  with the sequential backtracking search (``parallel_line_search=False``, unless
  ``--no-sequential``), each eager and compiled (unless ``--no-compile``); compiled, also
  with the value and gradient at every trial (``trial_gradients="all"``; the default
  evaluates the trials forward only),
  with one iteration per compiled call and without direct calls of its kept traces
  (``Precompiled.direct = False``, docs/method.md §5); and Adam (eager);
* MPPI, paper preset (M = 20, lambda = 0.01, sigma = 0.005, random walk), eager and compiled;
* CasADi + IPOPT on the same identifier written symbolically from its buffers (exact
  Hessian, warm-started from the shifted previous solution, ``print_level 0``), unless
  ``--no-casadi``.

Each solver's returned sequence is scored by the same torch cost function in float64, so the
comparison is fair: per solver the median / mean / p90 µs per control step, mean iterations,
mean cost and the relative gap to IPOPT's cost at the same step. The first solve of every
solver (compilation, IPOPT set-up) is a warm-up outside the statistics. Prints a Markdown
table and the MPC / MPPI time ratios, writes JSON.

``--batch B`` (default 25, 0: off) also times one call of the compiled parallel L-BFGS on
``B`` episodes at once (every step's problem with ``B`` fixed target offsets of up to ±1°,
each episode warm-started from its own solution) and reports it against the B = 1 time of
the same solver at the same steps, beside the same batched solves without direct calls
(the two alternate which goes first at every step), and a floor of that batched solve: its
line search's trial values alone (one compiled graph, forward only, less the fixed cost of a
call) times the slowest row's mean iteration count.
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "bench_mpc.json"
H, Q, R, QH = 20, 0.2, 0.6, 17.0
REF_POINTS = 200  # points of the horizontal oval; step k targets point k + 1
MAX_STEPS = REF_POINTS - 1


def _one_op(x: torch.Tensor) -> torch.Tensor:
    return x + 1.0


def _median_call_us(fn: Callable[..., Any], *args: Any, repeats: int) -> float:
    """Median µs of ``fn(*args)`` under ``no_grad``, after three calls that compile or load."""
    times = []
    with torch.no_grad():
        for _ in range(max(repeats, 1) + 3):
            t0 = time.perf_counter()
            fn(*args)
            times.append(time.perf_counter() - t0)
    return float(np.median(times[3:]) * 1e6)


def trial_values_us(ctrl: Any, x: torch.Tensor, targets: torch.Tensor,
                    repeats: int = 400) -> tuple[float, float]:
    """Median µs of the line search's trial values alone at ``ctrl``'s batch, and of a call.

    Every iteration of the parallel L-BFGS evaluates ``len(PARALLEL_STEPS)`` trial points per
    row, of every row, active or not, forward only (``trial_gradients: auto``), on the
    relaxation's map in every solve's first run (which ignores ``theta``). Here they are one
    compiled graph of the controller's own ``_row_values`` with its compile settings, on
    random points (the arithmetic does not depend on their values). The second number is a
    one-operation graph called the same way: the fixed cost of a call, which the solver's
    block graph pays once per ``iterations_per_call`` iterations. (trial values − call) times
    the slowest row's mean iteration count is a floor of the batched solve: no batch
    iteration does less (docs/benchmarks.md, MPC batching).

    Args:
        ctrl: a compiled ``GradientMPC`` that has solved at this batch size.
        x: ``(B, D)`` states. targets: ``(B, H, D)``.
    """
    from i2ris_torch.control.compiled import CompiledFunction
    from i2ris_torch.control.optim import PARALLEL_STEPS

    B, D = x.shape
    H = ctrl.horizon
    # The solver's own rule for rows per DoF (a joint cost optimises one row per episode).
    per_dof = bool(ctrl.cfg.per_dof) and not ctrl._joint_cost(x, ctrl._nominal(x), targets)
    rows, n = (B * D, H) if per_dof else (B, H * D)
    fn = CompiledFunction(ctrl._row_values, "bench_mpc trial values",
                          share_with=ctrl._block_fn)
    one = CompiledFunction(_one_op, "bench_mpc call", share_with=ctrl._block_fn)
    Xt = 0.01 * torch.randn(rows, len(PARALLEL_STEPS), n,
                            generator=torch.Generator().manual_seed(1), dtype=x.dtype)
    Xt = Xt.to(x.device)
    trials = _median_call_us(fn, Xt, x, targets, None, per_dof, False, repeats=repeats)
    call = _median_call_us(one, x, repeats=repeats)
    return trials, call


class TorchSolver:
    """A GradientMPC or MPPI controller behind one interface."""

    def __init__(self, name: str, make: Callable[[], Any], dtype: torch.dtype) -> None:
        self.name, self.make, self.dtype = name, make, dtype
        self.ctrl = make()
        self.gen = torch.Generator().manual_seed(0)

    def reset(self) -> None:
        self.ctrl.reset(1)
        self.gen = torch.Generator().manual_seed(0)

    def solve(self, x: torch.Tensor, target: torch.Tensor, theta: torch.Tensor,
              weights: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        dt = self.dtype
        res = self.ctrl(x.to(dt), target.to(dt), generator=self.gen, theta=theta.to(dt))
        info = {}
        if res.iterations is not None:
            info["iterations"] = float(res.iterations[0])
        if res.ess is not None:
            info["ess"] = float(res.ess.mean())
        return res.U.double(), info


class CasadiSolver:
    """IPOPT on the identifier written in CasADi: ``x+ = x + (phi(x, u)^T w) u`` per DoF with
    ``phi_i = exp(-||[(x - mu_x)/sd_x, (u - mu_u)/sd_u] - c_i||^2 / (2 s_i^2))``
    (docs/method.md §3),
    parameters ``[x0 (D), x_d (H·D), w (D·N), theta (D)]``, bounds ``|u| <= max_increment`` and
    ``motor_min <= theta + cumsum(u) <= motor_max``."""

    name = "CasADi+IPOPT"

    def __init__(self, ident, limits) -> None:  # noqa: ANN001
        import casadi as ca

        self.ca = ca
        model = ident.model  # the RBF structure; the episode weights are a parameter
        D, N = model.num_dofs, model.num_basis
        # The torch features exp(-(dx^2 + du^2)) with dx = x_shift + x·x_scale (rbf.py).
        xs, xc = model._x_shift.double().numpy(), model._x_scale.double().numpy()
        us, uc = model._u_shift.double().numpy(), model._u_scale.double().numpy()
        self.D, self.N, self.limits = D, N, limits
        U = ca.SX.sym("U", H * D)
        x0, xd = ca.SX.sym("x0", D), ca.SX.sym("xd", H * D)
        w, th = ca.SX.sym("w", D * N), ca.SX.sym("th", D)
        u_s, x_s = ca.SX.sym("u_s"), ca.SX.sym("x_s")
        J, g, fhat = 0, [], []
        for d in range(D):
            phi = [ca.exp(-((xs[d, i] + x_s * xc[d, i]) ** 2 + (us[d, i] + u_s * uc[d, i]) ** 2))
                   for i in range(N)]
            wd = ca.SX.sym("wd", N)
            fhat.append(ca.Function(f"f{d}", [x_s, u_s, wd], [sum(wd[i] * phi[i]
                                                                  for i in range(N))]))
        for d in range(D):
            x, angle = x0[d], th[d]
            wd = w[d * N:(d + 1) * N]
            for k in range(H):
                u = U[k * D + d]
                x = x + fhat[d](x, u, wd) * u
                J += Q * (x - xd[k * D + d]) ** 2 + R * u ** 2
                angle = angle + u
                g.append(angle)
            J += QH * (x - xd[(H - 1) * D + d]) ** 2
        self.fhat = fhat
        nlp = {"x": U, "p": ca.vertcat(x0, xd, w, th), "f": J, "g": ca.vertcat(*g)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.tol": 1e-10, "ipopt.max_iter": 500}
        self.solver = ca.nlpsol("mpc", "ipopt", nlp, opts)
        a = limits.max_increment
        self.lbx, self.ubx = -a * np.ones(H * D), a * np.ones(H * D)
        self.reset()

    def reset(self) -> None:
        self.warm = np.zeros(H * self.D)

    def model_error(self, ident, x: torch.Tensor, u: torch.Tensor) -> float:  # noqa: ANN001
        """Largest |CasADi f_hat - torch f_hat| over the given points (``(n, D)`` each)."""
        torch_f = ident.f_hat(x, u).detach().numpy()
        w = ident.weights[0].double().numpy()
        err = 0.0
        for d in range(self.D):
            for j in range(x.shape[0]):
                v = float(self.fhat[d](float(x[j, d]), float(u[j, d]), w[d]))
                err = max(err, abs(v - torch_f[j, d]))
        return err

    def solve(self, x: torch.Tensor, target: torch.Tensor, theta: torch.Tensor,
              weights: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        D, lim = self.D, self.limits
        xd = np.tile(target.double().numpy().reshape(1, D), (H, 1)).ravel()
        p = np.concatenate([x.double().numpy().ravel(), xd,
                            weights.double().numpy().ravel(), theta.double().numpy().ravel()])
        sol = self.solver(x0=self.warm, p=p, lbx=self.lbx, ubx=self.ubx,
                          lbg=lim.motor_min * np.ones(H * D), ubg=lim.motor_max * np.ones(H * D))
        U = np.asarray(sol["x"]).ravel()
        # Warm start of the next step: shifted left, last increment repeated (as GradientMPC).
        Uk = U.reshape(H, D)
        self.warm = np.concatenate([Uk[1:], Uk[-1:]]).ravel()
        stats = self.solver.stats()
        return (torch.tensor(Uk, dtype=torch.float64).unsqueeze(0),
                {"iterations": float(stats.get("iter_count", float("nan"))),
                 "success": float(bool(stats.get("success", False)))})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    parser.add_argument("--frozen", action="store_true", help="no identifier update")
    parser.add_argument("--no-casadi", action="store_true")
    parser.add_argument("--no-compile", action="store_true", help="skip compiled solvers")
    parser.add_argument("--no-sequential", action="store_true",
                        help="skip the sequential line-search L-BFGS")
    parser.add_argument("--batch", type=int, default=25, help="batched timing (0: off)")
    parser.add_argument("--adam-iterations", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="JSON output path")
    args = parser.parse_args(argv)
    for flag, value, low in (("--steps", args.steps, 1), ("--batch", args.batch, 0),
                             ("--adam-iterations", args.adam_iterations, 1)):
        if value < low:
            print(f"error: {flag} must be >= {low}, got {value}", file=sys.stderr)
            return 2
    if args.steps > MAX_STEPS:
        # Past the last point the target would be empty and the run fail after all its work.
        print(f"error: --steps {args.steps}: at most {MAX_STEPS} (the reference has "
              f"{REF_POINTS} points, step k targets point k + 1)", file=sys.stderr)
        return 2
    if (args.batch > 0 and not args.no_compile and not args.no_casadi
            and (args.batch % 2 == 0 or args.batch == 1)):
        # The batch's gap to IPOPT is that of its middle episode, whose target offset
        # (linspace(-1, 1, B)) is 0 only for odd B >= 3: any other B gives a wrong gap.
        print(f"error: --batch {args.batch}: must be 0 or odd and >= 3 (its middle episode, "
              "at target offset 0, is scored against IPOPT; or pass --no-casadi)",
              file=sys.stderr)
        return 2
    from i2ris_torch.results import check_output_file

    try:
        # Before any measurement, so that a long run never ends in a failed write.
        path = check_output_file(args.out)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2

    from i2ris_torch.config import ControlLimits, MPCConfig, MPPIConfig
    from i2ris_torch.control.compiled import Precompiled
    from i2ris_torch.control.cost import QuadraticCost
    from i2ris_torch.control.mpc import GradientMPC
    from i2ris_torch.control.mppi import MPPI
    from i2ris_torch.models.plant import I2RISPlant
    from i2ris_torch.models.rbf import RBFIdentifier
    from i2ris_torch.trajectories import reference_trajectory

    default_threads = torch.get_num_threads()
    if default_threads != 1:
        torch.set_num_threads(1)  # the paper's one-CPU timing (only ever lowered, see bench_mppi)
    dtype = getattr(torch, args.dtype)
    cost = QuadraticCost(Q, R, QH)

    ident = RBFIdentifier.pretrained().to(dtype)
    ident.reset(1)
    ident64 = copy.deepcopy(ident).double()  # the scorer: same weights, float64
    limits = ControlLimits()  # the run's RunConfig.limits default, shared by every solver
    scorer = GradientMPC(ident64, MPCConfig(horizon=H, compile=False), cost,
                         limits=limits).double()

    def mpc(**kw: Any) -> Callable[[], GradientMPC]:
        kw.setdefault("compile", False)  # eager unless the row says compiled
        return lambda: GradientMPC(ident, MPCConfig(horizon=H, **kw), cost,
                                   limits=limits).to(dtype)

    def no_direct(make: Callable[[], GradientMPC]) -> Callable[[], GradientMPC]:
        """The controller with its kept traces always called through Dynamo's function
        (``Precompiled.direct = False``, docs/method.md §5, direct calls)."""
        def build() -> GradientMPC:
            ctrl = make()
            for fn in (ctrl._start_fn, ctrl._block_fn, ctrl._finish_fn):
                impl = fn._compiled_for("cpu")
                if isinstance(impl, Precompiled):
                    impl.direct = False
            return ctrl
        return build

    def mppi(compile_: bool) -> Callable[[], MPPI]:
        return lambda: MPPI(ident, MPPIConfig(horizon=H, compile=compile_), cost,
                            limits=limits).to(dtype)

    solvers: list[Any] = [TorchSolver("MPC L-BFGS (eager)", mpc(), dtype)]
    if not args.no_compile:
        solvers.append(TorchSolver("MPC L-BFGS (compiled)", mpc(compile=True), dtype))
        # What the default is made of: the trials forward only and the gradient at the
        # accepted point (trial_gradients auto), inductor's C++ wrapper (compile_mode auto)
        # and iterations per compiled call.
        solvers.append(TorchSolver("MPC L-BFGS (compiled, gradient at every trial)",
                                   mpc(compile=True, trial_gradients="all"), dtype))
        solvers.append(TorchSolver("MPC L-BFGS (compiled, 1 it/call)",
                                   mpc(compile=True, iterations_per_call=1), dtype))
        solvers.append(TorchSolver("MPC L-BFGS (compiled, no direct calls)",
                                   no_direct(mpc(compile=True)), dtype))
    if not args.no_sequential:
        solvers.append(TorchSolver("MPC L-BFGS sequential LS (eager)",
                                   mpc(parallel_line_search=False), dtype))
        if not args.no_compile:
            solvers.append(TorchSolver("MPC L-BFGS sequential LS (compiled)",
                                       mpc(parallel_line_search=False, compile=True), dtype))
    solvers.append(TorchSolver(f"MPC Adam {args.adam_iterations} it (eager)",
                               mpc(optimizer="adam", max_iterations=args.adam_iterations), dtype))
    solvers.append(TorchSolver("MPPI paper (eager)", mppi(False), dtype))
    if not args.no_compile:
        solvers.append(TorchSolver("MPPI paper (compiled)", mppi(True), dtype))
    casadi_err = None
    if not args.no_casadi:
        cas = CasadiSolver(ident64, limits)
        g = torch.Generator().manual_seed(1)
        pts_x = 15.0 * torch.randn(20, 2, generator=g, dtype=torch.float64)
        pts_u = 0.1 * torch.randn(20, 2, generator=g, dtype=torch.float64)
        casadi_err = cas.model_error(ident64, pts_x, pts_u)
        solvers.append(cas)

    batched = None
    if args.batch > 0 and not args.no_compile:
        ident_b = copy.deepcopy(ident)
        ident_b.reset(args.batch)
        batched = GradientMPC(ident_b, MPCConfig(horizon=H, compile=True), cost,
                              limits=limits).to(dtype)
        batched_nd = no_direct(lambda: GradientMPC(ident_b, MPCConfig(horizon=H, compile=True),
                                                   cost, limits=limits).to(dtype))()
        # Fixed per-episode target offsets in [-1, 1] deg (the same at every step).
        offsets = torch.linspace(-1.0, 1.0, args.batch, dtype=torch.float64).unsqueeze(-1) \
            * torch.tensor([[1.0, -0.5]], dtype=torch.float64)
    batch_times: list[float] = []
    batch_times_nd: list[float] = []  # the same solves without direct calls, alternated
    batch_iters: list[float] = []
    batch_cost_gap: list[float] = []  # cost of the episode at offset 0

    def solve_batch(z: torch.Tensor, target: torch.Tensor, theta: torch.Tensor) -> None:
        assert batched is not None
        Bb = args.batch
        ident_b.weights = ident.weights.expand(Bb, -1, -1).clone()
        xb, tb = z.expand(Bb, -1).to(dtype), (target + offsets).to(dtype)
        thb = theta.expand(Bb, -1).to(dtype)
        # The two alternate which goes first, so that neither always follows the other.
        for ctrl, log in ((batched, batch_times), (batched_nd, batch_times_nd))[::(
                1 if len(batch_times) % 2 == 0 else -1)]:
            t0 = time.perf_counter()
            out = ctrl(xb, tb, theta=thb)
            log.append(time.perf_counter() - t0)
            if ctrl is batched:
                res = out
        batch_iters.append(float(res.iterations.max()))
        # The episode at offset 0 (the middle one, B odd) is scored against IPOPT below.
        mid = Bb // 2
        batch_cost_gap.append(float(scorer.evaluate(z, res.U[mid:mid + 1].double(),
                                                    scorer.expand_target(z, target + offsets[
                                                        mid:mid + 1]))[0][0]))

    plant = I2RISPlant.pretrained(dtype=torch.float64)
    ref = torch.tensor(reference_trajectory("horizontal_oval", REF_POINTS), dtype=torch.float64)
    plant_gen = torch.Generator().manual_seed(args.seed)
    z = plant.reset(1, plant.motor_angle_for(ref[:1]), generator=plant_gen).measurement

    # Warm-up (compilation, IPOPT set-up) on the first problem, then fresh warm starts.
    for s in solvers:
        s.solve(z, ref[1:2], plant.theta, ident.weights[0])
        s.reset()
    if batched is not None:
        solve_batch(z, ref[1:2], plant.theta)
        batched.reset(args.batch)
        batched_nd.reset(args.batch)
        batch_times.clear(), batch_times_nd.clear(), batch_iters.clear(), batch_cost_gap.clear()

    names = [s.name for s in solvers]
    times = {n: [] for n in names}
    costs = {n: [] for n in names}
    infos: dict[str, list[dict[str, float]]] = {n: [] for n in names}
    for k in range(args.steps):
        target = ref[k + 1:k + 2]
        theta = plant.theta.clone()
        w = ident.weights[0].clone()
        ident64.weights = ident.weights.double().clone()
        u_drive = None
        # The order rotates from step to step, so that no solver always runs right after
        # the same one (after an eager solver's Python the CPU caches are cold).
        shift = k % len(solvers)
        for s in solvers[shift:] + solvers[:shift]:
            t0 = time.perf_counter()
            U, info = s.solve(z, target, theta, w)
            times[s.name].append(time.perf_counter() - t0)
            J = scorer.evaluate(z, U, scorer.expand_target(z, target))[0]
            costs[s.name].append(float(J[0]))
            infos[s.name].append(info)
            if s is solvers[0]:
                u_drive = U[:, 0]  # the plant is driven by the first solver (eager L-BFGS)
        if batched is not None:
            solve_batch(z, target, theta)
        z_next = plant.step(u_drive).measurement
        if not args.frozen:
            ident.update(z.to(dtype), u_drive.to(dtype), z_next.to(dtype))
        z = z_next

    ref_name = "CasADi+IPOPT" if not args.no_casadi else names[0]
    ref_cost = np.array(costs[ref_name])
    rows = []
    for n in names:
        t = np.array(times[n]) * 1e6
        c = np.array(costs[n])
        gap = (c - ref_cost) / np.abs(ref_cost)
        it = [i.get("iterations") for i in infos[n] if "iterations" in i]
        rows.append({
            "solver": n,
            "median_us": float(np.median(t)), "mean_us": float(t.mean()),
            "p90_us": float(np.percentile(t, 90)),
            "mean_iterations": float(np.mean(it)) if it else None,
            "us_per_iteration": float(np.median(t) / np.mean(it)) if it else None,
            "max_iterations": float(np.max(it)) if it else None,
            "mean_cost": float(c.mean()),
            "mean_rel_gap_vs_ipopt": float(gap.mean()),
            "median_rel_gap_vs_ipopt": float(np.median(gap)),
            "max_rel_gap_vs_ipopt": float(gap.max()),
            "min_rel_gap_vs_ipopt": float(gap.min()),
            "steps_gap_above_1e-4": int((gap > 1e-4).sum()),
        })
    by = {r["solver"]: r for r in rows}
    ratios = {}
    for mp in [n for n in names if n.startswith("MPC")] + ([ref_name] if not args.no_casadi
                                                           else []):
        for pp in [n for n in names if n.startswith("MPPI")]:
            ratios[f"{mp} / {pp}"] = by[mp]["median_us"] / by[pp]["median_us"]

    gap_head = "gap vs IPOPT" if not args.no_casadi else f"gap vs {ref_name}"
    head = ["solver", "median [µs]", "mean [µs]", "p90 [µs]", "mean it.", "µs / it.",
            "mean cost",
            f"mean {gap_head}", f"max {gap_head}", "steps > 1e-4"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        mi = "" if r["mean_iterations"] is None else f"{r['mean_iterations']:.1f}"
        lines.append("| " + " | ".join([
            r["solver"], f"{r['median_us']:,.0f}", f"{r['mean_us']:,.0f}", f"{r['p90_us']:,.0f}",
            mi, "" if r["us_per_iteration"] is None else f"{r['us_per_iteration']:,.0f}",
            f"{r['mean_cost']:.6g}", f"{r['mean_rel_gap_vs_ipopt']:.2e}",
            f"{r['max_rel_gap_vs_ipopt']:.2e}", str(r["steps_gap_above_1e-4"])]) + " |")
    table = "\n".join(lines)
    print(f"B = 1, H = {H}, D = 2, {args.steps} closed-loop steps, torch.set_num_threads(1), "
          f"{args.dtype}, identifier {'frozen' if args.frozen else 'adaptive'}\n")
    print(table)
    print("\nTime ratios (median per control step):")
    for k, v in ratios.items():
        print(f"  {k}: {v:.1f}x")
    batch_summary = None
    if batch_times:
        one = by["MPC L-BFGS (compiled)"]["median_us"]
        bt = np.array(batch_times) * 1e6
        batch_summary = {"B": args.batch, "median_us": float(np.median(bt)),
                         "mean_us": float(bt.mean()), "p90_us": float(np.percentile(bt, 90)),
                         "mean_iterations_max_over_episodes": float(np.mean(batch_iters)),
                         "ratio_to_B1_median": float(np.median(bt) / one),
                         "no_direct_calls_median_us": float(np.median(batch_times_nd) * 1e6)}
        # The floor: the trial values alone, as many times as the slowest row iterates.
        xb = z.expand(args.batch, -1).to(dtype).contiguous()
        tb = batched.expand_target(xb, (ref[args.steps:args.steps + 1] + offsets).to(dtype))
        trials, call = trial_values_us(batched, xb, tb.contiguous())
        floor = (trials - call) * batch_summary["mean_iterations_max_over_episodes"]
        batch_summary |= {"trial_values_us": trials, "call_us": call, "floor_us": floor,
                          "floor_to_B1_median": floor / one}
        if not args.no_casadi:  # the episode at offset 0 solves IPOPT's problem
            bgap = (np.array(batch_cost_gap) - ref_cost) / np.abs(ref_cost)
            batch_summary |= {"mean_rel_gap_vs_ipopt": float(bgap.mean()),
                              "max_rel_gap_vs_ipopt": float(bgap.max())}
        print(f"\nMPC L-BFGS (compiled), B = {args.batch} in one call: median "
              f"{batch_summary['median_us']:,.0f} µs, {batch_summary['ratio_to_B1_median']:.2f}x "
              f"its B = 1 median; mean iterations (max over episodes) "
              f"{batch_summary['mean_iterations_max_over_episodes']:.1f}; without direct "
              f"calls {batch_summary['no_direct_calls_median_us']:,.0f} µs")
        print(f"  floor: its trial values alone {trials:,.1f} µs per iteration (less "
              f"{call:,.1f} µs for a call) x "
              f"{batch_summary['mean_iterations_max_over_episodes']:.1f} iterations = "
              f"{floor:,.0f} µs, {floor / one:.2f}x its B = 1 median")
    if casadi_err is not None:
        print(f"\nCasADi vs torch identifier: max |f_hat difference| = {casadi_err:.2e} deg/rad")

    out = {
        "benchmark": "mpc_step",
        "device": "cpu",
        "device_name": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "python": platform.python_version(),
        "threads": 1,
        "default_threads": default_threads,
        "settings": {"B": 1, "H": H, "D": 2, "Q": Q, "R": R, "Q_H": QH, "dtype": args.dtype,
                     "steps": args.steps, "identifier": "frozen" if args.frozen else "adaptive",
                     "reference": "horizontal_oval (first steps + 1 points)",
                     "adam_iterations": args.adam_iterations, "seed": args.seed,
                     "limits": {"max_increment": limits.max_increment,
                                "motor_min": limits.motor_min, "motor_max": limits.motor_max},
                     "cost_scored_in": "float64, same torch QuadraticCost and identifier"},
        "casadi_model_max_abs_error": casadi_err,
        "rows": rows,
        "time_ratios": ratios,
        "batched": batch_summary,
        "per_step": {"cost": costs, "us": {n: [t * 1e6 for t in times[n]] for n in names}},
        "table_markdown": table,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"\nwrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        sys.exit(130)
    except (ImportError, FileNotFoundError, ValueError, RuntimeError) as err:
        print(f"error: {type(err).__name__}: {err}", file=sys.stderr)
        sys.exit(1)
