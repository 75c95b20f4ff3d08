"""Draw the bench loops and the coupling: data vs the fitted ``gmr_hysteresis`` plant
(docs/method.md §10), with the static GMR of the same data for comparison.

    python train/plot_hysteresis.py [--bench realistic|default] [--out docs/hysteresis_loops.png]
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

from i2ris_torch.config import GMRConfig  # noqa: E402
from i2ris_torch.data import (  # noqa: E402
    DOF_NAMES,
    REALISTIC_BENCH_CSV,
    hysteresis_width,
    load_bench_data,
    single_motor_segment,
)
from i2ris_torch.models.hysteresis import (  # noqa: E402
    HysteresisPlant,
    data_loop_width,
    hysteresis_asset_dir,
    triangle_loop_width,
    triangle_sweep,
)
from i2ris_torch.models.plant import I2RISPlant  # noqa: E402
from i2ris_torch.results import check_figure_file  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _segment(theta: np.ndarray, dof: int) -> slice:
    seg = single_motor_segment(theta, dof)
    return seg if seg.stop - seg.start >= 0.1 * theta.shape[0] else slice(0, theta.shape[0])


def draw(bench: str, out: Path) -> Path:
    """Write the figure to ``out``; return the path."""
    data = load_bench_data(REALISTIC_BENCH_CSV if bench == "realistic" else None)
    plant = HysteresisPlant.pretrained(bench, dtype=torch.float64)
    meta = HysteresisPlant.asset_metadata(hysteresis_asset_dir(bench))
    static = I2RISPlant.fit(GMRConfig(**meta["gmr_config"]), data=data)
    theta_t = torch.from_numpy(data.theta)
    _, m_plant = plant.noise_free_path(theta_t)
    m_plant = m_plant.numpy()
    m_static = static.mean(theta_t).detach().numpy()
    rising = np.diff(data.theta, axis=0, prepend=data.theta[:1]) > 0  # (T, D)

    fig, axes = plt.subplots(2, 3, figsize=(16, 9.5), constrained_layout=True)
    widths = {"data": [], "hysteresis plant": [], "static GMR": []}
    for i, name in enumerate(DOF_NAMES):
        ax = axes[0, i]
        seg = _segment(data.theta, i)
        th, x = data.theta[seg, i], data.x[seg, i]
        up = rising[seg, i]
        ax.plot(th[up], x[up], ".", ms=2, color="tab:orange", alpha=0.35, label="data, rising")
        ax.plot(th[~up], x[~up], ".", ms=2, color="tab:green", alpha=0.35,
                label="data, falling")
        ax.plot(th, m_plant[seg, i], color="tab:red", lw=0.9,
                label=f"hysteresis plant (r = {float(plant.play_width[i]):.3f} rad)")
        ax.plot(th, m_static[seg, i], color="k", lw=0.9, ls="--", label="static GMR")
        ax.set_xlim(-1.6, 1.6)
        lim = np.abs(x[np.abs(th) < 1.6]).max() * 1.05
        ax.set_ylim(-lim, lim)
        w_data = data_loop_width(data.theta, data.x, i)
        w_plant = triangle_loop_width(plant, i)
        path = triangle_sweep()
        m_tri = static.mean(torch.as_tensor(path)[:, None].expand(-1, 2))[:, i].detach().numpy()
        w_static = hysteresis_width(path, m_tri)
        widths["data"].append(w_data)
        widths["hysteresis plant"].append(w_plant)
        widths["static GMR"].append(w_static)
        part = "its own motor alone" if seg.stop - seg.start < data.theta.shape[0] else "all data"
        ax.set_title(f"{name} vs its own motor ({part}): loop {w_data:.2f}° (data), "
                     f"{w_plant:.2f}° (plant)", fontsize=10)
        ax.set_xlabel(f"θ_{name} [rad]")
        ax.set_ylabel(f"{name} [deg]")
        ax.legend(loc="upper left", fontsize=8, markerscale=4)
        ax.grid(alpha=0.3)

    ax = axes[0, 2]
    pos = np.arange(len(DOF_NAMES))
    for k, (label, vals) in enumerate(widths.items()):
        ax.bar(pos + (k - 1) * 0.27, vals, 0.27, label=label)
        for p, v in zip(pos, vals, strict=True):
            ax.text(p + (k - 1) * 0.27, v + 0.05, f"{v:.2f}", ha="center", fontsize=8)
    ax.axhspan(3.0, 5.0, color="tab:blue", alpha=0.08, label="real robot: 3–5°")
    ax.set_xticks(pos, DOF_NAMES)
    ax.set_ylabel("loop width near the centre [deg]")
    ax.set_title("rising vs falling branch (hysteresis_width, |θ| ≤ 0.5 rad)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")

    # Coupling: each DoF against the other motor, on the part where only that motor moves.
    jac = plant.jacobian(torch.zeros(1, 2, dtype=torch.float64))[0]
    for col, (dof, motor) in enumerate(((0, 1), (1, 0))):
        ax = axes[1, col]
        seg = _segment(data.theta, motor)
        th = data.theta[seg, motor]
        ax.plot(th, data.x[seg, dof], ".", ms=2, color="tab:blue", alpha=0.35,
                label=f"data ({DOF_NAMES[motor]} motor alone)")
        ax.plot(th, m_plant[seg, dof], color="tab:red", lw=0.9, label="hysteresis plant")
        ax.plot(th, m_static[seg, dof], color="k", lw=0.9, ls="--", label="static GMR")
        ratio = float(jac[dof, motor] / jac[dof, dof])
        ax.set_title(f"{DOF_NAMES[dof]} vs the {DOF_NAMES[motor]} motor: "
                     f"{float(jac[dof, motor]):.2f} deg/rad at the centre "
                     f"({ratio:.2f} x own)", fontsize=10)
        ax.set_xlabel(f"θ_{DOF_NAMES[motor]} [rad]")
        ax.set_ylabel(f"{DOF_NAMES[dof]} [deg]")
        ax.legend(loc="upper left", fontsize=8, markerscale=4)
        ax.grid(alpha=0.3)

    ax = axes[1, 2]
    joint = slice(_segment(data.theta, 1).stop, data.theta.shape[0])
    if joint.stop - joint.start < 10:
        joint = slice(0, data.theta.shape[0])
    t = data.time[joint]
    ax.plot(t, data.x[joint, 0], ".", ms=2, color="tab:blue", alpha=0.4, label="pitch, data")
    ax.plot(t, m_plant[joint, 0], color="tab:red", lw=0.8, label="hysteresis plant")
    ax.plot(t, m_static[joint, 0], color="k", lw=0.8, ls="--", label="static GMR")
    for name, m in (("plant", m_plant), ("static", m_static)):
        rms = float(np.sqrt(np.mean((data.x[joint, 0] - m[joint, 0]) ** 2)))
        ax.plot([], [], " ", label=f"RMS data − {name}: {rms:.2f}°")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("pitch [deg]")
    ax.set_title("both motors at once: pitch follows both (static GMR: own motor only)",
                 fontsize=10)
    ax.legend(loc="upper left", fontsize=8, markerscale=4)
    ax.grid(alpha=0.3)

    fig.suptitle(f"gmr_hysteresis plant on {Path(meta['bench_data_file']).name}: "
                 f"GMR of the tip angle given the motors' play states (docs/method.md §10)")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", choices=("realistic", "default"), default="realistic")
    parser.add_argument("--out", default=str(ROOT / "docs" / "hysteresis_loops.png"))
    args = parser.parse_args(argv)
    try:
        path = draw(args.bench, check_figure_file(args.out))
    except (ValueError, OSError, KeyError) as err:
        print(f"plot_hysteresis: {err}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
