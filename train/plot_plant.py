"""Draw the bench data with the fitted GMR mean ± 2σ per DoF (like the paper's Fig. 3).

    python train/plot_plant.py [--data CSV] [--out docs/plant_fit.png]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from i2ris_torch.data import DOF_NAMES, load_bench_data  # noqa: E402
from i2ris_torch.models.plant import I2RISPlant  # noqa: E402
from i2ris_torch.results import check_figure_file  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def draw(data_path: str | None, out: Path) -> Path:
    data = load_bench_data(data_path)
    plant = I2RISPlant.pretrained(dtype=torch.float64)
    lo, hi = plant.limits.motor_min, plant.limits.motor_max
    grid = torch.linspace(lo, hi, 701, dtype=torch.float64)[:, None].expand(-1, 2)
    mean, var = plant.predict(grid)
    std = var.sqrt()
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), constrained_layout=True,
                             gridspec_kw={"height_ratios": [2, 1]}, sharex=True)
    theta_t = torch.from_numpy(data.theta)
    resid = data.x - plant.mean(theta_t).numpy()  # (T, D) data about the GMR mean
    rising = np.diff(data.theta, axis=0, prepend=data.theta[:1]) > 0  # (T, D)
    for i, name in enumerate(DOF_NAMES):
        ax, low = axes[0, i], axes[1, i]
        g = grid[:, i].numpy()
        m, s = mean[:, i].numpy(), std[:, i].numpy()
        ax.plot(data.theta[:, i], data.x[:, i], ".", ms=1.5, color="tab:blue", alpha=0.5,
                label=f"bench data (n={len(data)})")
        ax.fill_between(g, m - 2 * s, m + 2 * s, color="tab:red", alpha=0.2, label="GMR ± 2σ")
        ax.plot(g, m, color="tab:red", lw=1.8, label=f"GMR mean (K={plant.gmrs[i].num_components})")
        slope = float(plant.slope(grid[350:351])[0, i])
        ax.set_title(f"{name}: slope at centre {slope:.1f} deg/rad")
        ax.set_ylabel(f"{name} [deg]")
        ax.legend(loc="upper left", fontsize=8)
        for mask, colour, label in ((rising[:, i], "tab:orange", "rising"),
                                    (~rising[:, i], "tab:green", "falling")):
            low.plot(data.theta[mask, i], resid[mask, i], ".", ms=1.5, color=colour, alpha=0.5,
                     label=label)
        low.fill_between(g, -2 * s, 2 * s, color="tab:red", alpha=0.15, label="± 2σ")
        low.axhline(0.0, color="tab:red", lw=1.0)
        low.set_ylabel("data − GMR mean [deg]")
        low.set_xlabel("motor angle θ [rad]")
        low.legend(loc="upper left", fontsize=8, ncol=3, markerscale=4)
        for a in (ax, low):
            a.set_xlim(lo, hi)
            a.grid(alpha=0.3)
    fig.suptitle("GMM–GMR plant fitted on the synthetic bench data "
                 "(lower: the hysteresis loop about the mean)")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None, help="bench CSV (default: the shipped one)")
    parser.add_argument("--out", default=str(ROOT / "docs" / "plant_fit.png"))
    args = parser.parse_args(argv)
    try:
        path = draw(args.data, check_figure_file(args.out))
    except (ValueError, OSError) as err:
        print(f"plot_plant: {err}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
