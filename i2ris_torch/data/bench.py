"""Synthetic free-motion bench data for the two DoFs of the I2RIS (SPEC §2).

No public experimental data set exists, so the plant is fit to data made here. The generator
is deterministic given :class:`~i2ris_torch.config.BenchDataConfig` (its ``seed`` feeds a
local ``numpy.random.Generator``; nothing is seeded globally).

Per DoF, with the motor angle ``theta[t]`` (rad) of a chain of continuous sweeps:

1. ``phi = theta - motor_offset_rad``;
2. two generalised play operators (backlash, the dead zone at reversal)
   ``p_i[t] = min(phi + r_i(phi), max(phi - r_i(phi), p_i[t-1]))`` with half-widths
   ``r_i(phi) = r_i (1 + asymmetry tanh(phi / asymmetry_scale_rad))`` (asymmetric rising and
   falling branches);
3. ``p = (1 - w) p_1 + w p_2`` (the second, wider stage changes the loop with amplitude);
4. saturation envelope ``x = S tanh(g p / S) + offset_deg`` (slope ``g`` near the centre);
5. camera noise ``N(0, camera_noise_std_deg^2)`` on the measured angle.

Shapes: ``T`` samples, ``D`` = 2 DoFs (pitch, yaw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import BenchDataConfig, DoFBenchConfig

__all__ = [
    "BenchData",
    "DEFAULT_BENCH_CSV",
    "DOF_NAMES",
    "CSV_COLUMNS",
    "generate_bench_data",
    "load_bench_data",
    "motor_sweeps",
    "hysteresis",
    "hysteresis_width",
]

DOF_NAMES: tuple[str, ...] = ("pitch", "yaw")
CSV_COLUMNS: tuple[str, ...] = (
    "time_s", "theta_pitch_rad", "theta_yaw_rad", "pitch_deg", "yaw_deg"
)
DEFAULT_BENCH_CSV: Path = Path(__file__).resolve().parent / "bench_data.csv"

# Fixed text formats so that the shipped CSV is reproduced byte for byte.
_FORMATS = ("{:.1f}", "{:.6f}", "{:.6f}", "{:.4f}", "{:.4f}")


@dataclass(frozen=True)
class BenchData:
    """Bench recording of both DoFs.

    Attributes:
        time: ``(T,)`` seconds from the start.
        theta: ``(T, D)`` motor angles [rad] (known exactly from the encoder).
        x: ``(T, D)`` measured tip angles [deg] (camera noise included).
        x_true: ``(T, D)`` noise-free tip angles [deg]; ``None`` when read from a CSV.
    """

    time: np.ndarray
    theta: np.ndarray
    x: np.ndarray
    x_true: np.ndarray | None = None

    dof_names: tuple[str, ...] = DOF_NAMES

    def __len__(self) -> int:
        return int(self.time.shape[0])

    def transitions(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Consecutive pairs for identifiers: ``x[k]``, ``u[k] = theta[k+1] - theta[k]`` and
        ``x[k+1]``, each ``(T - 1, D)``."""
        return self.x[:-1], np.diff(self.theta, axis=0), self.x[1:]

    def to_csv_text(self) -> str:
        """The CSV text (header + one row per sample, fixed decimals, ``\\n`` line ends)."""
        cols = (self.time, self.theta[:, 0], self.theta[:, 1], self.x[:, 0], self.x[:, 1])
        lines = [",".join(CSV_COLUMNS)]
        for row in zip(*cols, strict=True):
            lines.append(",".join(f.format(float(v)) for f, v in zip(_FORMATS, row, strict=True)))
        return "\n".join(lines) + "\n"

    def to_csv(self, path: str | Path) -> Path:
        """Write :meth:`to_csv_text` to ``path`` (parents created) and return the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "w", newline="\n", encoding="ascii") as fh:
            fh.write(self.to_csv_text())
        return path


def _wave(kind: str, phase: np.ndarray, width: float) -> np.ndarray:
    """Unit waveform of ``phase`` (cycles), 0 at phase 0 and rising, period 1."""
    if kind == "sine":
        return np.sin(2.0 * math.pi * phase)
    # Continuous (triangular) sawtooth: rises -1 -> 1 over ``width`` of the period, falls back
    # over the rest; shifted by width/2 so that it starts at 0 going up, like the sine.
    s = np.mod(phase + 0.5 * width, 1.0)
    return np.where(s < width, -1.0 + 2.0 * s / width, 1.0 - 2.0 * (s - width) / (1.0 - width))


def motor_sweeps(cfg: BenchDataConfig) -> np.ndarray:
    """Motor angle of the sweep chain (before the per-DoF direction), ``(T,)`` [rad].

    Each sweep is ``q = q_max exp(-decay f t) (w(f t) + bias) + offset_rad`` for ``cycles``
    periods (SPEC §2). The chain starts at rest at 0; a linear ramp at ``bridge_speed_rad_s``
    joins any two pieces that do not meet, so the signal has no jumps (PITFALLS). Values are
    clipped to ``±motor_range_rad``.
    """
    dt = 1.0 / cfg.rate_hz
    max_step = cfg.bridge_speed_rad_s * dt
    pieces: list[np.ndarray] = []
    last = 0.0

    def bridge(start: float, end: float) -> None:
        gap = end - start
        if abs(gap) <= 1e-12:
            return
        n = max(1, math.ceil(abs(gap) / max_step - 1e-9))
        pieces.append(start + gap * np.arange(n) / n)

    for q_max in cfg.amplitudes_rad:
        for kind in cfg.waveforms:
            for f in cfg.frequencies_hz:
                duration = cfg.cycles / f
                n = max(1, round(duration * cfg.rate_hz))
                t = np.arange(n + 1) * dt  # + the end point, which the next piece starts at
                env = q_max * np.exp(-cfg.decay * f * t)
                q = env * (_wave(kind, f * t, cfg.sawtooth_width) + cfg.bias) + cfg.offset_rad
                bridge(last, float(q[0]))
                pieces.append(q[:-1])
                last = float(q[-1])
    bridge(last, 0.0)  # come back to rest
    pieces.append(np.array([0.0]))
    theta = np.concatenate(pieces)
    return np.clip(theta, -cfg.motor_range_rad, cfg.motor_range_rad)


def _play(phi: np.ndarray, r: float, cfg: DoFBenchConfig) -> np.ndarray:
    """Generalised play operator with motor-dependent half-width; starts centred on phi[0]."""
    width = r * (1.0 + cfg.asymmetry * np.tanh(phi / cfg.asymmetry_scale_rad))  # (T,)
    lo, hi = phi - width, phi + width
    out = np.empty_like(phi)
    p = float(phi[0])
    for t in range(phi.shape[0]):
        p = min(hi[t], max(lo[t], p))
        out[t] = p
    return out


def hysteresis(theta: np.ndarray, cfg: DoFBenchConfig) -> np.ndarray:
    """Noise-free tip angle [deg] of one DoF for the motor path ``theta`` ``(T,)`` [rad]."""
    phi = np.asarray(theta, dtype=np.float64) - cfg.motor_offset_rad
    p = (1.0 - cfg.stage2_weight) * _play(phi, cfg.play_rad, cfg) + cfg.stage2_weight * _play(
        phi, cfg.play2_rad, cfg
    )
    s = cfg.saturation_deg
    return s * np.tanh(cfg.gain_deg_per_rad * p / s) + cfg.offset_deg


def generate_bench_data(cfg: BenchDataConfig | None = None) -> BenchData:
    """Generate the bench data set of SPEC §2 (deterministic given ``cfg``).

    Both DoFs follow the same sweep chain, each in its own ``first_direction``; the camera
    noise is drawn from ``numpy.random.default_rng(cfg.seed)`` as one ``(T, D)`` array.
    """
    cfg = BenchDataConfig() if cfg is None else cfg
    base = motor_sweeps(cfg)  # (T,)
    dofs = (cfg.pitch, cfg.yaw)
    theta = np.stack(
        [base if d.first_direction == "up" else 0.0 - base for d in dofs], axis=1
    )  # (T, D)
    x_true = np.stack([hysteresis(theta[:, i], d) for i, d in enumerate(dofs)], axis=1)
    rng = np.random.default_rng(cfg.seed)
    noise = rng.normal(0.0, 1.0, size=x_true.shape) * cfg.camera_noise_std_deg
    time = np.arange(base.shape[0]) / cfg.rate_hz
    return BenchData(time=time, theta=theta, x=x_true + noise, x_true=x_true)


def hysteresis_width(
    theta: np.ndarray, x: np.ndarray, window_rad: float = 0.5, bin_rad: float = 0.05
) -> float:
    """Loop width near the centre [deg]: mean over motor-angle bins in ``|theta| <=
    window_rad`` of ``mean(x | falling) - mean(x | rising)`` (model-free; noise averages out).

    Args:
        theta: ``(T,)`` motor angles [rad] of one DoF, in time order.
        x: ``(T,)`` tip angles [deg].
    """
    theta = np.asarray(theta, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    step = np.diff(theta)
    th, xx = theta[1:], x[1:]
    edges = np.arange(-window_rad, window_rad + 0.5 * bin_rad, bin_rad)
    gaps = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        inside = (th >= lo) & (th < hi)
        up, down = inside & (step > 0), inside & (step < 0)
        if up.any() and down.any():
            gaps.append(xx[down].mean() - xx[up].mean())
    return float(np.mean(gaps)) if gaps else float("nan")


def load_bench_data(path: str | Path | None = None) -> BenchData:
    """Read a bench CSV (default: the shipped ``bench_data.csv``, see ``data/README.md``).

    Raises:
        ValueError: the file is missing, has other columns, or holds non-numeric values;
            the message names the file.
    """
    path = DEFAULT_BENCH_CSV if path is None else Path(path)
    try:
        with open(path, encoding="ascii") as fh:
            header = fh.readline().strip()
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot read bench data: {err}") from None
    if tuple(header.split(",")) != CSV_COLUMNS:
        raise ValueError(f"{path}: expected columns {','.join(CSV_COLUMNS)}, got {header!r}")
    try:
        table = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise ValueError(f"{path}: malformed bench data: {err}") from None
    if table.shape[0] < 2 or table.shape[1] != len(CSV_COLUMNS) or not np.isfinite(table).all():
        raise ValueError(f"{path}: bench data must have >= 2 finite rows of "
                         f"{len(CSV_COLUMNS)} columns, got shape {table.shape}")
    return BenchData(time=table[:, 0], theta=table[:, 1:3], x=table[:, 3:5])
