"""Run-to-run determinism of compiled graphs on CPU (docs/method.md §11, trap 15).

    python eval/check_determinism.py [--calls 200] [--batch 5] [--horizon 10]
                                     [--config configs/tuned.yaml]
                                     [--trial-gradients auto] [--processes 0]
                                     [--out eval/results/determinism.json]
    python eval/check_determinism.py --config configs/realistic.yaml --experiment 6
                                     [--experiment-steps 1]

Calls each compiled function ``--calls`` times on the same inputs, with a few allocations
of varying size in between (so that inductor's buffers land at other addresses), and counts
the distinct results bit for bit. A deterministic graph gives 1. Cases:

* ``pattern``: the gradient of ``sum(sin(diff(P, prepend=0)) · W)`` for ``P (B, 1, H, 2)``,
  the sine map of the gradient MPC in its smallest form, compiled with inductor's defaults
  and with ``cpp.enable_loop_tail_vec`` off;
* ``pattern, rolled``: the same with ``diff`` written as ``P - where(k > 0, roll(P), 0)``
  (``control/mpc.py``, what the MPC uses);
* ``mpc_start``: the gradient MPC's compiled start graph (value and gradient of the warm and
  hold starts) on the identifier of ``--config`` (its ``rbf`` section, e.g. 15 basis
  functions for ``tuned.yaml``; the shipped 10-basis identifier without it), with the motor
  angle ``theta`` (the exact map, what the experiments run) and without it (the
  increment-only map ``u = a·sin(v)``);
* ``mpc_solve``: a whole compiled solve (start, iteration blocks, finish) from the same
  reset state, with and without ``theta``; and with ``theta`` at the edges of the motor
  range (every other episode 0.02 rad inside ``motor_max``, the others inside
  ``motor_min``), where the relaxation's solution leaves the range and the exact map's two
  further starts and their blocks run (docs/method.md §6, motor range; the table says in
  how many calls they ran);
* ``mppi_step``: one compiled MPPI step from the same reset state and generator seed, with
  ``--config``'s MPPI settings (the paper preset without it).

``--trial-gradients`` sets the MPC's ``trial_gradients``. ``--processes K`` also runs the
first ``mpc_solve`` with ``theta`` once in each of ``K`` fresh Python processes: within one
process an over-read of a stack buffer can meet the same bytes at every call, so a count of
1 over calls does not rule out results that change from process to process (seen with
``--batch 1 --trial-gradients accepted``, docs/method.md §11, trap 15).

``--experiment K`` (``K >= 2``, with ``--config``) runs none of the cases above, and the flags
other than ``--config``, ``--experiment-steps`` and ``--out`` do not apply to it. It runs the
experiment's own batched closed loop instead, each controller of the config for its first
``--experiment-steps`` steps on the config's first seed (the inputs, batch size and graphs of
``eval/run.py`` with one torch thread), once in each of ``K`` fresh processes, and counts the
distinct controls per controller and the episodes whose controls differed (default output
``eval/results/determinism_experiment.json``). Synthetic inputs can miss an over-read that
the experiment meets: ``realistic.yaml``'s batch of 85 once gave its last episode a different
first MPC control in every process while the cases above gave 1.

For the cases:

Every input lies in a buffer followed by zeros at even calls and by 1e6 at odd ones (what
an over-read of the input meets). Over-reads of inductor's own buffers meet whatever lies
next to them, so a count above 1 proves the nondeterminism and a count of 1 only bounds it.

Everything runs on one thread. Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import platform
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from i2ris_torch.config import RunConfig

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "determinism.json"
#: ``--out`` of ``--experiment`` runs (not the synthetic cases' file).
DEFAULT_EXPERIMENT_OUT = DEFAULT_OUT.with_name("determinism_experiment.json")
#: Seconds a child run of ``--experiment`` may take (an empty compile cache included).
CHILD_TIMEOUT_S = 3600


def identifier(cfg: Any, batch: int) -> Any:
    """The cases' identifier: ``cfg``'s (its ``rbf`` section) or the shipped one, reset for
    ``batch`` episodes from a fixed seed. With ``rbf.init: random`` (paper.yaml's
    w0 ~ N(0, I)) an unseeded reset drew other weights in every process, so ``--processes``
    compared different problems (4 distinct results of 4 for paper.yaml, found 2026-12-24)."""
    from i2ris_torch.models.rbf import RBFIdentifier

    if cfg is None:
        ident = RBFIdentifier.pretrained().float()
    else:
        from i2ris_torch.factory import build_model

        ident = RBFIdentifier(build_model(cfg), cfg.kalman, cfg.rbf.init, cfg.noise).float()
    ident.reset(batch, generator=torch.Generator().manual_seed(2))
    return ident


def padded(t: torch.Tensor, fill: float) -> torch.Tensor:
    """``t``'s values in a buffer followed by 64 elements of ``fill`` (what an over-read of
    ``t`` meets)."""
    big = torch.full((t.numel() + 64,), fill, dtype=t.dtype)
    view = big[:t.numel()].view(t.shape)
    view.copy_(t)
    return view


def distinct(fn: Callable[[int], torch.Tensor], calls: int) -> int:
    """Distinct results (bit for bit) of ``fn(i)`` over calls ``i = 0 .. calls - 1``."""
    seen = set()
    for i in range(calls):
        # Live allocations of varying size move the buffers of the next call, and freed
        # blocks that hold large values (where a vector cos takes its other path) are what
        # an over-read may find next to them.
        junk = [torch.empty(1000 * (1 + i % 7)).fill_(float(i)) for _ in range(3)]
        freed = [torch.full((16 * (1 + (i + j) % 9),), 1e6) for j in range(8)]
        del freed
        seen.add(hashlib.sha1(fn(i).numpy().tobytes()).hexdigest())
        del junk
    return len(seen)


def machine_header(benchmark: str) -> dict[str, Any]:
    """The first keys of a result file: what was measured, with which torch, Python and CPU."""
    return {"benchmark": benchmark, "torch": torch.__version__,
            "python": platform.python_version(),
            "device_name": platform.processor() or platform.machine(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "threads": 1}


def write_result(path: Path, out: dict[str, Any]) -> None:
    """Write ``out`` as JSON to ``path`` (its folder made) and say so on stderr."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    print(f"\nwrote {path}", file=sys.stderr)


class _Stop(Exception):
    """Raised by the step callback to end the closed loop after the steps asked for."""


def experiment_hashes(cfg: RunConfig, index: int, steps: int) -> dict[str, str]:
    """Per episode ``"reference/repeat"``: a hash of the controls controller ``index`` of
    ``cfg`` gave in the first ``steps`` steps of the experiment's batched loop (first seed)."""
    from i2ris_torch.experiment import BatchRunner

    runner = BatchRunner(cfg)
    controls: list[torch.Tensor] = []
    hook = runner.loop_parts(index).controller.register_forward_hook(
        lambda _module, _args, out: controls.append(out.u.detach().clone()))

    def on_step(k: int) -> None:
        if k + 1 >= steps:
            raise _Stop

    try:
        runner.run(index, cfg.experiment.seeds[0], on_step)
    except _Stop:
        pass
    finally:
        hook.remove()
    if len(controls) < steps:
        raise RuntimeError(f"--experiment: the loop ended after {len(controls)} of {steps} "
                           "steps")
    U = torch.stack(controls[:steps], 1)  # (B, steps, D)
    return {f"{ref}/{rep}": hashlib.sha1(U[b].cpu().numpy().tobytes()).hexdigest()[:16]
            for b, (ref, rep) in enumerate(runner.layout)}


def write_experiment(cfg: RunConfig, args: argparse.Namespace, path: Path) -> int:
    """``--experiment K``: each controller's first steps in ``K`` fresh processes; table and
    JSON (module docstring)."""
    rows: list[dict[str, Any]] = []
    for index, spec in enumerate(cfg.experiment.controllers):
        child = [sys.executable, str(Path(__file__).resolve()), "--config", args.config,
                 "--experiment-steps", str(args.experiment_steps),
                 "--child-experiment", str(index)]
        runs, error = [], None
        for _ in range(args.experiment):
            try:
                done = subprocess.run(child, capture_output=True, text=True, check=False,
                                      timeout=CHILD_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                error = f"a child run took more than {CHILD_TIMEOUT_S} s"
                break
            if done.returncode != 0:
                error = (done.stderr.strip().splitlines() or ["no output"])[-1]
                break
            runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
        if error is not None:  # the other controllers' rows are still measured and written
            rows.append({"controller": spec.name, "type": spec.type, "error": error,
                         "of": f"{len(runs)} of {args.experiment} processes finished"})
            continue
        episodes = list(runs[0])
        differ = [e for e in episodes if len({r[e] for r in runs}) > 1]
        whole = {hashlib.sha1(json.dumps(r, sort_keys=True).encode()).hexdigest() for r in runs}
        rows.append({"controller": spec.name, "type": spec.type, "episodes": len(episodes),
                     "distinct": len(whole), "of": f"{args.experiment} processes",
                     "episodes_that_differ": differ,
                     "most_distinct_in_one_episode": max(
                         (len({r[e] for r in runs}) for e in episodes), default=1)})
    lines = ["| controller | episodes | distinct results | episodes that differ |",
             "|---|---|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['controller']} | | failed ({r['of']}): {r['error']} | |")
            continue
        differ = r["episodes_that_differ"]
        named = ", ".join(differ[:5]) + (", ..." if len(differ) > 5 else "")
        lines.append(f"| {r['controller']} | {r['episodes']} | {r['distinct']} of {r['of']} | "
                     f"{len(differ)}{': ' + named if named else ''} |")
    table = "\n".join(lines)
    print(f"{cfg.name}: the first {args.experiment_steps} closed-loop step(s) of every "
          f"controller, seed {cfg.experiment.seeds[0]}, one fresh process per run, "
          f"torch.set_num_threads(1), torch {torch.__version__}\n")
    print(table)
    write_result(path, {**machine_header("determinism_experiment"),
                        "settings": {"config": args.config, "processes": args.experiment,
                                     "steps": args.experiment_steps,
                                     "seed": cfg.experiment.seeds[0]},
                        "rows": rows, "table_markdown": table})
    failed = [r["controller"] for r in rows if "error" in r]
    if failed:
        print(f"error: --experiment: the child runs of {', '.join(failed)} failed (the "
              "table says why)", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=200)
    parser.add_argument("--batch", type=int, default=5)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--config", default=None, help="run config whose identifier to use")
    parser.add_argument("--trial-gradients", choices=("auto", "accepted", "all"),
                        default="auto", help="the MPC's trial_gradients")
    parser.add_argument("--processes", type=int, default=0,
                        help="fresh processes for the first solve with theta (0: off)")
    parser.add_argument("--out", default=None,
                        help=f"JSON output path (default {DEFAULT_OUT.name}, with --experiment "
                             f"{DEFAULT_EXPERIMENT_OUT.name}, both in eval/results)")
    parser.add_argument("--experiment", type=int, default=0,
                        help="fresh processes for the experiment's first steps (needs --config)")
    parser.add_argument("--experiment-steps", type=int, default=1,
                        help="closed-loop steps per process with --experiment")
    parser.add_argument("--child-solve", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--child-experiment", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    # Bad arguments: one line and exit 2, as the other eval scripts (and argparse) do.
    for name in ("calls", "batch", "horizon", "experiment_steps"):
        if getattr(args, name) < 1:
            flag = name.replace("_", "-")
            print(f"error: --{flag} {getattr(args, name)}: must be >= 1", file=sys.stderr)
            return 2
    if args.processes < 0:
        print(f"error: --processes {args.processes}: must be >= 0 (0: off)", file=sys.stderr)
        return 2
    if args.experiment < 0 or args.experiment == 1:  # one process cannot differ from itself
        print(f"error: --experiment {args.experiment}: must be 0 (off) or >= 2",
              file=sys.stderr)
        return 2
    if args.child_experiment is not None and args.config is None:
        print("error: --child-experiment needs --config", file=sys.stderr)
        return 2
    if args.experiment and args.config is None:
        print("error: --experiment needs --config (the experiment to run)", file=sys.stderr)
        return 2
    if args.out is None:
        args.out = str(DEFAULT_EXPERIMENT_OUT if args.experiment else DEFAULT_OUT)

    from i2ris_torch.config import HORIZON_LIMIT, ConfigError, MPCConfig, MPPIConfig, load_config

    if args.horizon > HORIZON_LIMIT:  # the controllers' own limit, named as the argument
        print(f"error: --horizon {args.horizon}: must be <= {HORIZON_LIMIT}", file=sys.stderr)
        return 2
    from i2ris_torch.control.cost import QuadraticCost
    from i2ris_torch.control.mpc import GradientMPC, _increments
    from i2ris_torch.control.mppi import MPPI
    from i2ris_torch.results import check_output_file

    try:
        # Before any compilation, so that a long run never ends in a failed write; a child
        # solve prints its hash and writes nothing.
        children = args.child_solve or args.child_experiment is not None
        path = None if children else check_output_file(args.out)
        # Loaded here, not after the pattern cases, so that a bad config fails before them.
        cfg = None if args.config is None else load_config(args.config)
    except ConfigError as err:
        print(f"error: --config: {err}", file=sys.stderr)  # err names the file
        return 2
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2

    if cfg is not None and (args.experiment or args.child_experiment is not None):
        steps = cfg.experiment.num_points - 1  # control steps of one episode
        if args.experiment_steps > steps:
            print(f"error: --experiment-steps {args.experiment_steps}: {args.config} has "
                  f"{steps} control steps per episode", file=sys.stderr)
            return 2
        count = len(cfg.experiment.controllers)
        if args.child_experiment is not None and not 0 <= args.child_experiment < count:
            print(f"error: --child-experiment {args.child_experiment}: must be 0 .. "
                  f"{count - 1}", file=sys.stderr)
            return 2

    torch.set_num_threads(1)
    if args.child_experiment is not None:
        assert cfg is not None
        print(json.dumps(experiment_hashes(cfg, args.child_experiment, args.experiment_steps)))
        return 0
    if args.experiment:
        assert cfg is not None and path is not None
        return write_experiment(cfg, args, path)
    B, H = args.batch, args.horizon
    g = torch.Generator().manual_seed(0)
    P = (0.05 * torch.randn(B, 1, H, 2, generator=g)).cumsum(2)
    W = torch.randn(B, 1, H, 2, generator=g)

    def objective(P: torch.Tensor, rolled: bool = False) -> torch.Tensor:
        V = (_increments(P, 2) if rolled
             else torch.diff(P, dim=2, prepend=torch.zeros_like(P[:, :, :1])))
        return (torch.sin(V) * W).sum()

    rows: list[dict[str, Any]] = []
    patterns = () if args.child_solve else (("pattern", False, True), ("pattern", False, False),
                                            ("pattern, rolled", True, True))
    for name, rolled, tail in patterns:
        grad = torch.compile(torch.func.grad(lambda P, r=rolled: objective(P, r)),
                             fullgraph=True, dynamic=False,
                             options={"cpp.enable_loop_tail_vec": tail})
        rows.append({"case": name, "setting": f"enable_loop_tail_vec={tail}",
                     "distinct": distinct(lambda i, grad=grad: grad(padded(P, 1e6 * (i % 2))),  # type: ignore[misc]
                                          args.calls)})

    mppi_cfg = MPPIConfig(compile=True) if cfg is None else dataclasses.replace(cfg.mppi,
                                                                                 compile=True)
    ident = identifier(cfg, B)
    mpc = GradientMPC(ident, MPCConfig(horizon=H, compile=True,
                                       trial_gradients=args.trial_gradients),
                      QuadraticCost(0.2, 0.6, 17.0))
    mpc.reset(B)
    x = 5.0 * torch.randn(B, 2, generator=g)
    targets = mpc.expand_target(x, x + 1.0).contiguous()
    U0 = 0.05 * torch.randn(B, H, 2, generator=g)
    theta = 0.3 * torch.randn(B, 2, generator=g)
    if args.child_solve:
        with torch.no_grad():
            U = mpc(x, x + 1.0, theta=theta).U
        print(hashlib.sha1(U.numpy().tobytes()).hexdigest())
        return 0
    with torch.no_grad():
        for label, th in (("theta given (exact map)", theta), ("theta=None", None)):
            def start(i: int, th: torch.Tensor | None = th) -> torch.Tensor:
                f = 1e6 * (i % 2)
                return mpc._start_fn(padded(U0, f), padded(x, f), padded(targets, f), th,
                                     True)[2]  # the gradient rows
            rows.append({"case": "mpc_start", "setting": label,
                         "distinct": distinct(start, args.calls)})
        target = x + 1.0
        lim = mpc.limits
        edge = torch.where(torch.arange(B).unsqueeze(1) % 2 == 0,
                           torch.full((B, 2), lim.motor_max - 0.02),
                           torch.full((B, 2), lim.motor_min + 0.02))
        for label, th in (("theta given", theta), ("theta=None", None),
                          ("theta at the range's edges", edge)):
            passes: list[bool] = []

            def solve(i: int, th: torch.Tensor | None = th,
                      passes: list[bool] = passes) -> torch.Tensor:
                mpc.reset(B)  # the same warm start at every call
                res = mpc(padded(x, 1e6 * (i % 2)), padded(target, 1e6 * (i % 2)), theta=th)
                passes.append(bool(res.extras["exact_map_rows"].any()))  # exact passes ran
                return res.U
            rows.append({"case": "mpc_solve", "setting": label,
                         "distinct": distinct(solve, args.calls),
                         "exact_passes_in": sum(passes)})
        if args.processes:
            child = [sys.executable, str(Path(__file__).resolve()), "--batch", str(B),
                     "--horizon", str(H), "--trial-gradients", args.trial_gradients,
                     "--child-solve"] + ([] if args.config is None else ["--config", args.config])
            hashes = set()
            for _ in range(args.processes):
                done = subprocess.run(child, capture_output=True, text=True, check=False)
                if done.returncode != 0:
                    last = (done.stderr.strip().splitlines() or ["no output"])[-1]
                    raise RuntimeError(f"--processes: a child solve failed: {last}")
                hashes.add(done.stdout.split()[-1])
            rows.append({"case": "mpc_solve", "setting": "theta given, first call, one per "
                         "fresh process", "distinct": len(hashes),
                         "of": f"{args.processes} processes"})
        mppi = MPPI(ident, mppi_cfg, QuadraticCost(0.2, 0.6, 17.0))
        preview = mppi.expand_target(x, target).contiguous()  # the MPPI's own horizon
        for label, th in (("theta given", theta), ("theta=None", None)):
            def step(i: int, th: torch.Tensor | None = th) -> torch.Tensor:
                mppi.reset(B)
                gen = torch.Generator().manual_seed(1)
                return mppi(padded(x, 1e6 * (i % 2)), padded(preview, 1e6 * (i % 2)),
                            generator=gen, theta=th).U
            rows.append({"case": "mppi_step",
                         "setting": f"{label}, M = {mppi_cfg.num_samples}, "
                                    f"H = {mppi_cfg.horizon}",
                         "distinct": distinct(step, args.calls)})

    lines = ["| case | setting | distinct results | exact-map passes ran in |",
             "|---|---|---|---|"]
    lines += [f"| {r['case']} | {r['setting']} | {r['distinct']} of "
              f"{r.get('of', f'{args.calls} calls')} | "
              f"{'' if 'exact_passes_in' not in r else r['exact_passes_in']} |" for r in rows]
    table = "\n".join(lines)
    print(f"B = {B}, H = {H}, N = {ident.num_basis} basis functions, MPC trial_gradients "
          f"{args.trial_gradients}, float32, "
          f"torch.set_num_threads(1), torch {torch.__version__}\n")
    print(table)
    assert path is not None  # the child solve returned above
    write_result(path, {**machine_header("determinism"),
                        "settings": {"calls": args.calls, "B": B, "H": H, "config": args.config,
                                     "num_basis": ident.num_basis,
                                     "trial_gradients": args.trial_gradients,
                                     "processes": args.processes},
                        "rows": rows, "table_markdown": table})
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        sys.exit(130)
    except (ImportError, FileNotFoundError, ValueError, RuntimeError) as err:
        print(f"error: {type(err).__name__}: {err}", file=sys.stderr)
        sys.exit(1)
