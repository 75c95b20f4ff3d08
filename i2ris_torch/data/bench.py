"""Synthetic free-motion bench data for the two DoFs of the I2RIS (docs/method.md §2).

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

Cross-coupling (docs/method.md §10, off by default): with ``BenchDataConfig.coupling`` C the
per-motor play outputs ``p_j`` (step 3, in rad of motor angle) are mixed *before* the
envelopes, ``q_d = sum_j C[d][j] p_j`` and ``x_d = S_d tanh(g_d q_d / S_d) + offset_d``: the
other motor acts through its own cable slack, and near the centre DoF d moves by
``g_d C[d][j]`` deg per rad of motor j. ``excitation="independent"`` drives the motors
separately and then together at unrelated frequencies, so that the coupling is identifiable
(:func:`motor_angles`). :func:`realistic_bench_config` is the preset of the shipped
``bench_data_realistic.csv``.

Shapes: ``T`` samples, ``D`` = 2 DoFs (pitch, yaw).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..config import BenchDataConfig, DoFBenchConfig
from ..types import DOF_NAMES, require_instance

__all__ = [
    "BenchData",
    "DEFAULT_BENCH_CSV",
    "REALISTIC_BENCH_CSV",
    "DOF_NAMES",
    "CSV_COLUMNS",
    "generate_bench_data",
    "load_bench_data",
    "motor_sweeps",
    "hysteresis",
    "hysteresis_width",
    "motor_angles",
    "play_output",
    "tip_envelope",
    "realistic_bench_config",
    "single_motor_segment",
]

CSV_COLUMNS: tuple[str, ...] = (
    "time_s", "theta_pitch_rad", "theta_yaw_rad", "pitch_deg", "yaw_deg"
)
DEFAULT_BENCH_CSV: Path = Path(__file__).resolve().parent / "bench_data.csv"
#: The coupled bench recording with the real robot's loop widths (docs/method.md §10), made by
#: ``python train/make_bench_data.py --config configs/realistic.yaml --out <this path>``.
REALISTIC_BENCH_CSV: Path = Path(__file__).resolve().parent / "bench_data_realistic.csv"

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


def motor_sweeps(
    cfg: BenchDataConfig, frequency_scale: float = 1.0, phase_cycles: float = 0.0
) -> np.ndarray:
    """Motor angle of the sweep chain (before the per-DoF direction), ``(T,)`` [rad].

    Each sweep is ``q = q_max exp(-decay f t) (w(f t) + bias) + offset_rad`` for ``cycles``
    periods (docs/method.md §2). The chain starts at rest at 0; a linear ramp at
    ``bridge_speed_rad_s`` joins any two pieces that do not meet, so the signal has no jumps
    (docs/method.md §11). Values are clipped to ``±motor_range_rad``.

    Args:
        cfg: the sweep settings.
        frequency_scale: multiplies every ``frequencies_hz`` (1: the configured chain).
        phase_cycles: added to the waveform's phase ``f t`` (0: every sweep starts at 0
            rising; otherwise the ramp from the previous piece absorbs the offset).
    """
    if not (math.isfinite(frequency_scale) and frequency_scale > 0):
        raise ValueError(f"frequency_scale must be a positive number, got {frequency_scale!r}")
    if not math.isfinite(phase_cycles):
        raise ValueError(f"phase_cycles must be finite, got {phase_cycles!r}")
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
            for f0 in cfg.frequencies_hz:
                f = f0 if frequency_scale == 1.0 else f0 * frequency_scale
                duration = cfg.cycles / f
                n = max(1, round(duration * cfg.rate_hz))
                t = np.arange(n + 1) * dt  # + the end point, which the next piece starts at
                env = q_max * np.exp(-cfg.decay * f * t)
                phase = f * t if phase_cycles == 0.0 else f * t + phase_cycles
                q = env * (_wave(kind, phase, cfg.sawtooth_width) + cfg.bias) + cfg.offset_rad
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


def play_output(theta: np.ndarray, cfg: DoFBenchConfig) -> np.ndarray:
    """Mixed play output ``p = (1 - w) p_1 + w p_2`` [rad] of one motor path ``theta (T,)``
    (steps 1-3 of the module docstring)."""
    phi = np.asarray(theta, dtype=np.float64) - cfg.motor_offset_rad
    return (1.0 - cfg.stage2_weight) * _play(phi, cfg.play_rad, cfg) + cfg.stage2_weight * _play(
        phi, cfg.play2_rad, cfg
    )


def tip_envelope(q: np.ndarray, cfg: DoFBenchConfig) -> np.ndarray:
    """Saturation envelope ``S tanh(g q / S) + offset_deg`` [deg] of a play output ``q`` [rad]
    (step 4)."""
    s = cfg.saturation_deg
    return s * np.tanh(cfg.gain_deg_per_rad * q / s) + cfg.offset_deg


def hysteresis(theta: np.ndarray, cfg: DoFBenchConfig) -> np.ndarray:
    """Noise-free tip angle [deg] of one DoF for the motor path ``theta`` ``(T,)`` [rad]."""
    return tip_envelope(play_output(theta, cfg), cfg)


def _signed(base: np.ndarray, dof: DoFBenchConfig) -> np.ndarray:
    return base if dof.first_direction == "up" else 0.0 - base


def motor_angles(cfg: BenchDataConfig) -> np.ndarray:
    """Both motors' angles ``(T, D)`` [rad] for ``cfg.excitation`` (docs/method.md §10).

    ``shared``: the one chain of :func:`motor_sweeps` on both motors, each in its own
    ``first_direction``. ``independent``: three consecutive parts, each starting and ending at
    rest at 0: the pitch motor's chain with yaw at 0; the yaw motor's chain with pitch at 0;
    then both at once, pitch on the configured chain and yaw on the chain with frequencies
    and cycles x ``joint_frequency_ratio`` (so every sweep lasts as long as pitch's) and
    phase + ``joint_phase_cycles`` (the shorter chain rests at 0 until the longer ends).
    The single-motor parts measure each DoF's own loop (:func:`single_motor_segment`); the
    joint part makes the encoders uncorrelated.
    """
    base = motor_sweeps(cfg)  # (T,)
    dofs = (cfg.pitch, cfg.yaw)
    if cfg.excitation == "shared":
        return np.stack([_signed(base, d) for d in dofs], axis=1)  # (T, D)
    zeros = np.zeros_like(base)
    # Same number of seconds per sweep (cycles x ratio at frequencies x ratio): both move
    # for the whole joint part.
    ratio = cfg.joint_frequency_ratio
    other = motor_sweeps(dataclasses.replace(cfg, cycles=cfg.cycles * ratio), ratio,
                         cfg.joint_phase_cycles)
    n = max(base.shape[0], other.shape[0])
    joint_p = np.concatenate([base, np.zeros(n - base.shape[0])])
    joint_y = np.concatenate([other, np.zeros(n - other.shape[0])])
    pitch = np.concatenate([base, zeros, joint_p])
    yaw = np.concatenate([zeros, base, joint_y])
    return np.stack([_signed(pitch, cfg.pitch), _signed(yaw, cfg.yaw)], axis=1)


def generate_bench_data(cfg: BenchDataConfig | None = None) -> BenchData:
    """Generate the bench data set of docs/method.md §2 (deterministic given ``cfg``).

    With the defaults both DoFs follow the same sweep chain, each in its own
    ``first_direction``, and each tip angle depends on its own motor only; ``excitation`` and
    ``coupling`` (docs/method.md §10) are described in the module docstring. The camera noise
    is drawn from ``numpy.random.default_rng(cfg.seed)`` as one ``(T, D)`` array.
    """
    cfg = BenchDataConfig() if cfg is None else cfg
    require_instance("cfg", cfg, BenchDataConfig)
    dofs = (cfg.pitch, cfg.yaw)
    theta = motor_angles(cfg)  # (T, D)
    identity = tuple(map(tuple, cfg.coupling)) == ((1.0, 0.0), (0.0, 1.0))
    if identity:
        x_true = np.stack([hysteresis(theta[:, i], d) for i, d in enumerate(dofs)], axis=1)
    else:
        p = np.stack([play_output(theta[:, i], d) for i, d in enumerate(dofs)], axis=1)
        q = p @ np.asarray(cfg.coupling, dtype=np.float64).T  # q_d = sum_j C[d][j] p_j
        x_true = np.stack([tip_envelope(q[:, i], d) for i, d in enumerate(dofs)], axis=1)
    rng = np.random.default_rng(cfg.seed)
    noise = rng.normal(0.0, 1.0, size=x_true.shape) * cfg.camera_noise_std_deg
    time = np.arange(theta.shape[0]) / cfg.rate_hz
    return BenchData(time=time, theta=theta, x=x_true + noise, x_true=x_true)


def realistic_bench_config() -> BenchDataConfig:
    """Bench settings with the real I2RIS's figures (docs/method.md §10): the shipped
    ``bench_data_realistic.csv`` (the ``bench`` section of ``configs/realistic.yaml``).

    Gains near the centre 13 deg/rad (pitch) and 21 deg/rad (yaw); pitch also follows the yaw
    motor with ``C[0][1] = 0.67`` (8.7 deg/rad) and yaw ignores the pitch motor; play widths
    giving 3-5 deg loops; camera noise 0.3 deg; independent motor excitation.
    """
    _DoF = DoFBenchConfig
    return BenchDataConfig(
        seed=0,
        amplitudes_rad=(3.0, 1.0),
        frequencies_hz=(0.05, 0.1),
        cycles=2.0,
        camera_noise_std_deg=0.3,
        pitch=_DoF(gain_deg_per_rad=13.0, saturation_deg=45.0, play_rad=0.11, play2_rad=0.29,
                   stage2_weight=0.3, asymmetry=0.2, first_direction="up"),
        yaw=_DoF(gain_deg_per_rad=21.0, saturation_deg=60.0, play_rad=0.07, play2_rad=0.175,
                 stage2_weight=0.25, asymmetry=0.2, offset_deg=1.0, first_direction="down"),
        coupling=((1.0, 0.67), (0.0, 1.0)),
        excitation="independent",
    )


def single_motor_segment(theta: np.ndarray, dof: int) -> slice:
    """Longest run of samples in which only motor ``dof`` moves (every other motor constant),
    e.g. the single-motor part of an ``independent`` recording: the loop of DoF ``dof`` on
    its own motor is ``hysteresis_width(theta[seg, dof], x[seg, dof])`` there, free of the
    other motor's contribution.

    Args:
        theta: ``(T, D)`` motor angles [rad].
        dof: index of the moving motor.
    """
    theta = np.asarray(theta, dtype=np.float64)
    if theta.ndim != 2 or not 0 <= dof < theta.shape[1]:
        raise ValueError(f"theta must have shape (T, D) with dof in [0, D), got shape "
                         f"{theta.shape} and dof {dof!r}")
    others = np.delete(theta, dof, axis=1)
    still = np.concatenate([[True], (np.diff(others, axis=0) == 0).all(axis=1)])  # (T,)
    best, start, best_range = 0, 0, (0, 0)
    for t, ok in enumerate(still):
        if not ok:
            start = t
        elif t - start + 1 > best:
            best, best_range = t - start + 1, (start, t + 1)
    return slice(*best_range)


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
