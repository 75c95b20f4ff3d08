"""Closed-loop throughput: episode-steps per second for a batch of B episodes at once.

    python eval/bench_throughput.py [--config configs/tuned.yaml] [--batches 1 25 256 1024]
                                    [--steps 20] [--threads 1] [--out eval/results/throughput.json]

Each controller of the config runs ``simulate`` on B copies of the star reference (the
shipped plant, the config's identifier, estimate and preview as configured) for ``--steps``
control steps after a warm-up of 5 steps (compilation); the table gives the median wall time
per closed-loop step and ``B / time`` episode-steps per second. ``torch.set_num_threads``
is set to ``--threads`` (1 by default, the paper's per-episode setting).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="configs/tuned.yaml")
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
    torch.set_num_threads(args.threads)

    from i2ris_torch.config import ConfigError, load_config
    from i2ris_torch.factory import build_loop, build_model, build_plant, run_dtype
    from i2ris_torch.sim import simulate
    from i2ris_torch.trajectories import reference_trajectory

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
    dtype = run_dtype(cfg)
    device = torch.device(exp.device)
    plant = build_plant(cfg).to(device)
    model = build_model(cfg).to(device=device, dtype=dtype)
    pts = torch.as_tensor(reference_trajectory("star", exp.num_points), dtype=dtype)
    theta1 = plant.motor_angle_for(pts[:1].double().to(device))
    rows = []
    print(f"threads={args.threads}, {args.steps + 5} steps per run (first of two runs warms up)")
    print("| controller | B | loop ms / step | controller ms / step | episode-steps / s |")
    print("|---|---|---|---|---|")
    for spec in exp.controllers:
        if args.controllers and spec.name not in args.controllers:
            continue
        parts = build_loop(spec, cfg, model, device, dtype)
        for B in args.batches:
            ref = pts[: args.steps + 6].unsqueeze(0).expand(B, -1, -1).contiguous().to(device)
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
            solve = float(sim.solve_time[5:].median())
            rows.append({"controller": spec.name, "B": B, "loop_ms_per_step": wall * 1e3,
                         "controller_ms_per_step": solve * 1e3,
                         "episode_steps_per_s": B / wall})
            print(f"| {spec.name} | {B} | {wall * 1e3:.2f} | {solve * 1e3:.2f} | "
                  f"{B / wall:,.0f} |", flush=True)
    out = Path(args.out)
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
