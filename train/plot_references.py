"""Draw the generalization suite like the paper's Fig. 4: one pitch–yaw panel per reference.

    python train/plot_references.py [--num-points 200] [--out docs/generalization_suite.png]

Each panel shows the curve (yaw vs pitch, degrees, start marked), its name, peak speed
[deg/step] and peak curvature [1/deg] from :func:`i2ris_torch.trajectories.reference_stats`.
Also prints the stats as a Markdown table.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from i2ris_torch.results import check_figure_file  # noqa: E402
from i2ris_torch.trajectories import (  # noqa: E402
    SUITE_NAMES,
    reference_stats,
    reference_trajectory,
)

ROOT = Path(__file__).resolve().parent.parent


def table(num_points: int) -> str:
    """Markdown table of the suite's stats at ``num_points`` points."""
    lines = [
        "| reference | peak speed (deg/step) | peak pitch, yaw step (deg) | peak curvature "
        "(1/deg) | amplitude pitch, yaw (deg) | max abs (deg) |",
        "|---|---|---|---|---|---|",
    ]
    for name in SUITE_NAMES:
        st = reference_stats(reference_trajectory(name, num_points))
        dp, dy = st["peak_delta_deg_per_step"]
        ap, ay = st["amplitude_deg"]
        lines.append(
            f"| {name} | {st['peak_speed_deg_per_step']:.3f} | {dp:.3f}, {dy:.3f} | "
            f"{st['peak_curvature_per_deg']:.3f} | {ap:.2f}, {ay:.2f} | "
            f"{max(st['max_abs_deg']):.2f} |"
        )
    return "\n".join(lines)


def draw(num_points: int, out: Path) -> Path:
    """Draw every suite member in its own panel and save the figure to ``out``."""
    n = len(SUITE_NAMES)
    cols = min(n, 4)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols, 3.3 * rows), squeeze=False)
    for i, name in enumerate(SUITE_NAMES):
        ax = axes[i // cols][i % cols]
        ref = reference_trajectory(name, num_points)
        st = reference_stats(ref)
        ax.plot(ref[:, 0], ref[:, 1], color="red", lw=1.2)
        ax.plot(ref[0, 0], ref[0, 1], "o", color="black", ms=4, label="start")
        ax.set_title(
            f"{name.replace('_', ' ')}\n"
            f"{st['peak_speed_deg_per_step']:.2f} °/step, "
            f"κ {st['peak_curvature_per_deg']:.2f} /°",
            fontsize=9,
        )
        ax.set_xlabel("pitch (deg)")
        ax.set_ylabel("yaw (deg)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    for j in range(n, rows * cols):
        axes[j // cols][j % cols].axis("off")
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle(f"Generalization suite (T = {num_points}); never used for tuning", fontsize=11)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-points", type=int, default=200)
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "generalization_suite.png")
    args = ap.parse_args(argv)
    try:
        if args.num_points < 2:
            raise ValueError(f"--num-points {args.num_points}: must be >= 2")
        check_figure_file(args.out)
        print(table(args.num_points))
        print(f"wrote {draw(args.num_points, args.out)}")
    except (ValueError, OSError) as err:
        print(f"plot_references: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
