"""The oracle bound of a config: the ratio a one-step controller with the plant's exact model
reaches (``i2ris_torch.control.oracle.PlantOracle``, ``docs/method.md`` §10).

    python eval/oracle_bound.py [configs/realistic.yaml] [--repeats N] [--references a,b]
                                [--out eval/results/oracle_realistic.json]

Same plant, references, start, evaluation seeds, noise streams and metrics (RMSE of the true
tip angle over the noise floor, per episode and DoF) as ``eval/run.py`` on the config; the
controller is the oracle. Prints per reference the mean ratio over repeats and seeds per
DoF, and the worst and mean over references and DoFs; writes JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from i2ris_torch.config import ConfigError, load_config  # noqa: E402
from i2ris_torch.control.oracle import PlantOracle  # noqa: E402
from i2ris_torch.factory import build_plant  # noqa: E402
from i2ris_torch.results import episode_rows  # noqa: E402
from i2ris_torch.sim import simulate  # noqa: E402
from i2ris_torch.trajectories import resolve_references  # noqa: E402
from i2ris_torch.tuning import worst_and_mean_ratio  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", nargs="?", default=str(ROOT / "configs" / "realistic.yaml"))
    parser.add_argument("--repeats", type=int, default=None,
                        help="episodes per reference and seed (default the config's)")
    parser.add_argument("--references", default=None, help="comma-separated subset")
    parser.add_argument("--out", default=str(ROOT / "eval" / "results" / "oracle_realistic.json"))
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    exp = cfg.experiment
    repeats = exp.repeats if args.repeats is None else args.repeats
    if repeats < 1:
        print(f"error: --repeats must be >= 1, got {repeats}", file=sys.stderr)
        return 2
    names = exp.references if args.references is None else tuple(args.references.split(","))
    try:
        refs = resolve_references(names, exp.num_points, exp.custom_references)
    except (ValueError, OSError) as err:
        print(f"error: {args.config}: experiment.references: {err}", file=sys.stderr)
        return 2
    plant = build_plant(cfg)
    oracle = PlantOracle(plant, cfg.limits)
    t0 = time.perf_counter()
    rows = []
    for name, pts in refs.items():
        ref = torch.as_tensor(pts, dtype=torch.float64)
        theta0 = (plant.motor_angle_for(ref[:1]) if exp.start == "reference"
                  else torch.zeros(1, plant.num_dofs, dtype=torch.float64))
        for seed in exp.seeds:
            # The experiment's plant stream for this seed (experiment._generators).
            sim = simulate(plant, oracle, ref.unsqueeze(0).expand(repeats, -1, -1),
                           target="preview", feedback="measurement",
                           theta0=theta0.expand(repeats, -1),
                           plant_generator=torch.Generator().manual_seed(seed * 1000 + 1))
            rows += episode_rows("oracle", sim, [(name, r) for r in range(repeats)], seed,
                                 float("nan"))
    per_ref = {}
    print(f"oracle on {args.config}: seeds {list(exp.seeds)}, {repeats} repeats")
    print("| reference | ratio pitch | ratio yaw |\n|---|---|---|")
    for name in refs:
        sub = [r for r in rows if r["reference"] == name]
        mp = sum(r["ratio_pitch"] for r in sub) / len(sub)
        my = sum(r["ratio_yaw"] for r in sub) / len(sub)
        per_ref[name] = {"pitch": mp, "yaw": my}
        print(f"| {name} | {mp:.3f} | {my:.3f} |")
    worst, mean = worst_and_mean_ratio(rows)
    print(f"worst {worst:.3f}, mean {mean:.3f} ({time.perf_counter() - t0:.0f} s)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "config": str(args.config), "seeds": list(exp.seeds), "repeats": repeats,
        "machine": platform.platform(), "torch": torch.__version__,
        "worst_ratio": worst, "mean_ratio": mean, "per_reference": per_ref,
    }, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
