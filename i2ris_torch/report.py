"""Table I (Markdown) and Fig. 4 (pitch–yaw plane) from a run's episode rows (docs/method.md §8)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .config import RunConfig
from .metrics import MeanStd, mean_std, paired_test
from .results import CSV_COLUMNS, check_rows
from .types import DOF_NAMES

__all__ = ["results_markdown", "fig4", "summary_rows"]

DOFS = DOF_NAMES


def _select(
    rows: Sequence[Mapping[str, Any]], ctrl: str, ref: str | None
) -> list[Mapping[str, Any]]:
    """Rows of one controller on reference ``ref`` (all references when ``None``), in a fixed
    (reference, repeat) order so that two controllers' lists pair up."""
    return sorted(
        (r for r in rows if r["controller"] == ctrl and (ref is None or r["reference"] == ref)),
        key=lambda r: (r["reference"], r["repeat"]),
    )


def _p(v: float) -> str:
    if not np.isfinite(v):
        return "n/a"
    return f"{v:.2g}" if v >= 1e-3 else f"{v:.1e}"


def summary_rows(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per (reference, controller): mean and std over repeats of every metric.

    Raises:
        TypeError, ValueError: ``rows`` is not a sequence of result rows holding every
            column of :data:`~i2ris_torch.results.CSV_COLUMNS`.
    """
    check_rows(rows, CSV_COLUMNS)
    return _summary(rows)


def _summary(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """:func:`summary_rows` of rows already checked."""
    out = []
    refs = list(dict.fromkeys(r["reference"] for r in rows))
    ctrls = list(dict.fromkeys(r["controller"] for r in rows))
    for ref in refs:
        for ctrl in ctrls:
            sel = _select(rows, ctrl, ref)
            if not sel:
                continue
            item: dict[str, Any] = {"reference": ref, "controller": ctrl, "n": len(sel)}
            for key in (
                "rmse_pitch", "rmse_yaw", "ratio_pitch", "ratio_yaw", "rmse_meas_pitch",
                "rmse_meas_yaw", "ms_per_step", "batched_us_per_episode_step", "ess_mean",
                "dropped", "skipped_updates",
            ):
                item[key] = mean_std([float(r[key]) for r in sel])
            out.append(item)
    return out


def results_markdown(
    cfg: RunConfig, rows: Sequence[Mapping[str, Any]], *, interrupted: bool = False
) -> str:
    """The paper's Table I layout plus ratios to the noise floor and paired tests.

    Raises:
        TypeError: ``cfg`` is not a RunConfig, or ``rows`` not a sequence of mappings.
        ValueError: a row lacks a column of :data:`~i2ris_torch.results.CSV_COLUMNS`
            (a bare KeyError from inside before).
    """
    if not isinstance(cfg, RunConfig):
        raise TypeError(f"cfg must be a RunConfig, got {type(cfg).__name__}")
    check_rows(rows, CSV_COLUMNS)
    lines = [f"# Results: {cfg.name}", ""]
    if interrupted:
        lines += [
            "**Interrupted**: this run was stopped before it finished; the tables hold every "
            "controller whose episodes had all finished.",
            "",
        ]
    if not rows:
        lines.append("No episode finished.")
        return "\n".join(lines) + "\n"
    exp = cfg.experiment
    lines += [
        f"{exp.repeats} repeats per reference and seed, T = {exp.num_points}, evaluation "
        f"seeds {list(exp.seeds)} (settings are tuned on seeds {list(exp.tuning_seeds)} and "
        f"references {list(exp.tuning_references) or 'the evaluation ones'}; "
        "docs/method.md §9), "
        f"dtype {exp.dtype}, device {exp.device}. RMSE of the true tip angle after each step "
        "against the point it aimed at (mean ± std over repeats); ratio = RMSE / noise floor "
        "sqrt(mean Q_k). Time per control step: one episode (B = 1) on "
        f"{exp.timing_threads} CPU thread(s), median over steps, mean ± std over episodes; "
        "batched: µs per episode-step when all episodes of a controller run as one batch.",
        "",
        "| Reference | Controller | RMSE pitch (deg) | RMSE yaw (deg) | ratio pitch | "
        "ratio yaw | ms / step (B = 1) | batched µs / episode-step |",
        "|---|---|---|---|---|---|---|---|",
    ]
    summ = _summary(rows)
    for s in summ:
        lines.append(
            f"| {s['reference']} | {s['controller']} | {_tracking(s['rmse_pitch'], 3)} | "
            f"{_tracking(s['rmse_yaw'], 3)} | {_tracking(s['ratio_pitch'], 2)} | "
            f"{_tracking(s['ratio_yaw'], 2)} | {s['ms_per_step'].format(3)} | "
            f"{s['batched_us_per_episode_step'].mean:.1f} |"
        )
    ctrl_types = {c.name: c.type for c in exp.controllers}
    present = {r["controller"] for r in rows}
    mpcs = [c for c, t in ctrl_types.items() if t == "mpc" and c in present]
    mppis = [c for c, t in ctrl_types.items() if t == "mppi" and c in present]
    if mpcs and mppis:
        ref_name = mpcs[0]
        lines += [
            "",
            f"## MPPI vs {ref_name} (paired over repeats; t: paired t-test, W: Wilcoxon)",
            "",
            "| Reference | MPPI variant | time ratio MPC/MPPI | p time (t) | "
            "p RMSE pitch (t / W) | p RMSE yaw (t / W) | ΔRMSE pitch | ΔRMSE yaw |",
            "|---|---|---|---|---|---|---|---|",
        ]
        refs = list(dict.fromkeys(r["reference"] for r in rows))
        # Last row: every episode of every reference pooled (the time test needs it when
        # only one episode per reference is timed).
        for ref in [*refs, None]:
            b = _select(rows, ref_name, ref)
            for m in mppis:
                a = _select(rows, m, ref)
                if not a or not b:
                    continue
                ta = np.array([r["ms_per_step"] for r in a], dtype=float)
                tb = np.array([r["ms_per_step"] for r in b], dtype=float)
                timed = np.isfinite(ta).any() and np.isfinite(tb).any()  # else no mean
                ratio = float(np.nanmean(tb) / np.nanmean(ta)) if timed else np.nan
                pt = paired_test(ta, tb)
                pp = paired_test([r["rmse_pitch"] for r in a], [r["rmse_pitch"] for r in b])
                py = paired_test([r["rmse_yaw"] for r in a], [r["rmse_yaw"] for r in b])
                ratio_txt = f"{ratio:.1f}×" if math.isfinite(ratio) else "n/a"  # untimed
                lines.append(
                    f"| {ref or '**all references**'} | {m} | {ratio_txt} | {_p(pt.t_pvalue)} | "
                    f"{_p(pp.t_pvalue)} / {_p(pp.w_pvalue)} | {_p(py.t_pvalue)} / "
                    f"{_p(py.w_pvalue)} | {pp.mean_difference:+.3f} | {py.mean_difference:+.3f} |"
                )
    # Worst-case ratio over references, per controller: what the quality targets are about.
    lines += ["", "## Worst reference per controller (mean ratio over repeats)", "",
              "| Controller | worst ratio pitch | worst ratio yaw | mean ESS | dropped | "
              "skipped identifier updates |", "|---|---|---|---|---|---|"]
    for ctrl in dict.fromkeys(r["controller"] for r in rows):
        sel = [s for s in summ if s["controller"] == ctrl]
        # np.max, not max(): a NaN ratio is reported as the worst, whatever the row order
        # (Python's max returns NaN or skips it depending on where it stands).
        # An episode whose ratio is not finite (it diverged) is the worst there is.
        wp, wy = (math.inf if any(s[k].nonfinite for s in sel)
                  else float(np.max([s[k].mean for s in sel]))
                  for k in ("ratio_pitch", "ratio_yaw"))
        ess_values = np.array([s["ess_mean"].mean for s in sel], dtype=float)
        # MPC has no ESS: all NaN (np.nanmean would warn "Mean of empty slice").
        ess = np.nanmean(ess_values) if np.isfinite(ess_values).any() else float("nan")
        dropped = sum(s["dropped"].mean * s["n"] for s in sel)
        skipped = sum(s["skipped_updates"].mean * s["n"] for s in sel)
        ess_txt = f"{ess:.1f}" if np.isfinite(ess) else "n/a"
        lines.append(
            f"| {ctrl} | {wp:.3f} | {wy:.3f} | {ess_txt} | {int(dropped)} | {int(skipped)} |"
        )
    return "\n".join(lines) + "\n"


def _tracking(value: MeanStd, digits: int) -> str:
    """A tracking cell: ``mean ± std`` over the finite episodes, and how many were not
    finite (left out of the mean, they went unreported before)."""
    text = value.format(digits)
    if value.nonfinite:
        text += f" ({value.nonfinite} of {value.n + value.nonfinite} not finite)"
    return text


_COLORS = ("tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:cyan")


def fig4(
    references: Mapping[str, np.ndarray],
    sims: Mapping[str, Any],
    layout: Sequence[tuple[str, int]],
) -> Any:
    """Paper Fig. 4: reference (red) and every controller's true tip path, one panel per
    reference, all repeats overlaid, in the pitch–yaw plane.

    ``sims`` maps a controller name to its :class:`~i2ris_torch.sim.SimResult` or to the
    ``(B, S, D)`` true states themselves (a run folder's kept tip paths).

    Raises:
        TypeError: ``references`` or ``sims`` is not a mapping.
        ValueError: ``references`` is empty (no panel to draw).
    """
    for arg, value in (("references", references), ("sims", sims)):
        if not isinstance(value, Mapping):
            raise TypeError(f"{arg} must be a mapping of name to data, got "
                            f"{type(value).__name__}")
    if not references:
        # Zero panels made the column count 0, and the layout a ZeroDivisionError.
        raise ValueError("references is empty: fig4 draws one panel per reference")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(references)
    n = len(names)
    cols = min(n, 5)
    rows_ = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows_, cols, figsize=(3.2 * cols, 3.2 * rows_), squeeze=False)
    for i, name in enumerate(names):
        ax = axes[i // cols][i % cols]
        ref = references[name]
        for j, (ctrl, sim) in enumerate(sims.items()):
            state = (sim.state.detach().cpu().numpy() if hasattr(sim, "state")
                     else np.asarray(sim))
            idx = [b for b, (nm, _) in enumerate(layout) if nm == name]
            for k, b in enumerate(idx):
                ax.plot(state[b, :, 0], state[b, :, 1], color=_COLORS[j % len(_COLORS)],
                        lw=0.7, alpha=0.6, label=ctrl if k == 0 else None)
        ax.plot(ref[:, 0], ref[:, 1], color="red", lw=1.2, ls="--", label="reference")
        ax.set_title(name.replace("_", " "))
        ax.set_xlabel("pitch (deg)")
        ax.set_ylabel("yaw (deg)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    for j in range(n, rows_ * cols):
        axes[j // cols][j % cols].axis("off")
    axes[0][0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig
