"""Closed-loop throughput: episode-steps per second for a batch of B episodes at once.

    python eval/bench_throughput.py [--config configs/tuned.yaml] [--batches 1 25 256 1024]
                                    [--steps 20] [--threads 1] [--out eval/results/throughput.json]

Each controller of the config runs ``simulate`` on B copies of the star reference (the
shipped plant, the config's identifier, estimate and preview as configured) for ``--steps``
control steps after a warm-up of 5 steps (compilation); the table gives the median wall time
per closed-loop step and ``B / time`` episode-steps per second. ``torch.set_num_threads``
is set to ``--threads`` (1 by default, the paper's per-episode setting). A run needs
``--steps + 6`` reference points (the start, the warm-up, the timed steps):
``--steps`` is at most the config's ``experiment.num_points - 6``.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

WARMUP = 5  # steps of every run left out of the controller's median (compilation)


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (1, with one line, where the
    measurement itself fails, e.g. a --batches too large for the memory)."""
    try:
        return _main(argv)
    except (RuntimeError, MemoryError) as err:
        text = str(err).strip()
        print(f"error: {text.splitlines()[0] if text else type(err).__name__}", file=sys.stderr)
        return 1


def _main(argv: list[str] | None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # The repository's config wherever the script is run from (a relative default failed
    # outside the repository's root).
    parser.add_argument("--config",
                        default=str(Path(__file__).resolve().parents[1] / "configs" / "tuned.yaml"))
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 25, 256, 1024])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--controllers", nargs="*", default=None,
                        help="names of the config's controllers to run (default all)")
    parser.add_argument("--out", default="eval/results/throughput.json")
    args = parser.parse_args(argv)
    for flag, values in (("--batches", args.batches), ("--steps", [args.steps]),
                         ("--threads", [args.threads])):
        if min(values) < 1:
            print(f"error: {flag} must be >= 1, got {min(values)}", file=sys.stderr)
            return 2
    from i2ris_torch.results import check_thread_count

    try:
        check_thread_count(args.threads)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)

    from i2ris_torch.config import ConfigError, load_config
    from i2ris_torch.factory import build_loop, build_model, build_plant, run_dtype
    from i2ris_torch.results import check_output_file
    from i2ris_torch.sim import simulate
    from i2ris_torch.trajectories import reference_trajectory

    try:
        # Before any measurement, so that a long run never ends in a failed write.
        out = check_output_file(args.out)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    exp = cfg.experiment
    names = [spec.name for spec in exp.controllers]
    unknown = sorted(set(args.controllers or []) - set(names))
    if unknown:
        print(f"error: --controllers: {', '.join(unknown)} not in {args.config} "
              f"(its controllers: {', '.join(names)})", file=sys.stderr)
        return 2
    # The reference holds num_points points and an episode of T points runs T - 1 steps: a
    # longer --steps would silently run fewer steps than printed and recorded.
    most = exp.num_points - WARMUP - 1
    if most < 1:
        print(f"error: --config {args.config}: experiment.num_points {exp.num_points} is too "
              f"short; a run needs at least {WARMUP + 2} points ({WARMUP} warm-up steps and "
              f"one timed step after the start)", file=sys.stderr)
        return 2
    if args.steps > most:
        print(f"error: --steps {args.steps}: {args.config} has experiment.num_points "
              f"{exp.num_points}, enough for at most {most} steps after the {WARMUP} warm-up "
              f"steps", file=sys.stderr)
        return 2
    dtype = run_dtype(cfg)
    from i2ris_torch.experiment import run_device

    try:
        device = run_device(cfg, args.config)  # a device this machine lacks fails here
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    plant = build_plant(cfg).to(device)
    model = build_model(cfg).to(device=device, dtype=dtype)
    pts = torch.as_tensor(reference_trajectory("star", exp.num_points), dtype=dtype)
    theta1 = plant.motor_angle_for(pts[:1].double().to(device))
    rows = []
    print(f"threads={args.threads}, {args.steps + WARMUP} steps per run "
          "(first of two runs warms up)")
    print("| controller | B | loop ms / step | controller ms / step | episode-steps / s |")
    print("|---|---|---|---|---|")
    for spec in exp.controllers:
        if args.controllers and spec.name not in args.controllers:
            continue
        parts = build_loop(spec, cfg, model, device, dtype)
        for B in args.batches:
            ref = pts[: args.steps + WARMUP + 1].unsqueeze(0).expand(B, -1, -1)
            ref = ref.contiguous().to(device)
            sim = simulate(plant, parts.controller, ref, identifier=parts.identifier,
                           estimator=parts.estimator, target=spec.target,
                           feedback=spec.feedback, theta0=theta1.expand(B, -1),
                           plant_generator=torch.Generator(device).manual_seed(1),
                           control_generator=torch.Generator(device).manual_seed(2))
            # The loop's own per-step time covers controller + plant + estimate + update.
            t0 = time.perf_counter()
            sim = simulate(plant, parts.controller, ref, identifier=parts.identifier,
                           estimator=parts.estimator, target=spec.target,
                           feedback=spec.feedback, theta0=theta1.expand(B, -1),
                           plant_generator=torch.Generator(device).manual_seed(1),
                           control_generator=torch.Generator(device).manual_seed(2))
            wall = (time.perf_counter() - t0) / sim.solve_time.numel()
            solve = float(sim.solve_time[WARMUP:].median())
            rows.append({"controller": spec.name, "B": B, "loop_ms_per_step": wall * 1e3,
                         "controller_ms_per_step": solve * 1e3,
                         "episode_steps_per_s": B / wall})
            print(f"| {spec.name} | {B} | {wall * 1e3:.2f} | {solve * 1e3:.2f} | "
                  f"{B / wall:,.0f} |", flush=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "config": args.config, "threads": args.threads, "steps": args.steps,
        "machine": platform.platform(), "processor": platform.processor(),
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(), "rows": rows}, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
