"""Latency of one MPPI control step (docs/method.md §5) against ``pytorch_mppi.MPPI``.

    python eval/bench_mppi.py [--device cpu|cuda] [--quick] [--threads 1,default]
                              [--models identifier,user_mlp] [--exact-tanh]
                              [--matvec-ab | --layout-ab | --narrow-ab | --short-ab |
                               --memplan-ab | --stack-ab | --tail-ab | --direct-ab |
                               --noise-ab]
                              [--theta]
                              [--out eval/results/bench_mppi.json]

Median µs per control step (``forward``: noise draw, sampling, rollout with the shipped RBF
identifier, cost, softmin weights, weighted mean, predicted rollout of the result, warm
start) for (B, M, H) in (1,20,20), (25,20,20), (1,1024,20), (1,4096,20), (256,256,20);
``--device cuda`` adds (4096,1024,20) and a CUDA-graph column; ``--exact-tanh`` a column
compiled with ``fast_tanh=False`` (``MPPIConfig``). Columns: ours eager
(``compile=False``), ours compiled (``compile=True``, the default; first-call compile time
beside it) and ``pytorch_mppi.MPPI`` (peer library) on the same identifier dynamics, cost
(Q (x - x_d)^2 + R u^2 per step, Q_H terminal, summed over the two DoFs: the peer handles a
joint state, nx = nu = 2) and limits. The peer plans one state at a time, so for B > 1 it
runs once per episode per step (B instances, a Python loop) and its time is the sum.
Both use Gaussian sampling around the warm-started nominal (the peer's scheme); paper
parameters otherwise (lambda = 0.01, sigma = 0.005). Every setting is measured once with
``torch.set_num_threads(1)`` and once with the default thread count, each in its own
process (fresh controllers and compiled graphs per thread count).

A last column times the model's rollout alone (the ``H`` dynamics calls on the step's
``(B, M, H, D)`` samples, compiled the same way): the part of a step that the model itself
sets, which no controller on that model can undercut.

Every case runs with two dynamics (``--models``): the shipped identifier and ``user_mlp``, a
user's own ``nn.Module`` written in this script (:class:`UserMLP`), so that the numbers show
whether a model the library has never seen stays on the fast path.

``--matvec-ab`` replaces the table by an A/B of ``MPPIConfig.inline_matvec``: the compiled
step with it on (the default) and off, and pytorch_mppi, interleaved in rounds within one
process (per thread count), so that the machine's drift falls on all three alike.
``--narrow-ab`` does the same for the narrow-product pass (``control/narrow_products.py``:
a product with at most four output columns, a model's last ``nn.Linear``, as a fused sum;
on with ``inline_matvec``, docs/method.md §5); the identifier has no matrix product, so its
rows are a control. ``--short-ab`` does the same for that pass's short products (a
product with at most four summed terms and at most 16,384 outputs, a model's first
``nn.Linear``, as fused broadcast products; the narrow products on in both).
``--memplan-ab`` does the same for the step's pooled buffers (inductor's ``memory_planning``,
which the library tries where ``num_samples · horizon <= 4096``).
``--stack-ab`` does the same for the step's stack buffers (``control/stack_buffers.py``:
intermediate buffers in arrays on the C stack, tried first where memory planning is; the
pooled buffers on both sides where the stack buffers do not apply).
``--tail-ab`` does the same for inductor's tail vectorisation in the step
(``cpp.enable_loop_tail_vec``; the library turns it off where the step runs row-major, on
where it runs samples-innermost, docs/method.md §5).
``--direct-ab`` does the same for the step's direct calls (``control/direct_call.py``: after
its first call, the kept trace's graph called straight into inductor's code instead of
through AOTAutograd's runtime wrapper and Dynamo's profiler records; the same outputs).
``--noise-ab`` does the same for the step's noise (``MPPIConfig.noise_source``: ``counter``,
the default, computes it in the step's graph from a key per episode,
``control/counter_noise.py``; ``torch`` draws it with ``torch.randn`` before the step).
``--layout-ab`` does the same for the samples-innermost states and costs
after the rollout (``mppi_step``'s ``costs_innermost``, docs/method.md §5; only cases with
``M >= 64`` and the identifier use that layout, the others compile the same step twice).
``--theta`` passes motor angles (zeros) to our step in the A/B runs, as the experiments do
(the samples are then clipped to the motor range step by step; pytorch_mppi has no motor
range, its column is unchanged).

Prints a Markdown table and writes JSON (settings, medians, compile times, targets).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "bench_mppi.json"
CPU_CASES = [(1, 20, 20), (25, 20, 20), (1, 1024, 20), (1, 4096, 20), (256, 256, 20)]
GPU_EXTRA = [(4096, 1024, 20)]
Q, R, QH = 0.2, 0.6, 17.0
LAMBDA, SIGMA, MAX_INC = 0.01, 0.005, 0.2


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _median_us(step, device: torch.device, min_reps: int, max_reps: int,  # noqa: ANN001
               min_time: float) -> tuple[float, int]:
    """Median wall time of ``step()`` [µs] over at least ``min_reps`` calls / ``min_time`` s."""
    for _ in range(2):
        step()
    _sync(device)
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < max_reps and (len(times) < min_reps or
                                     time.perf_counter() - start < min_time):
        t0 = time.perf_counter()
        step()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6, len(times)


def _identifier(batch: int, device: torch.device):  # noqa: ANN202
    from i2ris_torch.models.rbf import RBFIdentifier

    ident = RBFIdentifier.pretrained().to(device)
    ident.reset(batch)
    return ident


class UserMLP(torch.nn.Module):
    """A user's own dynamics module, written here and not in the library (the fast path must
    not depend on the shipped identifier): ``x_next = x + u · (60 + 10 g(x, u))`` with ``g`` a
    tanh MLP ``2D -> 32 -> D`` with fixed random weights (seed 0), slope ~60 °/rad like the
    robot. Parameters are ordinary ``nn.Linear`` parameters."""

    def __init__(self, dofs: int = 2, hidden: int = 32) -> None:
        super().__init__()
        torch.manual_seed(0)
        self.l1 = torch.nn.Linear(2 * dofs, hidden)
        self.l2 = torch.nn.Linear(hidden, dofs)

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        x, u = torch.broadcast_tensors(x, u)
        h = torch.tanh(self.l1(torch.cat([x / 10.0, u * 10.0], dim=-1)))
        return x + u * (60.0 + 10.0 * self.l2(h))


MODELS = ("identifier", "user_mlp")


def _dynamics(model: str, batch: int, device: torch.device) -> torch.nn.Module:
    """The model of a row: the shipped identifier (per-episode weights) or :class:`UserMLP`."""
    if model == "identifier":
        return _identifier(batch, device)
    return UserMLP().to(device)


def _inputs(batch: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    x = (5.0 * torch.randn(batch, 2, generator=g)).to(device)
    target = x + (2.0 * torch.randn(batch, 2, generator=g)).to(device)
    return x, target


def _ours_step(model: str, batch: int, samples: int, horizon: int, device: torch.device,
               compile_: bool, mode: str, fast_tanh: bool, inline_matvec: bool = True,
               theta: bool = False, inline_narrow: bool | None = None,
               inline_short: bool | None = None, memory_planning: bool | None = None,
               stack_buffers: bool | None = None,
               tail_vectorisation: bool | None = None,
               direct_calls: bool | None = None,
               counter_noise: bool = True,
               **layout: bool) -> tuple[Callable[[], Any], float, bool]:
    """Our MPPI step on the row's model as a zero-argument call, after a first call (whose
    compile time is returned) and whether it runs compiled. ``theta``: pass motor angles
    (zeros, so the motor range ``[-3.5, 3.5]`` rad is clipped step by step, as in the
    experiments). ``layout``: ``mppi_step``'s A/B switch ``costs_innermost`` (``False``: the
    layout before 2026-12-21). ``inline_narrow``: the step's ``CompiledFunction`` switch of the
    narrow-product pass (``None``: as ``inline_matvec``, the library's default);
    ``inline_short`` that of its short products (``None``: as ``inline_narrow``);
    ``memory_planning`` the step's pooled buffers and ``stack_buffers`` its stack buffers
    (``None``: the library's choice, ``mppi.uses_memory_planning``); ``tail_vectorisation``
    inductor's masked loop tails in the step (``None``: the library's choice, off where the
    step runs row-major); ``direct_calls`` whether the step's kept trace is called straight
    into inductor's code after its first call (``Precompiled.direct``; ``None``: the
    library's default, on); ``counter_noise``: the noise computed in the step from a key
    (``MPPIConfig.noise_source: counter``, the default) or drawn by ``torch.randn``
    (``torch``)."""
    from i2ris_torch.config import ControlLimits, MPPIConfig
    from i2ris_torch.control.compiled import CompiledFunction, Precompiled
    from i2ris_torch.control.cost import QuadraticCost
    from i2ris_torch.control.mppi import MPPI, mppi_step

    cfg = MPPIConfig(num_samples=samples, horizon=horizon, temperature=LAMBDA,
                     noise_std=SIGMA, sampling="gaussian", compile=compile_, compile_mode=mode,
                     fast_tanh=fast_tanh, inline_matvec=inline_matvec,
                     noise_source="counter" if counter_noise else "torch")
    ctrl = MPPI(_dynamics(model, batch, device), cfg, QuadraticCost(Q, R, QH),
                limits=ControlLimits(max_increment=MAX_INC)).to(device)
    if (layout or inline_narrow is not None or inline_short is not None
            or memory_planning is not None or stack_buffers is not None
            or tail_vectorisation is not None):
        own = ctrl._step
        ctrl._step = ctrl._step_threads = CompiledFunction(
            mppi_step, "MPPI", settings={**own.settings, **layout}, mode=own.mode,
            fast_tanh=own.fast_tanh, inline_matvec=own.inline_matvec,
            inline_narrow=inline_narrow, inline_short=inline_short,
            memory_planning=(own.memory_planning if memory_planning is None
                             else memory_planning),
            stack_buffers=own.stack_buffers if stack_buffers is None else stack_buffers,
            tail_vectorisation=(own.tail_vectorisation if tail_vectorisation is None
                                else tail_vectorisation),
            enabled=compile_)
    if direct_calls is not None and compile_:
        for fn in {ctrl._step, ctrl._step_threads}:
            impl = fn._compiled_for(device.type)
            if isinstance(impl, Precompiled):
                impl.direct = direct_calls
    x, target = _inputs(batch, device)
    angles = torch.zeros(batch, 2, device=device) if theta else None
    g = torch.Generator(device=device).manual_seed(0)
    t0 = time.perf_counter()
    ctrl(x, target, generator=g, theta=angles)
    _sync(device)
    first = time.perf_counter() - t0
    return ((lambda: ctrl(x, target, generator=g, theta=angles)), first,
            ctrl.compiled if compile_ else False)


def _ours(model: str, batch: int, samples: int, horizon: int, device: torch.device,
          compile_: bool, mode: str, fast_tanh: bool, args: argparse.Namespace
          ) -> dict[str, Any]:
    step, first, compiled = _ours_step(model, batch, samples, horizon, device, compile_, mode,
                                       fast_tanh)
    median, reps = _median_us(step, device, args.min_reps, args.max_reps, args.min_time)
    return {"us": median, "reps": reps, "first_call_s": first, "compiled": compiled}


def _floor(model: str, batch: int, samples: int, horizon: int, device: torch.device,
           args: argparse.Namespace) -> dict[str, Any]:
    """Median µs of the model's rollout alone on one step's ``(B, M, H, D)`` samples, in the
    memory layout the step uses (``samples_innermost: auto``), compiled through the same
    :class:`CompiledFunction` as the step (no noise draw, sampling, cost, weights or second
    rollout). A step cannot be faster than this: the model sets it."""
    from i2ris_torch.config import MPPIConfig
    from i2ris_torch.control.base import rollout
    from i2ris_torch.control.compiled import CompiledFunction
    from i2ris_torch.control.mppi import (
        samples_innermost_layout,
        uses_memory_planning,
        uses_samples_innermost,
    )

    dyn = _dynamics(model, batch, device)
    x, _ = _inputs(batch, device)
    g = torch.Generator().manual_seed(1)
    U = (SIGMA * torch.randn(batch, samples, horizon, 2, generator=g)).to(device)
    step_cfg = MPPIConfig(num_samples=samples, horizon=horizon)
    inner = uses_samples_innermost(step_cfg, dyn)
    if inner:
        # The layout the step hands to the model (MPPIConfig.samples_innermost: auto).
        U = samples_innermost_layout(U)
    # The step's buffer and tail settings too: stack buffers, else pooled ones, for small
    # problems (without them the floor took longer than the whole step at M = 20), and
    # scalar loop tails where the step runs row-major.
    small = uses_memory_planning(step_cfg)
    fn = CompiledFunction(rollout, f"bench-rollout-{model}", mode=step_cfg.compile_mode,
                          fast_tanh=step_cfg.fast_tanh, inline_matvec=step_cfg.inline_matvec,
                          memory_planning=small, stack_buffers=small,
                          tail_vectorisation=inner)
    with torch.no_grad():
        fn(dyn, x, U)
        median, reps = _median_us(lambda: fn(dyn, x, U), device, args.min_reps,
                                  args.max_reps, args.min_time)
    return {"us": median, "reps": reps, "compiled": fn.compiled}


def _peer_step(model: str, batch: int, samples: int, horizon: int, device: torch.device
               ) -> Callable[[], None]:
    """``pytorch_mppi``'s step for the row's B episodes (one controller each, a Python loop)."""
    import pytorch_mppi

    # Every episode has the same weights (pretrained identifier, or the user's module).
    dyn = _dynamics(model, 1, device)
    x, target = _inputs(batch, device)

    def make(xd: torch.Tensor) -> Any:
        def dynamics(s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:  # (K, 2)
            if model == "identifier":
                return dyn(s.unsqueeze(0), a.unsqueeze(0))[0]
            return dyn(s, a)

        def running_cost(s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            return Q * (s - xd).square().sum(-1) + R * a.square().sum(-1)

        def terminal_cost(s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
            return QH * (s[..., -1, :] - xd).square().sum(-1)

        return pytorch_mppi.MPPI(
            dynamics, running_cost, nx=2,
            noise_sigma=SIGMA**2 * torch.eye(2, device=device), num_samples=samples,
            horizon=horizon, device=device, lambda_=LAMBDA, terminal_state_cost=terminal_cost,
            u_min=torch.full((2,), -MAX_INC, device=device),
            u_max=torch.full((2,), MAX_INC, device=device),
            U_init=torch.zeros(horizon, 2, device=device),
        )

    ctrls = [make(target[b]) for b in range(batch)]

    def step() -> None:
        with torch.no_grad():
            for b, c in enumerate(ctrls):
                c.command(x[b])

    return step


def _peer(model: str, batch: int, samples: int, horizon: int, device: torch.device,
          args: argparse.Namespace) -> dict[str, Any]:
    step = _peer_step(model, batch, samples, horizon, device)
    median, reps = _median_us(step, device, max(1, args.min_reps // max(1, batch // 8)),
                              args.max_reps, args.min_time)
    return {"us": median, "reps": reps}


#: The A/B runs (``--<kind>-ab``): the table's label and the ``_ours_step`` keyword switched.
AB_KINDS = {"matvec": ("inline_matvec", "inline_matvec"),
            "layout": ("costs innermost", "costs_innermost"),
            "narrow": ("narrow products", "inline_narrow"),
            "short": ("short products", "inline_short"),
            "memplan": ("memory planning", "memory_planning"),
            "stack": ("stack buffers", "stack_buffers"),
            "tail": ("tail vectorisation", "tail_vectorisation"),
            "direct": ("direct calls", "direct_calls"),
            "noise": ("counter noise", "counter_noise")}
#: ``_ours_step`` keywords held fixed on both sides of an A/B: the narrow products alone, as
#: measured before the short products existed.
AB_FIXED: dict[str, dict[str, bool]] = {"narrow": {"inline_short": False}}


def _ab(kind: str, n_threads: int, cases: list[tuple[int, ...]], device: torch.device,
        args: argparse.Namespace) -> list[dict[str, Any]]:
    """``--matvec-ab`` / ``--layout-ab`` / ``--narrow-ab`` / ``--short-ab`` / ``--memplan-ab`` /
    ``--stack-ab`` / ``--tail-ab`` / ``--direct-ab``:
    the compiled step with the switch on and off (the default is on, except ``tail``: off
    where the step runs row-major), and pytorch_mppi,
    interleaved: rounds of ~0.1 s blocks of each in turn, each round starting with the next
    of the three (so that none always follows pytorch_mppi's blocks), so that the machine's
    drift over minutes falls on all three alike. Medians over all calls.
    ``matvec``: ``MPPIConfig.inline_matvec``; ``layout``: ``mppi_step``'s ``costs_innermost``
    (the states and costs after a samples-innermost rollout kept ``M``-contiguous);
    ``narrow``: the narrow-product pass alone (``inline_narrow`` of the step's
    ``CompiledFunction``, one-row products inlined and short products off in both);
    ``short``: its short products (``inline_short``, the narrow products on in both);
    ``memplan``: the step's pooled buffers (``memory_planning`` of its ``CompiledFunction``,
    on and off whatever the problem's size); ``stack``: the step's stack buffers
    (``stack_buffers`` of its ``CompiledFunction``, on and off whatever the size; pooled buffers
    as the library chooses on both sides); ``tail``: inductor's masked loop tails in the step
    (``tail_vectorisation`` of its ``CompiledFunction``, on and off whatever the layout);
    ``direct``: the direct calls of the step's kept trace (``Precompiled.direct``);
    ``noise``: the step's noise, computed in its graph from a key
    (``MPPIConfig.noise_source: counter``) or drawn by ``torch.randn`` before it (``torch``)."""
    keyword = AB_KINDS[kind][1]
    rows = []
    rounds = 3 if args.quick else 12
    for model in args.models:
        for B, M, H in cases:
            theta = args.theta
            fixed = AB_FIXED.get(kind, {})
            on, first_on, comp_on = _ours_step(model, B, M, H, device, True, "auto", True,
                                               theta=theta, **fixed, **{keyword: True})
            off, first_off, comp_off = _ours_step(model, B, M, H, device, True, "auto", True,
                                                  theta=theta, **fixed, **{keyword: False})
            fns: dict[str, Callable[[], Any]] = {f"{kind}_on": on, f"{kind}_off": off}
            if not args.no_peer:
                fns["pytorch_mppi"] = _peer_step(model, B, M, H, device)
            block: dict[str, int] = {}
            for name, fn in fns.items():
                fn()
                t0 = time.perf_counter()
                fn()
                _sync(device)
                block[name] = max(2, int(0.1 / max(time.perf_counter() - t0, 1e-6)))
            times: dict[str, list[float]] = {name: [] for name in fns}
            names = list(fns)
            for r in range(rounds):
                # Each round starts with the next of them: a step right after pytorch_mppi's
                # (whose ~1 s calls at (256, 256, 20) leave the caches and the heap to it) ran
                # 1.3-1.6x slower there, and that must not always fall on the same one.
                for name in names[r % len(names):] + names[:r % len(names)]:
                    fn = fns[name]
                    for _ in range(block[name]):
                        t0 = time.perf_counter()
                        fn()
                        _sync(device)
                        times[name].append(time.perf_counter() - t0)
            row: dict[str, Any] = {"model": model, "threads": n_threads, "B": B, "M": M,
                                   "H": H, "theta": theta,
                                   "first_call_s": {"on": first_on, "off": first_off},
                                   "compiled": comp_on and comp_off}
            for name, ts in times.items():
                row[name] = {"us": statistics.median(ts) * 1e6, "reps": len(ts)}
            rows.append(row)
            print(f"done {kind} A/B {model} threads={n_threads} B={B} M={M} H={H}",
                  file=sys.stderr, flush=True)
    return rows


def _ab_table(kind: str, rows: list[dict[str, Any]]) -> str:
    label = AB_KINDS[kind][0]
    head = ["model", "threads", "B", "M", "H", f"{label} on [µs]", "off [µs]", "off / on",
            "pytorch_mppi [µs]", "speed-up on", "speed-up off"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        on, off = r[f"{kind}_on"]["us"], r[f"{kind}_off"]["us"]
        peer = r["pytorch_mppi"]["us"] if "pytorch_mppi" in r else None
        lines.append("| " + " | ".join([
            r["model"], str(r["threads"]), str(r["B"]), str(r["M"]), str(r["H"]),
            _fmt(on) + ("" if r["compiled"] else " (eager!)"), _fmt(off), f"{off / on:.2f}",
            _fmt(peer), f"{peer / on:.1f}x" if peer else "n/a",
            f"{peer / off:.1f}x" if peer else "n/a"]) + " |")
    return "\n".join(lines)


def _measure(n_threads: int, cases: list[tuple[int, ...]],
             modes: list[tuple[str, bool, str, bool]],
             device: torch.device, args: argparse.Namespace) -> list[dict[str, Any]]:
    rows = []
    for model in args.models:
        for B, M, H in cases:
            row: dict[str, Any] = {"model": model, "threads": n_threads, "B": B, "M": M, "H": H}
            for name, comp, mode, fast_tanh in modes:
                row[name] = _ours(model, B, M, H, device, comp, mode, fast_tanh, args)
            row["rollout_alone"] = _floor(model, B, M, H, device, args)
            big_peer = device.type == "cuda" and B > 256
            row["pytorch_mppi"] = (None if args.no_peer or big_peer
                                   else _peer(model, B, M, H, device, args))
            rows.append(row)
            print(f"done {model} threads={n_threads} B={B} M={M} H={H}", file=sys.stderr,
                  flush=True)
    return rows


def _fmt(v: float | None) -> str:
    if v is None:
        return "n/a"
    return f"{v:,.0f}" if v >= 100 else f"{v:.1f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--quick", action="store_true", help="few repetitions (smoke run)")
    parser.add_argument("--threads", default="1,default",
                        help="comma list of thread counts; 'default' = torch's default")
    parser.add_argument("--cases", default=None,
                        help="override the cases, e.g. '1x20x20,1x4096x20' (BxMxH)")
    parser.add_argument("--no-peer", action="store_true", help="skip pytorch_mppi")
    parser.add_argument("--exact-tanh", action="store_true",
                        help="add a column compiled with fast_tanh=False (Sleef's tanh)")
    parser.add_argument("--matvec-ab", action="store_true",
                        help="instead of the table: the compiled step with inline_matvec on and "
                             "off and pytorch_mppi, interleaved in one process")
    parser.add_argument("--theta", action="store_true",
                        help="A/B runs: pass motor angles to our step (the experiments' case)")
    parser.add_argument("--narrow-ab", action="store_true",
                        help="A/B of the narrow-product pass (see the module docstring)")
    parser.add_argument("--short-ab", action="store_true",
                        help="A/B of the narrow-product pass's short products (module docstring)")
    parser.add_argument("--memplan-ab", action="store_true",
                        help="A/B of the step's pooled buffers (inductor's memory_planning)")
    parser.add_argument("--stack-ab", action="store_true",
                        help="A/B of the step's stack buffers (control/stack_buffers.py)")
    parser.add_argument("--tail-ab", action="store_true",
                        help="A/B of inductor's tail vectorisation in the step (module docstring)")
    parser.add_argument("--direct-ab", action="store_true",
                        help="A/B of the step's direct calls (control/direct_call.py)")
    parser.add_argument("--noise-ab", action="store_true",
                        help="A/B of the noise computed in the step from a key "
                             "(MPPIConfig.noise_source: counter) against torch.randn (torch)")
    parser.add_argument("--layout-ab", action="store_true",
                        help="instead of the table: the compiled step with the samples-innermost "
                             "states and costs on and off and pytorch_mppi, interleaved")
    parser.add_argument("--models", default=",".join(MODELS),
                        help="comma list of dynamics: 'identifier' (the shipped RBF identifier) "
                             "and/or 'user_mlp' (a user's own nn.Module, defined here)")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help="JSON output path")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.min_reps, args.max_reps, args.min_time = (5, 30, 0.2) if args.quick else (20, 300, 1.0)
    args.models = [m for m in args.models.split(",") if m]
    unknown = [m for m in args.models if m not in MODELS]
    if unknown or not args.models:
        print(f"error: --models must be a comma list of {', '.join(MODELS)}, got "
              f"{unknown or 'nothing'}", file=sys.stderr)
        return 2
    kinds = [k for k in AB_KINDS if getattr(args, f"{k}_ab")]
    if len(kinds) > 1:
        print("error: the --*-ab runs are separate runs; pass one",
              file=sys.stderr)
        return 2
    ab = kinds[0] if kinds else ""

    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print("error: --device cuda but torch.cuda.is_available() is False", file=sys.stderr)
        return 2
    default_threads = torch.get_num_threads()
    try:
        threads = [default_threads if t == "default" else int(t)
                   for t in args.threads.split(",")]
    except ValueError:
        threads = []
    if not threads or min(threads) < 1:
        print(f"error: --threads must be a comma list of positive integers or 'default', "
              f"got {args.threads!r}", file=sys.stderr)
        return 2
    from i2ris_torch.results import check_thread_count

    try:
        for n in threads:
            check_thread_count(n)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.cases:
        try:
            cases = [tuple(int(v) for v in c.split("x")) for c in args.cases.split(",")]
        except ValueError:
            cases = []
        if not cases or any(len(c) != 3 or min(c) < 1 for c in cases):
            print(f"error: --cases must be a comma list of BxMxH with positive integers, "
                  f"e.g. 1x20x20,1x4096x20; got {args.cases!r}", file=sys.stderr)
            return 2
    else:
        cases = CPU_CASES + (GPU_EXTRA if device.type == "cuda" else [])
    from i2ris_torch.results import check_output_file

    try:
        # Before any measurement, so that a long run never ends in a failed write.
        out = check_output_file(args.out)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    modes = [("eager", False, "auto", True), ("compiled", True, "auto", True)]
    if device.type == "cuda":
        modes.append(("cuda_graphs", True, "reduce-overhead", True))
    # The speed-up is that of the default settings; the exact-tanh column is for comparison.
    fast = [m[0] for m in modes[1:]]
    if args.exact_tanh:
        modes.append(("compiled_exact_tanh", True, "auto", False))

    if args.child:
        if threads[0] != default_threads:
            # Only ever to go below the default: an explicit torch.set_num_threads(2) here
            # (even equal to the default) made aten::exp on 400 elements take ~7 ms per call
            # on this machine (the VML kernels then thread tiny arrays).
            torch.set_num_threads(threads[0])
        rows = (_ab(ab, threads[0], cases, device, args) if ab
                else _measure(threads[0], cases, modes, device, args))
        out.write_text(json.dumps(rows))
        return 0
    # One fresh process per thread count: switching torch.set_num_threads inside a process
    # made tiny eager ops (aten::exp on 400 elements) take milliseconds afterwards on this
    # oversubscribed machine, and every compiled graph is built for its thread count.
    rows = []
    failed: list[int] = []
    for n_threads in threads:
        with tempfile.TemporaryDirectory() as tmp:
            part = Path(tmp) / "rows.json"
            cmd = [sys.executable, __file__, "--child", "--device", args.device, "--threads",
                   str(n_threads), "--out", str(part)]
            cmd += ["--quick"] if args.quick else []
            cmd += ["--no-peer"] if args.no_peer else []
            cmd += ["--exact-tanh"] if args.exact_tanh else []
            cmd += [f"--{ab}-ab"] if ab else []
            cmd += ["--theta"] if args.theta else []
            cmd += ["--models", ",".join(args.models)]
            cmd += ["--cases", ",".join("x".join(map(str, c)) for c in cases)]
            done = subprocess.run(cmd, check=False)
            if done.returncode != 0 or not part.is_file():
                # Its own error is above; the other thread counts are still measured and kept.
                print(f"error: the {n_threads}-thread measurement failed (exit "
                      f"{done.returncode})", file=sys.stderr)
                failed.append(n_threads)
                continue
            rows += json.loads(part.read_text())
    if not rows:
        return 1

    if ab:
        table = _ab_table(ab, rows)
        print(table)
        name = AB_KINDS[ab][1]
        _write(args, {"benchmark": f"mppi_step_{name}_ab", "rows": rows,
                      "table_markdown": table, "failed_threads": failed},
               device, default_threads)
        return 1 if failed else 0

    head = ["model", "threads", "B", "M", "H", "ours eager [µs]", "ours compiled [µs]"]
    if device.type == "cuda":
        head.append("ours CUDA graphs [µs]")
    if args.exact_tanh:
        head.append("ours compiled, fast_tanh off [µs]")
    head += ["model's rollout alone [µs]", "pytorch_mppi [µs]", "speed-up vs pytorch_mppi",
             "compile (first call) [s]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        peer = r["pytorch_mppi"]["us"] if r["pytorch_mppi"] else None
        best = min(r[m]["us"] for m in fast)
        r["speedup_vs_pytorch_mppi"] = peer / best if peer else None
        default = " (default)" if r["threads"] == default_threads else ""
        cells = [r["model"], str(r["threads"]) + default,
                 str(r["B"]), str(r["M"]), str(r["H"]), _fmt(r["eager"]["us"]),
                 _fmt(r["compiled"]["us"]) + ("" if r["compiled"]["compiled"] else " (eager!)")]
        if device.type == "cuda":
            cells.append(_fmt(r["cuda_graphs"]["us"]))
        if args.exact_tanh:
            cells.append(_fmt(r["compiled_exact_tanh"]["us"]))
        cells += [_fmt(r["rollout_alone"]["us"]), _fmt(peer),
                  f"{r['speedup_vs_pytorch_mppi']:.1f}x" if peer else "n/a",
                  f"{r['compiled']['first_call_s']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    print(table)

    def find(model: str, B: int, M: int, t: int) -> dict[str, Any] | None:
        return next((r for r in rows if (r["model"], r["B"], r["M"], r["threads"])
                     == (model, B, M, t)), None)

    targets = {}
    for model in args.models:
        small, large = find(model, 1, 20, 1), find(model, 1, 4096, 1)
        if small:
            targets[f"{model}: (1,20,20) <= 100 us on 1 thread"] = small["compiled"]["us"] <= 100
            if small["speedup_vs_pytorch_mppi"]:
                targets[f"{model}: (1,20,20) >= 10x pytorch_mppi"] = (
                    small["speedup_vs_pytorch_mppi"] >= 10)
        if large and large["speedup_vs_pytorch_mppi"]:
            targets[f"{model}: (1,4096,20) >= 5x pytorch_mppi"] = (
                large["speedup_vs_pytorch_mppi"] >= 5)
        gpu = find(model, 4096, 1024, default_threads)
        if gpu:
            targets[f"{model}: (4096,1024,20) <= 2 ms on GPU"] = min(
                gpu[m]["us"] for m in fast) <= 2000
    _write(args, {"benchmark": "mppi_step", "rows": rows, "targets_met": targets,
                  "table_markdown": table, "failed_threads": failed}, device, default_threads)
    return 1 if failed else 0


def _write(args: argparse.Namespace, result: dict[str, Any], device: torch.device,
           default_threads: int) -> int:
    """Write the JSON: the machine and settings, then ``result`` (rows, table, ...)."""
    out = {
        "benchmark": result.pop("benchmark"),
        "device": str(device),
        "device_name": (torch.cuda.get_device_name(device) if device.type == "cuda"
                        else platform.processor() or platform.machine()),
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "python": platform.python_version(),
        "default_threads": default_threads,
        "quick": args.quick,
        "settings": {"sampling": "gaussian", "temperature": LAMBDA, "noise_std": SIGMA,
                     "Q": Q, "R": R, "Q_H": QH, "dtype": "float32",
                     "dynamics": {"identifier": "RBFIdentifier.pretrained() (N=10, D=2)",
                                  "user_mlp": UserMLP.__doc__.split(".")[0]}},
        **result,
    }
    path = Path(args.out)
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
