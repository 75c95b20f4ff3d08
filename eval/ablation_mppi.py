"""Ablation of MPPI's adaptive-search switches (``docs/method.md`` §5, protocol of §9).

    python eval/ablation_mppi.py tune  [--rows a,b,..] [--repeats 2]
    python eval/ablation_mppi.py final [--rows a,b,..] [--repeats 5] [--suites paper,gen]
    python eval/ablation_mppi.py time  [--rows a,b,..]
    python eval/ablation_mppi.py report

A thin driver of :func:`i2ris_torch.experiment.run_experiment`: every row is
``configs/tuned.yaml`` plus dotted ``mppi.*`` overrides, the MPPI controller only (estimate
feedback, preview targets, as in tuned.yaml), no timing episodes, no TensorBoard, no figures.

Protocol (``docs/method.md`` §9): ``tune`` runs on the TUNING seeds (100, 101) and on the
library's tuning suite (``i2ris_torch.trajectories.TUNING_SUITE``: none of them is one of
the paper's five or of the generalization suite); settings are chosen from those numbers
only. ``final`` runs the chosen rows on the EVALUATION seeds (2, 3), never used for a
choice, on the paper's five and on the generalization suite
(``configs/generalization.yaml``'s references). ``time`` measures the median ms of one
compiled ``MPPI.forward`` at B = 1 on one CPU thread with the shipped identifier, all rows
interleaved in one process. Results accumulate in ``eval/results/ablation_mppi.json`` (a row
already there is not rerun); ``report`` writes ``eval/results/ablation_mppi.md``.

Ratio columns: per (reference, DoF) the mean over repeats (and seeds) of RMSE / noise floor;
"worst" is the largest of those over references and DoFs, "mean" their mean.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from i2ris_torch.config import RunConfig, load_config  # noqa: E402
from i2ris_torch.experiment import run_experiment  # noqa: E402
from i2ris_torch.trajectories import TUNING_NAMES  # noqa: E402

OUT_JSON = ROOT / "eval" / "results" / "ablation_mppi.json"
OUT_MD = ROOT / "eval" / "results" / "ablation_mppi.md"
TUNED = ROOT / "configs" / "tuned.yaml"
GENERALIZATION = ROOT / "configs" / "generalization.yaml"
TUNING_SEEDS = (100, 101)
EVAL_SEEDS = (2, 3)
NUM_POINTS = 200


TUNING_REFERENCES = TUNING_NAMES
PAPER_FIVE = ("horizontal_oval", "vertical_oval", "horizontal_infinity", "vertical_infinity",
              "star")
# Suites of the final stage: the paper's five and configs/generalization.yaml's references.
SUITES = ("paper", "gen")

# Rows: name -> mppi overrides on top of configs/tuned.yaml.
ROWS: dict[str, list[str]] = {
    "tuned": [],
    # (a) per-DoF sigma from the weighted samples.
    "adapt_new_a0.2": ["noise_adaptation=0.2", "noise_adaptation_center=new"],
    "adapt_old_a0.1": ["noise_adaptation=0.1", "noise_adaptation_center=old"],
    "adapt_old_a0.3": ["noise_adaptation=0.3", "noise_adaptation_center=old"],
    # (b) feed-forward through the model's inverse.
    "ff_nominal": ["feedforward=nominal"],
    "ff_sample": ["feedforward=sample"],
    # (c) MPPI iterations per step (M halved to stay inside the time budget).
    "iter2_M512": ["iterations=2", "num_samples=512"],
    "iter2": ["iterations=2"],
    # (d) AR(1) noise along the horizon.
    "smooth_0.5": ["noise_smoothing=0.5"],
    "smooth_0.8": ["noise_smoothing=0.8"],
    # a larger fixed sigma, for reference (docs/method.md §11 item 13).
    "sigma_0.02": ["noise_std=0.02"],
    # Second round, after the first tuning numbers: variants of the feed-forward.
    "ff_mixture": ["feedforward=mixture"],
    "ff_blend0.5": ["feedforward=nominal", "feedforward_blend=0.5"],
    "ff_blend0.75": ["feedforward=nominal", "feedforward_blend=0.75"],
    "ff_nominal_sigma0.005": ["feedforward=nominal", "noise_std=0.005"],
    "ff_nominal_adapt_new": ["feedforward=nominal", "noise_adaptation=0.2"],
    "ff_nominal_iter2_M512": ["feedforward=nominal", "iterations=2", "num_samples=512"],
    "ff_mixture_adapt_new": ["feedforward=mixture", "noise_adaptation=0.2"],
    # Third round: the best feed-forward (mixture) with the best other mechanism (iterations).
    "ff_mixture_iter2_M512": ["feedforward=mixture", "iterations=2", "num_samples=512"],
}


def _base_overrides(seeds: tuple[int, ...], repeats: int, references: tuple[str, ...]
                    ) -> list[str]:
    tuning = "[]" if set(seeds) & set(TUNING_SEEDS) else f"[{', '.join(map(str, TUNING_SEEDS))}]"
    return [
        f"experiment.seeds=[{', '.join(map(str, seeds))}]",
        f"experiment.tuning_seeds={tuning}",
        f"experiment.repeats={repeats}",
        f"experiment.num_points={NUM_POINTS}",
        "experiment.timing_episodes=0",
        "experiment.tensorboard=false",
        "experiment.figures=false",
        "experiment.controllers=[{name: MPPI, type: mppi, feedback: estimate, "
        "target: preview}]",
        f"experiment.references=[{', '.join(references)}]",
    ]


def build_config(row: list[str], seeds: tuple[int, ...], repeats: int,
                 references: tuple[str, ...]) -> RunConfig:
    """tuned.yaml + the row's ``mppi.*`` overrides + the run's seeds and references."""
    overrides = _base_overrides(seeds, repeats, references) + [f"mppi.{o}" for o in row]
    return load_config(TUNED, overrides)


def ratios(rows: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Mean ratio over repeats and seeds per reference and DoF."""
    acc: dict[str, dict[str, list[float]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        for dof in ("pitch", "yaw"):
            acc[r["reference"]][dof].append(float(r[f"ratio_{dof}"]))
    return {ref: {dof: statistics.fmean(v) for dof, v in d.items()} for ref, d in acc.items()}


def summary(per_ref: dict[str, dict[str, float]]) -> dict[str, Any]:
    """Worst and mean over references and DoFs, and where the worst is."""
    cells = [(v, ref, dof) for ref, d in per_ref.items() for dof, v in d.items()]
    worst = max(cells)
    return {"worst": worst[0], "worst_at": f"{worst[1]}/{worst[2]}",
            "mean": statistics.fmean(c[0] for c in cells), "per_reference": per_ref}


def run_row(name: str, seeds: tuple[int, ...], repeats: int,
            references: tuple[str, ...]) -> dict[str, Any]:
    """One ablation cell: the row's config run by :func:`run_experiment`."""
    cfg = build_config(ROWS[name], seeds, repeats, references)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        result = run_experiment(cfg, d)
    out = summary(ratios(result.rows))
    out.update(seeds=list(seeds), repeats=repeats, references=list(references),
               wall_s=time.perf_counter() - t0, overrides=ROWS[name])
    return out


def time_rows(names: list[str], steps: int = 1500) -> dict[str, dict[str, float]]:
    """Median and p90 ms of one compiled ``MPPI.forward`` at B = 1, one thread, RBF model.

    The rows' controllers run interleaved (one step of each in turn) in one process, so a
    busy shared machine slows them alike and the comparison stays fair; every 100 steps the
    episode restarts (ramp targets of 0.3 deg/step, the model's own closed loop).
    """
    from i2ris_torch.control.mppi import MPPI
    from i2ris_torch.models.rbf import RBFIdentifier

    torch.set_num_threads(1)

    def ramp() -> torch.Tensor:
        return torch.linspace(0.3, 3.0, 10).repeat(2, 1).T[None].contiguous()

    state: dict[str, list[Any]] = {}
    for n in names:
        cfg = build_config(ROWS[n], EVAL_SEEDS, 1, PAPER_FIVE)
        ident = RBFIdentifier.pretrained()
        ident.reset(1)
        ctrl = MPPI(ident, cfg.mppi, limits=cfg.limits)
        ctrl.reset(1)
        state[n] = [ctrl, torch.zeros(1, 2), torch.zeros(1, 2), ramp(),
                    torch.Generator().manual_seed(0), []]
    with torch.no_grad():
        for k in range(steps):
            for st in state.values():
                ctrl, x, theta, target, g, times = st
                if k % 100 == 0:  # a new episode
                    ctrl.reset(1)
                    x, theta, target = torch.zeros(1, 2), torch.zeros(1, 2), ramp()
                t0 = time.perf_counter()
                res = ctrl(x, target, generator=g, theta=theta)
                dt = time.perf_counter() - t0
                if k >= 20:  # compilation and warm-up
                    times.append(dt)
                st[1:4] = [ctrl.rollout(x, res.u[:, None])[:, 0], theta + res.u, target + 0.3]
    out = {}
    for n, st in state.items():
        t = sorted(st[5])
        out[n] = {"median_ms": 1e3 * statistics.median(t), "p90_ms": 1e3 * t[int(0.9 * len(t))],
                  "compiled": float(st[0].compiled), "steps": float(len(t))}
    return out


def _load() -> dict[str, Any]:
    if OUT_JSON.exists():
        data = json.loads(OUT_JSON.read_text())
        for key in ("tuning", "final", "timing"):
            data.setdefault(key, {})
        return data
    return {"tuning": {}, "final": {}, "timing": {}}


def _save(data: dict[str, Any]) -> None:
    data["protocol"] = {
        "tuning_seeds": list(TUNING_SEEDS), "tuning_references": list(TUNING_REFERENCES),
        "evaluation_seeds": list(EVAL_SEEDS), "paper_five": list(PAPER_FIVE),
        "generalization": list(_generalization_refs()), "num_points": NUM_POINTS,
        "base_config": "configs/tuned.yaml", "controller": "MPPI (estimate, preview)",
    }
    data["rows"] = ROWS
    OUT_JSON.parent.mkdir(parents=True, exist_ok=True)
    OUT_JSON.write_text(json.dumps(data, indent=1, sort_keys=True))


def _update(change: Callable[[dict[str, Any]], Any]) -> None:
    """Load, change and save the JSON under a file lock (several stages may run at once)."""
    lock = Path(tempfile.gettempdir()) / "ablation_mppi.lock"
    OUT_JSON.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            data = _load()
            change(data)
            _save(data)
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _generalization_refs() -> tuple[str, ...]:
    return load_config(GENERALIZATION).experiment.references


def report(data: dict[str, Any]) -> str:
    """Markdown tables of the tuning and final results."""
    lines = ["# MPPI adaptive-search ablation (docs/method.md §5)", "",
             "Base: `configs/tuned.yaml` (M = 1024, H = 10, gaussian, sigma = 0.01, adaptive "
             "temperature ESS 10 %, estimate feedback, preview), MPPI only, T = "
             f"{NUM_POINTS}. Ratio = RMSE / noise floor; per (reference, DoF) the mean over "
             "repeats and seeds; worst = max over references and DoFs, mean = their mean.", ""]
    tun = data.get("tuning", {})
    if tun:
        tun = {n: tun[n] for n in [*ROWS, *tun] if n in tun}
        first = next(iter(tun.values()))
        lines += ["## Choosing (tuning seeds and tuning references only)", "",
                  f"Seeds {first['seeds']}, repeats {first['repeats']}, references "
                  f"{', '.join(first['references'])} (built in eval/ablation_mppi.py, none "
                  "of them is a reported reference).", "",
                  "| row | overrides | worst | worst at | mean |", "|---|---|---|---|---|"]
        for name, r in tun.items():
            lines.append(f"| {name} | {' '.join(r['overrides']) or '-'} | {r['worst']:.3f} | "
                         f"{r['worst_at']} | {r['mean']:.3f} |")
        lines.append("")
    lines += ["## What was chosen, on the tuning numbers above only", "",
              "- per mechanism, the best variant on tuning seeds/references went to the final "
              "table: `adapt_old_a0.1` (sigma adaptation; the CEM variant `new` collapses sigma "
              "to its floor), `ff_mixture` (feed-forward; `nominal` a little worse on the slow "
              "references, `sample` far too weak), `iter2_M512` (iterations, M halved to keep "
              "the step time), `smooth_0.5` (AR(1) noise); `ff_nominal` rides along;",
              "- best combination: `ff_mixture_iter2_M512` was the only combination tried "
              "(ff_mixture + the second-best mechanism); on the tuning numbers it is no better "
              "than `ff_mixture` alone, which is the recommendation.", ""]
    fin = data.get("final", {})
    timing = data.get("timing", {})
    if fin:
        lines += ["## Reported (evaluation seeds, never used for a choice)", ""]
        fin = {n: fin[n] for n in [*ROWS, *fin] if n in fin}  # table order: ROWS order
        seeds = sorted({s for r in fin.values() for c in r.values() for s in c["seeds"]})
        lines += [f"Evaluation seeds {seeds}; paper = the paper's five references, gen = "
                  "configs/generalization.yaml's twelve (none used for a choice). ms/step: "
                  "median of one compiled MPPI.forward, B = 1, one CPU thread, shipped "
                  "identifier, all rows interleaved in one process (`time` stage; a shared, "
                  "loaded 2-core machine, so compare rows, not absolute numbers).", "",
                  "| row | overrides | repeats | paper worst | paper mean | gen worst (at) "
                  "| gen mean | ms/step |", "|---|---|---|---|---|---|---|---|"]
        for name, r in fin.items():
            p, g = r.get("paper"), r.get("gen")
            ms = timing.get(name, {}).get("median_ms")
            reps = sorted({c["repeats"] for c in r.values()})
            lines.append(f"| {name} | {' '.join(ROWS.get(name, [])) or '-'} | "
                         f"{'/'.join(map(str, reps))} | ")
            lines[-1] += f"{p['worst']:.3f} | {p['mean']:.3f} | " if p else "- | - | "
            lines[-1] += (f"{g['worst']:.3f} ({g['worst_at']}) | {g['mean']:.3f} | "
                          if g else "- | - | ")
            lines[-1] += f"{ms:.2f} |" if ms is not None else "- |"
        lines.append("")
        lines += ["### Per reference (worst DoF), evaluation seeds", ""]
        names = list(fin)
        refs: list[str] = []
        for r in fin.values():
            for suite in ("paper", "gen"):
                for ref in r.get(suite, {}).get("per_reference", {}):
                    if ref not in refs:
                        refs.append(ref)
        lines += ["| reference | " + " | ".join(names) + " |",
                  "|---|" + "---|" * len(names)]
        for ref in refs:
            cells = []
            for n in names:
                v = None
                for suite in ("paper", "gen"):
                    pr = fin[n].get(suite, {}).get("per_reference", {})
                    if ref in pr:
                        v = max(pr[ref].values())
                cells.append("-" if v is None else f"{v:.3f}")
            lines.append(f"| {ref} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line: see the module docstring."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stage", choices=["tune", "final", "time", "report"])
    ap.add_argument("--rows", default=",".join(ROWS))
    ap.add_argument("--repeats", type=int, default=None,
                    help="repeats per reference and seed (default 2 for tune, 5 for final)")
    ap.add_argument("--suites", default=",".join(SUITES), help="final: comma list of suites")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--force", action="store_true", help="rerun rows already in the JSON")
    args = ap.parse_args(argv)
    # Every check before the first row runs: a bad value must not surface after hours of rows.
    if args.threads < 1:
        print(f"error: --threads {args.threads}: must be >= 1", file=sys.stderr)
        return 2
    from i2ris_torch.results import check_thread_count

    try:
        check_thread_count(args.threads)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.repeats is not None and args.repeats < 1:
        # Checked against None: `args.repeats or 2` would turn 0 into the default.
        print(f"error: --repeats {args.repeats}: must be >= 1", file=sys.stderr)
        return 2
    names = [n for n in args.rows.split(",") if n]
    unknown = [n for n in names if n not in ROWS]
    if unknown or not names:
        print(f"error: --rows {args.rows}: unknown rows {unknown or 'none given'}; known: "
              f"{', '.join(ROWS)}", file=sys.stderr)
        return 2
    suite_names = [s for s in args.suites.split(",") if s]
    bad = [s for s in suite_names if s not in SUITES]
    if bad or not suite_names:
        print(f"error: --suites {args.suites}: unknown suites {bad or 'none given'}; known: "
              f"{', '.join(SUITES)}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    data = _load()
    if args.stage == "tune":
        for n in names:
            if n in data["tuning"] and not args.force:
                continue
            r = run_row(n, TUNING_SEEDS, 2 if args.repeats is None else args.repeats,
                        TUNING_REFERENCES)
            print(f"tune {n}: worst {r['worst']:.3f} ({r['worst_at']}) mean {r['mean']:.3f} "
                  f"[{r['wall_s']:.0f} s]", flush=True)
            _update(lambda d, n=n, r=r: d["tuning"].__setitem__(n, r))
    elif args.stage == "final":
        suites = {"paper": PAPER_FIVE, "gen": _generalization_refs()}
        for n in names:
            for s in suite_names:
                if s in data["final"].get(n, {}) and not args.force:
                    continue
                r = run_row(n, EVAL_SEEDS, 5 if args.repeats is None else args.repeats,
                            suites[s])
                print(f"final {n}/{s}: worst {r['worst']:.3f} ({r['worst_at']}) mean "
                      f"{r['mean']:.3f} [{r['wall_s']:.0f} s]", flush=True)
                _update(lambda d, n=n, s=s, r=r: d["final"].setdefault(n, {}).__setitem__(s, r))
    elif args.stage == "time":
        timing = time_rows(names)
        for n, t in timing.items():
            print(f"time {n}: {t}", flush=True)
        _update(lambda d: d["timing"].update(timing))
    text = report(_load())
    OUT_MD.write_text(text)
    if args.stage == "report":
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
