"""The oracle bound of a config: the ratio a one-step controller with the plant's exact model
reaches (``i2ris_torch.control.oracle.PlantOracle``, ``docs/method.md`` §10).

    python eval/oracle_bound.py [configs/realistic.yaml] [--repeats N] [--references a,b]
                                [--diagnose N] [--out eval/results/oracle_realistic.json]

Same plant, references, start, evaluation seeds, noise streams and metrics (RMSE of the true
tip angle over the noise floor, per episode and DoF) as ``eval/run.py`` on the config; the
controller is the oracle. Like the run it simulates every reference × repeat as one batch
per seed, so with the config's references and repeats its episodes get the run's noise draws
one for one (``--repeats`` or ``--references`` change the batch, and so the draws). Prints
per reference the mean ratio over repeats and seeds per DoF, and the worst and mean over
references and DoFs; writes JSON.

``--diagnose N`` (hysteresis plant) also runs the config's first controller with its
identifier on the first ``N`` references (first seed) and splits the identifier's one-step
prediction error by where the step lies: in a **reversal window** (the motor has reversed
and not yet moved ``2 r`` since, so the play state, hence the tip, stands still) or
elsewhere. A model of ``(x, u)`` alone has no memory of the last direction and cannot tell
the two apart.

Runs on the CPU only (float64, one batch of references × repeats per seed): a config whose
``experiment.device`` is another device is refused, because ``eval/run.py`` would draw that
config's noise streams on that device, and CPU streams would not be the same episodes.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from i2ris_torch.config import ConfigError, load_config  # noqa: E402
from i2ris_torch.control.oracle import PlantOracle  # noqa: E402
from i2ris_torch.experiment import episode_generators, validate_config  # noqa: E402
from i2ris_torch.factory import build_loop, build_model, build_plant, run_dtype  # noqa: E402
from i2ris_torch.results import check_output_file, episode_rows  # noqa: E402
from i2ris_torch.sim import simulate  # noqa: E402
from i2ris_torch.trajectories import resolve_references  # noqa: E402
from i2ris_torch.tuning import worst_and_mean_ratio  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", nargs="?", default=str(ROOT / "configs" / "realistic.yaml"),
                        help="run config; runs on the CPU only (experiment.device: cpu)")
    parser.add_argument("--repeats", type=int, default=None,
                        help="episodes per reference and seed (default the config's)")
    parser.add_argument("--references", default=None, help="comma-separated subset")
    parser.add_argument("--diagnose", type=int, default=0,
                        help="identifier diagnosis on the first N references (0: off)")
    parser.add_argument("--out", default=str(ROOT / "eval" / "results" / "oracle_realistic.json"))
    args = parser.parse_args(argv)
    if args.diagnose < 0:
        print(f"error: --diagnose {args.diagnose}: must be >= 0 (0: off)", file=sys.stderr)
        return 2
    try:
        # Before any episode, so that a long run never ends in a failed write.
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
    try:
        on_cpu = torch.device(exp.device).type == "cpu"
    except RuntimeError:  # not a device string at all
        on_cpu = False
    if not on_cpu:
        print(f"error: {args.config}: experiment.device {exp.device!r}: the oracle bound runs "
              "on the CPU only (its noise streams would not be that device's)", file=sys.stderr)
        return 2
    try:
        # The run's own checks: zero process noise would leave every ratio NaN after all
        # the episodes ran.
        validate_config(cfg, args.config)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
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
    if args.diagnose > len(refs):
        print(f"error: --diagnose {args.diagnose}: only {len(refs)} references to diagnose",
              file=sys.stderr)
        return 2
    plant = build_plant(cfg)
    try:
        oracle = PlantOracle(plant, cfg.limits)
    except ValueError as err:  # a plant it cannot invert, e.g. plant.disturbance: increment
        print(f"error: {args.config}: {err}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        rows = _episodes(plant, oracle, refs, exp, repeats)
    except (RuntimeError, MemoryError) as err:  # e.g. --repeats too large for the memory
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        print(f"error: --repeats {repeats}: {first}", file=sys.stderr)
        return 1
    per_ref = {}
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
    diagnosis = diagnose(cfg, plant, refs, repeats, args.diagnose) if args.diagnose > 0 else None
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "config": str(args.config), "seeds": list(exp.seeds), "repeats": repeats,
        "machine": platform.platform(), "torch": torch.__version__,
        "worst_ratio": worst, "mean_ratio": mean, "per_reference": per_ref,
        "identifier_diagnosis": diagnosis,
    }, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


def _episodes(plant: Any, oracle: PlantOracle, refs: dict[str, Any], exp: Any,
              repeats: int) -> list[dict[str, Any]]:
    """The oracle's episodes: every reference × repeat of the config as one batch per seed,
    in the experiment's layout and on its plant stream for the seed, so that with the
    config's references and repeats they are ``eval/run.py``'s episodes draw for draw (one
    batch per reference, as before, gave every reference the same draws, none of them the
    run's but the first reference's); one row per episode."""
    layout = [(name, r) for name in refs for r in range(repeats)]
    ref = torch.stack([torch.as_tensor(refs[name], dtype=torch.float64) for name, _ in layout])
    starts = {name: (plant.motor_angle_for(torch.as_tensor(pts[:1], dtype=torch.float64))
                     if exp.start == "reference"
                     else torch.zeros(1, plant.num_dofs, dtype=torch.float64))
              for name, pts in refs.items()}
    theta0 = torch.cat([starts[name] for name, _ in layout])
    rows: list[dict[str, Any]] = []
    for seed in exp.seeds:
        sim = simulate(plant, oracle, ref, target="preview", feedback="measurement",
                       theta0=theta0,
                       plant_generator=episode_generators(seed)["plant_generator"])
        rows += episode_rows("oracle", sim, layout, seed, float("nan"))
    return rows


def reversal_window(control: torch.Tensor, width: torch.Tensor) -> torch.Tensor:
    """``(B, S, D)`` bool: step ``k`` lies between a reversal of the motor and the point where
    it has moved ``width (D,)`` [rad] since (the play band ``2 r``), from increments
    ``control (B, S, D)``."""
    B, S, D = control.shape
    out = torch.zeros(B, S, D, dtype=torch.bool)
    last = torch.zeros(B, D, dtype=control.dtype)  # sign of the last move
    moved = torch.full((B, D), float("inf"), dtype=control.dtype)  # travel since reversal
    for k in range(S):
        u = control[:, k]
        sgn = torch.sign(u)
        rev = (sgn != 0) & (last != 0) & (sgn != last)
        moved = torch.where(rev, torch.zeros_like(moved), moved)
        out[:, k] = moved < width
        moved = moved + u.abs()
        last = torch.where(sgn != 0, sgn, last)
    return out


def diagnose(cfg, plant, refs, repeats: int, n: int) -> dict:  # noqa: ANN001
    """Identifier one-step error in and outside reversal windows (module docstring)."""
    exp = cfg.experiment
    if not hasattr(plant, "play_width"):
        return {"skipped": "not a hysteresis plant"}
    dtype = run_dtype(cfg)
    spec = exp.controllers[0]
    parts = build_loop(spec, cfg, build_model(cfg).to(dtype=dtype), torch.device("cpu"), dtype)
    width = 2.0 * plant.play_width.double()
    sums = {"window": torch.zeros(2), "other": torch.zeros(2)}
    counts = {"window": torch.zeros(2), "other": torch.zeros(2)}
    for name in list(refs)[:n]:
        ref = torch.as_tensor(refs[name], dtype=dtype)
        theta0 = plant.motor_angle_for(ref[:1].double())
        sim = simulate(plant, parts.controller, ref.unsqueeze(0).expand(repeats, -1, -1),
                       identifier=parts.identifier, estimator=parts.estimator,
                       target=spec.target, feedback=spec.feedback,
                       theta0=theta0.expand(repeats, -1), **episode_generators(exp.seeds[0]))
        err = sim.identifier_error.double()  # (B, S, D)
        win = reversal_window(sim.control.double()[:, : err.shape[1]], width)
        ok = torch.isfinite(err)
        for key, mask in (("window", win & ok), ("other", ~win & ok)):
            sums[key] += torch.where(mask, err, torch.zeros_like(err)).square().sum((0, 1))
            counts[key] += mask.sum((0, 1)).double()
    rms = {k: (sums[k] / counts[k].clamp_min(1)).sqrt().tolist() for k in sums}
    frac = (counts["window"] / (counts["window"] + counts["other"])).tolist()
    print(f"identifier one-step error RMS [deg] (pitch, yaw), {spec.name}, first {n} "
          f"references: in reversal windows {rms['window'][0]:.3f}, {rms['window'][1]:.3f} "
          f"({frac[0]:.0%}, {frac[1]:.0%} of steps); elsewhere {rms['other'][0]:.3f}, "
          f"{rms['other'][1]:.3f}")
    return {"controller": spec.name, "references": list(refs)[:n], "rms_window_deg": rms["window"],
            "rms_other_deg": rms["other"], "window_fraction": frac}


if __name__ == "__main__":
    sys.exit(main())
