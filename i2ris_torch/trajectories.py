"""Reference trajectories: the paper's five (Fig. 4), a generalization suite, user ones.

All references are ``(T, D)`` arrays of tip angles in degrees, columns ``(pitch, yaw)``;
pitch is drawn on the horizontal axis of the pitch–yaw plane, so a "horizontal" shape has
the larger amplitude in pitch. One control step per point: a step of the reference is a
step of the closed loop, so speeds are in degrees per step. The robot starts at rest at a
reference's first point (``experiment.start: reference``).

The paper's five (:data:`REFERENCE_NAMES`) are ovals, infinity signs and a star of 5–10°,
one cycle per episode; the settings of ``configs/tuned.yaml`` were chosen on them. The
generalization suite (:data:`GENERALIZATION_SUITE`, names :data:`SUITE_NAMES`) judges those
settings on references they were never tuned on (``docs/method.md`` §9, evaluation
protocol). The tuning suite (:data:`TUNING_SUITE`, names :data:`TUNING_NAMES`, all
``tune_*``) is a third, disjoint set for choosing settings (``experiment.tuning_references``,
``eval/tune.py``, ``eval/ablation_mppi.py``): a setting is picked there and reported on the
other two. The suites are built from parametrized families, each a builder with explicit parameters
in degrees and cycles per episode:

* :func:`lissajous` – multi-frequency Lissajous curves (frequency ratio, phase, cycles);
* :func:`ellipse` – ovals and circles of any size, cycles per episode;
* :func:`rounded_polygon` – regular polygons with rounded corners, from a circle
  (``sharpness=0``) to sharp vertices (``sharpness=1``, curvature limited only by the step);
* :func:`spiral` – Archimedean spirals in or out;
* :func:`offset_shape` – any shape moved off the centre of the workspace;
* :func:`hold_then_move` – piecewise-constant targets joined by short minimum-jerk moves;
* :func:`random_smooth` – seeded band-limited random curves (Fourier terms up to a cutoff).

Every builder is deterministic, returns float64 ``(T, 2)`` and refuses a curve that leaves
±:data:`MAX_ANGLE_DEG` (the robot's range is about ±45°). :func:`reference_stats` measures
the peak speed, curvature and amplitudes of any reference; at T = 200 the suite spans
0.32–1.36 °/step and curvatures from a 15° circle's to sharp polygon corners.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .types import real_number, require_path, whole_number

__all__ = [
    "reference_key",
    "REFERENCE_NAMES",
    "SUITE_NAMES",
    "GENERALIZATION_SUITE",
    "TUNING_NAMES",
    "TUNING_SUITE",
    "MAX_ANGLE_DEG",
    "reference_trajectory",
    "reference_stats",
    "lissajous",
    "ellipse",
    "rounded_polygon",
    "spiral",
    "offset_shape",
    "hold_then_move",
    "random_smooth",
    "load_reference",
    "resolve_references",
]

MAX_ANGLE_DEG = 40.0
"""Largest tip angle [deg] any built-in reference may ask for, per DoF."""


# --- The paper's five references (Fig. 4). Kept bit-identical: do not touch. -------------

def _oval(s: np.ndarray, a_pitch: float, a_yaw: float) -> np.ndarray:
    ang = 2.0 * math.pi * s
    return np.stack([a_pitch * np.cos(ang), a_yaw * np.sin(ang)], axis=-1)


def _infinity(s: np.ndarray, a_pitch: float, a_yaw: float) -> np.ndarray:
    # Lemniscate of Gerono: the long axis is the one driven at the base frequency.
    ang = 2.0 * math.pi * s
    if a_pitch >= a_yaw:
        return np.stack([a_pitch * np.sin(ang), a_yaw * np.sin(2.0 * ang)], axis=-1)
    return np.stack([a_pitch * np.sin(2.0 * ang), a_yaw * np.sin(ang)], axis=-1)


def _star(s: np.ndarray, inner: float = 5.0, outer: float = 10.0) -> np.ndarray:
    # Ten vertices alternating outer/inner radius, first tip pointing up (+yaw), sampled
    # uniformly in arc length so that every step asks for the same distance.
    k = np.arange(11)
    ang = math.pi / 2.0 + k * math.pi / 5.0
    rad = np.where(k % 2 == 0, outer, inner)
    verts = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=-1)  # (11, 2), closed
    seg = np.linalg.norm(np.diff(verts, axis=0), axis=-1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    arc = s * cum[-1]
    pitch = np.interp(arc, cum, verts[:, 0])
    yaw = np.interp(arc, cum, verts[:, 1])
    return np.stack([pitch, yaw], axis=-1)


_BUILDERS = {
    "horizontal_oval": lambda s: _oval(s, 10.0, 5.0),
    "vertical_oval": lambda s: _oval(s, 5.0, 10.0),
    "horizontal_infinity": lambda s: _infinity(s, 10.0, 5.0),
    "vertical_infinity": lambda s: _infinity(s, 5.0, 10.0),
    "star": lambda s: _star(s, 5.0, 10.0),
}

REFERENCE_NAMES: tuple[str, ...] = tuple(_BUILDERS)


# --- Generalization families ----------------------------------------------------------------


def _phase(num_points: int) -> np.ndarray:
    # The same integer rule as reference_trajectory: a string or None failed inside int().
    n = whole_number("num_points", num_points)
    if n < 2:
        raise ValueError(f"num_points must be an integer >= 2, got {num_points}")
    return np.linspace(0.0, 1.0, n)


def _real(name: str, value: Any) -> None:
    """Raise unless ``value`` is a finite real number (numpy scalars too): a string or None
    failed later in the curve's arithmetic (numpy's UFuncTypeError) without naming it."""
    real_number(name, value, finite=True)


def _finish(points: np.ndarray, where: str) -> np.ndarray:
    out = np.ascontiguousarray(points, dtype=np.float64)
    if not np.isfinite(out).all():
        raise ValueError(f"{where}: the curve is not finite")
    peak = float(np.abs(out).max())
    if peak > MAX_ANGLE_DEG + 1e-9:
        raise ValueError(
            f"{where}: the curve reaches {peak:.2f} deg, beyond ±{MAX_ANGLE_DEG} deg"
        )
    return out


def lissajous(
    num_points: int = 200,
    amp_pitch_deg: float = 10.0,
    amp_yaw_deg: float = 10.0,
    freq_pitch: float = 3.0,
    freq_yaw: float = 2.0,
    phase_deg: float = 90.0,
    cycles: float = 1.0,
) -> np.ndarray:
    """A multi-frequency Lissajous curve.

    With ``s = k / (T - 1)``, ``k = 0..T-1``::

        pitch = amp_pitch_deg · sin(2π · freq_pitch · cycles · s + phase_deg)
        yaw   = amp_yaw_deg   · sin(2π · freq_yaw   · cycles · s)

    Args:
        num_points: T.
        amp_pitch_deg, amp_yaw_deg: amplitudes [deg].
        freq_pitch, freq_yaw: oscillations of each DoF per cycle (their ratio shapes the
            figure; integers close it).
        phase_deg: phase of pitch ahead of yaw [deg]. With integer frequencies the figure
            degenerates into an open arc traced back and forth when
            ``phase_deg ≡ 90° - (2m + 1) · 90° · freq_pitch / freq_yaw (mod 180°)`` for some
            integer m, e.g. 1:2 at 45°, 2:3 at 30° or 90°; 3:2 at 90° and 2:3 at 0° are
            as far from it as can be.
        cycles: repetitions of the figure per episode. The peak pitch speed is
            ``2π · amp_pitch_deg · freq_pitch · cycles / (T - 1)`` [deg/step].

    Returns:
        ``(T, 2)`` float64 ``(pitch, yaw)`` [deg].
    """
    for name, value in (("amp_pitch_deg", amp_pitch_deg), ("amp_yaw_deg", amp_yaw_deg),
                        ("freq_pitch", freq_pitch), ("freq_yaw", freq_yaw),
                        ("phase_deg", phase_deg), ("cycles", cycles)):
        _real(name, value)
    s = _phase(num_points)
    w = 2.0 * math.pi * cycles * s
    pitch = amp_pitch_deg * np.sin(freq_pitch * w + math.radians(phase_deg))
    yaw = amp_yaw_deg * np.sin(freq_yaw * w)
    return _finish(np.stack([pitch, yaw], axis=-1), "lissajous")


def ellipse(
    num_points: int = 200,
    amp_pitch_deg: float = 10.0,
    amp_yaw_deg: float = 5.0,
    cycles: float = 1.0,
    start_angle_deg: float = 0.0,
) -> np.ndarray:
    """An axis-aligned ellipse (a circle for equal amplitudes), counter-clockwise.

    ``pitch = amp_pitch_deg · cos(θ)``, ``yaw = amp_yaw_deg · sin(θ)`` with
    ``θ = start_angle_deg + 360° · cycles · s``, ``s = k / (T - 1)``; the paper's horizontal
    oval is ``ellipse(T, 10, 5)`` (up to rounding).

    Args:
        num_points: T.
        amp_pitch_deg, amp_yaw_deg: semi-axes [deg].
        cycles: laps per episode.
        start_angle_deg: polar angle of the first point [deg].

    Returns:
        ``(T, 2)`` float64 ``(pitch, yaw)`` [deg].
    """
    for name, value in (("amp_pitch_deg", amp_pitch_deg), ("amp_yaw_deg", amp_yaw_deg),
                        ("cycles", cycles), ("start_angle_deg", start_angle_deg)):
        _real(name, value)
    s = _phase(num_points)
    ang = math.radians(start_angle_deg) + 2.0 * math.pi * cycles * s
    pts = np.stack([amp_pitch_deg * np.cos(ang), amp_yaw_deg * np.sin(ang)], axis=-1)
    return _finish(pts, "ellipse")


def rounded_polygon(
    num_points: int = 200,
    sides: int = 4,
    radius_deg: float = 10.0,
    sharpness: float = 1.0,
    rotation_deg: float = 90.0,
    cycles: float = 1.0,
) -> np.ndarray:
    """A regular polygon with rounded corners, traced counter-clockwise at constant speed.

    The sharp polygon has its vertices on a circle of ``radius_deg`` centred at the origin,
    the first at polar angle ``rotation_deg``. Rounding keeps the sides' lines and replaces
    each corner by a circular arc of radius ``ρ = (1 - sharpness) · radius_deg · cos(π/sides)``
    tangent to both sides: ``sharpness = 1`` is the sharp polygon (the path turns by
    ``360°/sides`` within one step, the largest curvature a step allows), ``sharpness = 0``
    is the inscribed circle of radius ``radius_deg · cos(π/sides)``. The curve starts at the
    middle of the first corner (the first vertex when sharp) and is sampled uniformly in arc
    length, so every step asks for ``perimeter · cycles / (T - 1)`` degrees (a little less
    where a step cuts a sharp corner).

    Args:
        num_points: T.
        sides: number of sides (>= 3).
        radius_deg: circumradius of the sharp polygon [deg].
        sharpness: in ``[0, 1]``, 1 = sharp corners.
        rotation_deg: polar angle of the first vertex [deg]; 90 points it up (+yaw).
        cycles: laps per episode.

    Returns:
        ``(T, 2)`` float64 ``(pitch, yaw)`` [deg].
    """
    for name, value in (("sides", sides), ("radius_deg", radius_deg), ("sharpness", sharpness),
                        ("rotation_deg", rotation_deg), ("cycles", cycles)):
        _real(name, value)
    if int(sides) != sides or sides < 3:
        raise ValueError(f"sides must be an integer >= 3, got {sides}")
    if not 0.0 <= sharpness <= 1.0:
        raise ValueError(f"sharpness must lie in [0, 1], got {sharpness}")
    if radius_deg <= 0.0:
        raise ValueError(f"radius_deg must be > 0, got {radius_deg}")
    n = int(sides)
    half = math.pi / n
    apothem = radius_deg * math.cos(half)
    rho = (1.0 - sharpness) * apothem
    inner = (apothem - rho) / math.cos(half)  # circumradius of the polygon of arc centres
    side = 2.0 * (apothem - rho) * math.tan(half)
    arc_half = rho * half  # arc length of half a corner
    unit = 2.0 * arc_half + side  # vertex-to-vertex arc length

    s = _phase(num_points)
    u = np.mod(s * cycles, 1.0) * (n * unit)
    j = np.clip(np.floor(u / unit), 0, n - 1)
    v = u - j * unit
    phi = math.radians(rotation_deg) + j * (2.0 * half)
    centre = inner * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
    centre_next = inner * np.stack([np.cos(phi + 2.0 * half), np.sin(phi + 2.0 * half)], -1)
    rho_div = rho if rho > 0.0 else 1.0  # arcs have zero length when sharp
    # First half-corner: around the arc centre of vertex j.
    psi1 = phi + v / rho_div
    p1 = centre + rho * np.stack([np.cos(psi1), np.sin(psi1)], axis=-1)
    # Side j: offset by rho along its outward normal.
    normal = np.stack([np.cos(phi + half), np.sin(phi + half)], axis=-1)
    t = np.clip((v - arc_half) / side, 0.0, 1.0)[:, None] if side > 0.0 else np.zeros((len(s), 1))
    p2 = centre + rho * normal + t * (centre_next - centre)
    # Second half-corner: around the arc centre of vertex j + 1.
    psi3 = phi + half + (v - arc_half - side) / rho_div
    p3 = centre_next + rho * np.stack([np.cos(psi3), np.sin(psi3)], axis=-1)
    piece = np.where(v < arc_half, 0, np.where(v < arc_half + side, 1, 2))[:, None]
    pts = np.where(piece == 0, p1, np.where(piece == 1, p2, p3))
    return _finish(pts, "rounded_polygon")


def spiral(
    num_points: int = 200,
    r_start_deg: float = 0.0,
    r_end_deg: float = 12.0,
    turns: float = 3.0,
    start_angle_deg: float = 0.0,
) -> np.ndarray:
    """An Archimedean spiral, counter-clockwise, out (``r_end > r_start``) or in.

    ``r = r_start + (r_end - r_start) · s`` and ``θ = start_angle + 360° · turns · s`` with
    ``s = k / (T - 1)``; ``pitch = r cos θ``, ``yaw = r sin θ``. Uniform in angle, so the
    speed grows with the radius, peaking at
    ``sqrt((r_end - r_start)² + (2π · turns · max r)²) / (T - 1)`` [deg/step].

    Args:
        num_points: T.
        r_start_deg, r_end_deg: radii of the first and last points [deg] (>= 0).
        turns: revolutions per episode.
        start_angle_deg: polar angle of the first point [deg].

    Returns:
        ``(T, 2)`` float64 ``(pitch, yaw)`` [deg].
    """
    for name, value in (("r_start_deg", r_start_deg), ("r_end_deg", r_end_deg),
                        ("turns", turns), ("start_angle_deg", start_angle_deg)):
        _real(name, value)
    if r_start_deg < 0.0 or r_end_deg < 0.0:
        raise ValueError(f"radii must be >= 0, got {r_start_deg}, {r_end_deg}")
    s = _phase(num_points)
    r = r_start_deg + (r_end_deg - r_start_deg) * s
    ang = math.radians(start_angle_deg) + 2.0 * math.pi * turns * s
    return _finish(np.stack([r * np.cos(ang), r * np.sin(ang)], axis=-1), "spiral")


def offset_shape(points: Any, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """Any ``(T, 2)`` reference moved so that its origin lies at ``(pitch_deg, yaw_deg)``.

    Args:
        points: ``(T, 2)`` ``(pitch, yaw)`` [deg], e.g. a builder's output.
        pitch_deg, yaw_deg: the offset [deg].

    Returns:
        ``(T, 2)`` float64 ``points + (pitch_deg, yaw_deg)``.
    """
    _real("pitch_deg", pitch_deg)
    _real("yaw_deg", yaw_deg)
    arr = _check_points(points, "offset_shape")
    return _finish(arr + np.array([pitch_deg, yaw_deg], dtype=np.float64), "offset_shape")


def hold_then_move(
    num_points: int,
    targets: Sequence[Sequence[float]],
    transition_steps: int,
) -> np.ndarray:
    """Piecewise-constant targets joined by short smooth moves.

    The episode is cut into ``K = len(targets)`` segments starting at
    ``b_j = round(j · T / K)``. Segment 0 holds ``targets[0]``; segment ``j >= 1`` moves from
    ``targets[j-1]`` to ``targets[j]`` along the straight line with the minimum-jerk profile
    ``σ(τ) = 10τ³ - 15τ⁴ + 6τ⁵``, ``τ = (k - b_j) / transition_steps``, and holds
    ``targets[j]`` (exactly, not to rounding) from ``k = b_j + transition_steps`` on. The
    peak speed of a move of length ``d`` is about ``1.875 d / transition_steps`` [deg/step].

    Args:
        num_points: T.
        targets: K >= 1 points ``(pitch, yaw)`` [deg].
        transition_steps: steps per move (>= 1, at most the shortest segment).

    Returns:
        ``(T, 2)`` float64 ``(pitch, yaw)`` [deg].
    """
    _phase(num_points)
    try:
        tgt = np.asarray(targets, dtype=np.float64)
    except (TypeError, ValueError):
        # Ragged or non-numeric: numpy's message spoke of an "inhomogeneous shape".
        raise ValueError("targets must be (K >= 1, 2) points [pitch, yaw] of numbers, got "
                         f"{targets!r:.80}") from None
    if tgt.ndim != 2 or tgt.shape[1] != 2 or len(tgt) < 1:
        raise ValueError(f"targets must be (K >= 1, 2) points, got shape {tgt.shape}")
    _real("transition_steps", transition_steps)
    if int(transition_steps) != transition_steps or transition_steps < 1:
        raise ValueError(f"transition_steps must be an integer >= 1, got {transition_steps}")
    T, K, d = int(num_points), len(tgt), int(transition_steps)
    bounds = [round(j * T / K) for j in range(K + 1)]
    if K > 1 and min(np.diff(bounds[1:])) < d:
        raise ValueError(
            f"segments of {min(np.diff(bounds[1:]))} steps are shorter than "
            f"transition_steps={d}: use fewer targets, more points or shorter moves"
        )
    out = np.empty((T, 2))
    for j in range(K):
        out[bounds[j] : bounds[j + 1]] = tgt[j]
        if j == 0:
            continue
        k = np.arange(bounds[j] + 1, bounds[j] + d)  # strictly inside the move
        tau = (k - bounds[j]) / d
        sigma = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
        out[k] = tgt[j - 1] + sigma[:, None] * (tgt[j] - tgt[j - 1])
        out[bounds[j]] = tgt[j - 1]
    return _finish(out, "hold_then_move")


_DENSE = 4096  # samples per episode on which random_smooth is scaled (independent of T)


def random_smooth(
    num_points: int = 200,
    seed: int = 0,
    cutoff_cycles: int = 3,
    amplitude_deg: float = 10.0,
    decay: float = 1.0,
) -> np.ndarray:
    """A seeded smooth random closed curve, band-limited to ``cutoff_cycles`` per episode.

    Per DoF ``x(s) = c · Σ_{m=1}^{M} (a_m cos 2πms + b_m sin 2πms)``, ``M = cutoff_cycles``,
    ``s = k / (T - 1)``, with ``a_m, b_m ~ N(0, m^(-2·decay))`` drawn from
    ``numpy.random.default_rng(seed)`` (pitch's coefficients first). ``c`` scales each DoF so
    that its largest ``|x|`` over the episode (on a fine grid) is ``amplitude_deg``. No term
    above ``M``: the first ``T - 1`` points have no DFT energy above bin ``M`` beyond
    rounding, and the curve closes (the last point equals the first). The shape depends on
    ``seed`` only, not on T.

    Args:
        num_points: T.
        seed: seed of the generator.
        cutoff_cycles: highest frequency [cycles per episode], >= 1.
        amplitude_deg: peak ``|angle|`` per DoF [deg].
        decay: spectral decay of the coefficients' standard deviation, ``m^(-decay)``.

    Returns:
        ``(T, 2)`` float64 ``(pitch, yaw)`` [deg].
    """
    # numpy's own messages named no argument ("expected non-negative integer").
    seed = whole_number("seed", seed)
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    for name, value in (("cutoff_cycles", cutoff_cycles), ("amplitude_deg", amplitude_deg),
                        ("decay", decay)):
        _real(name, value)
    if int(cutoff_cycles) != cutoff_cycles or cutoff_cycles < 1:
        raise ValueError(f"cutoff_cycles must be an integer >= 1, got {cutoff_cycles}")
    if amplitude_deg < 0.0:
        raise ValueError(f"amplitude_deg must be >= 0, got {amplitude_deg}")
    s = _phase(num_points)
    m = np.arange(1, int(cutoff_cycles) + 1, dtype=np.float64)
    rng = np.random.default_rng(seed)
    coef = rng.standard_normal((2, 2, len(m))) * m ** (-decay)  # (DoF, cos/sin, M)

    def series(t: np.ndarray) -> np.ndarray:
        ang = 2.0 * math.pi * t[:, None] * m  # (N, M)
        return np.cos(ang) @ coef[:, 0].T + np.sin(ang) @ coef[:, 1].T  # (N, 2)

    peak = np.abs(series(np.linspace(0.0, 1.0, _DENSE + 1))).max(axis=0)
    scale = np.where(peak > 0.0, amplitude_deg / np.where(peak > 0.0, peak, 1.0), 0.0)
    return _finish(series(s) * scale, "random_smooth")


def reference_stats(points: Any, min_speed_deg_per_step: float = 1e-3) -> dict[str, Any]:
    """Speeds, curvature and amplitudes of a ``(T, 2)`` reference [deg], per control step.

    * ``peak_speed_deg_per_step``: ``max_k ||r[k+1] - r[k]||`` (Euclidean, both DoFs);
      ``peak_delta_deg_per_step``: ``(pitch, yaw)`` of ``max_k |r[k+1] - r[k]|`` per DoF;
      ``mean_speed_deg_per_step`` and ``path_length_deg`` (sum of the steps).
    * ``peak_curvature_per_deg``: ``max_k |r' × r''| / |r'|³`` [1/deg] with the central
      differences ``r' = (r[k+1] - r[k-1]) / 2``, ``r'' = r[k+1] - 2 r[k] + r[k-1]``,
      ``k = 1..T-2``. Points where ``|r'| < min_speed_deg_per_step`` (holds, the turning
      points of a back-and-forth move) are skipped: there the ratio is rounding divided by
      ~0. 0 when no point is left. On a circle of radius R with step angle h it gives
      ``1 / (R cos²(h/2))``, i.e. ``1/R`` up to ``h²/4`` relative.
    * ``amplitude_deg``: half the peak-to-peak range per DoF; ``centre_deg``: the middle of
      that range; ``max_abs_deg``: largest ``|angle|`` per DoF.

    Args:
        points: ``(T >= 2, 2)`` ``(pitch, yaw)`` [deg].
        min_speed_deg_per_step: speed below which the curvature is not evaluated.

    Returns:
        dict of floats (scalars) and ``(pitch, yaw)`` tuples of floats.
    """
    _real("min_speed_deg_per_step", min_speed_deg_per_step)
    if min_speed_deg_per_step < 0.0:
        # A NaN skipped every point (curvature 0); a negative one is the same as 0.
        raise ValueError(f"min_speed_deg_per_step must be >= 0, got {min_speed_deg_per_step}")
    r = _check_points(points, "reference_stats")
    step = np.diff(r, axis=0)
    speed = np.linalg.norm(step, axis=1)
    kappa = 0.0
    if len(r) >= 3:
        d1 = 0.5 * (r[2:] - r[:-2])
        d2 = r[2:] - 2.0 * r[1:-1] + r[:-2]
        v = np.linalg.norm(d1, axis=1)
        ok = v >= min_speed_deg_per_step
        if ok.any():
            cross = np.abs(d1[ok, 0] * d2[ok, 1] - d1[ok, 1] * d2[ok, 0])
            kappa = float((cross / v[ok] ** 3).max())
    lo, hi = r.min(axis=0), r.max(axis=0)

    def pair(x: np.ndarray) -> tuple[float, float]:
        return (float(x[0]), float(x[1]))

    return {
        "num_points": len(r),
        "peak_speed_deg_per_step": float(speed.max()),
        "peak_delta_deg_per_step": pair(np.abs(step).max(axis=0)),
        "mean_speed_deg_per_step": float(speed.mean()),
        "path_length_deg": float(speed.sum()),
        "peak_curvature_per_deg": kappa,
        "amplitude_deg": pair(0.5 * (hi - lo)),
        "centre_deg": pair(0.5 * (hi + lo)),
        "max_abs_deg": pair(np.abs(r).max(axis=0)),
    }


# --- The suite: named members, each a function of T -------------------------------------

_HOLD_TARGETS = ((0.0, 0.0), (8.0, 0.0), (8.0, 8.0), (-6.0, 4.0), (-6.0, -8.0), (0.0, 0.0))

GENERALIZATION_SUITE: dict[str, Callable[[int], np.ndarray]] = {
    # 3:2 Lissajous, 10° x 8°, one figure per episode.
    "lissajous_3x2": lambda n: lissajous(n, 10.0, 8.0, 3.0, 2.0, 90.0, 1.0),
    # 2:3 Lissajous, 12° x 10°, phase 0, one figure: fast on both DoFs at once.
    "lissajous_fast": lambda n: lissajous(n, 12.0, 10.0, 2.0, 3.0, 0.0, 1.0),
    # Axis-aligned square, half-side 8.5°, sharp corners, two laps.
    "polygon_square_sharp": lambda n: rounded_polygon(n, 4, 12.0, 1.0, 45.0, 2.0),
    # Hexagon of 12° with half-rounded corners (arc radius ~5.2°), one lap.
    "polygon_hexagon_round": lambda n: rounded_polygon(n, 6, 12.0, 0.5, 90.0, 1.0),
    # Triangle of 14°, nearly sharp corners (arc radius 0.7°), 1.5 laps.
    "polygon_triangle_sharp": lambda n: rounded_polygon(n, 3, 14.0, 0.9, 90.0, 1.5),
    # From the centre out to 12° in three turns: slow start, fast finish.
    "spiral_out": lambda n: spiral(n, 0.0, 12.0, 3.0, 0.0),
    # From 15° in to 3° in two turns, starting at the bottom.
    "spiral_in": lambda n: spiral(n, 15.0, 3.0, 2.0, -90.0),
    # The paper's horizontal oval (10° x 5°) centred at (8°, -6°).
    "offcentre_oval": lambda n: offset_shape(ellipse(n, 10.0, 5.0), 8.0, -6.0),
    # Six held targets joined by minimum-jerk moves of T/10 steps (19 at T = 200).
    "hold_move_steps": lambda n: hold_then_move(n, _HOLD_TARGETS, max(1, n // 10)),
    # Band-limited random curves, 12° peak, up to 3 cycles per episode.
    "random_smooth_s1": lambda n: random_smooth(n, 1, 3, 12.0),
    "random_smooth_s2": lambda n: random_smooth(n, 2, 3, 12.0),
    # A 15° circle, one lap.
    "large_circle_15deg": lambda n: ellipse(n, 15.0, 15.0, 1.0),
}
"""The generalization suite: name -> builder of its ``(T, 2)`` points [deg] for T points.

Speeds are per step, so they scale with ``1 / (T - 1)``: the suite is sized for T = 200.
"""

SUITE_NAMES: tuple[str, ...] = tuple(GENERALIZATION_SUITE)

TUNING_SUITE: dict[str, Callable[[int], np.ndarray]] = {
    # Three cycles of a 1:2 Lissajous: the "several cycles per episode" case.
    "tune_lissajous_3cycle": lambda n: lissajous(n, 8.0, 6.0, 1.0, 2.0, 90.0, 3.0),
    "tune_random_smooth_s7": lambda n: random_smooth(n, 7, 3, 10.0),
    "tune_pentagon_sharp": lambda n: rounded_polygon(n, 5, 11.0, 1.0, 0.0, 1.0),
    # Moves of 15 steps at T = 200, scaled with T so that shorter episodes still build.
    "tune_hold_move": lambda n: hold_then_move(
        n, ((0.0, 0.0), (-8.0, 4.0), (6.0, 6.0), (6.0, -6.0), (0.0, 0.0)),
        max(1, round(15 * n / 200)),
    ),
    # Slow ones, like the paper's five: a setting must not lose there.
    "tune_ellipse_slow": lambda n: ellipse(n, 8.0, 6.0, 1.0, 45.0),
    "tune_spiral_slow": lambda n: spiral(n, 2.0, 8.0, 1.0, 90.0),
}
"""The tuning suite: slow and fast, curved and cornered, none of them in the two report
sets (the paper's five and :data:`GENERALIZATION_SUITE`). Choose settings here and on
``experiment.tuning_seeds``; report them on the others."""

TUNING_NAMES: tuple[str, ...] = tuple(TUNING_SUITE)

_SUITES: dict[str, Callable[[int], np.ndarray]] = {**GENERALIZATION_SUITE, **TUNING_SUITE}


def reference_trajectory(name: str, num_points: int = 200) -> np.ndarray:
    """A built-in reference: one of the paper's five or a member of a suite.

    Args:
        name: one of :data:`REFERENCE_NAMES`, :data:`SUITE_NAMES` or :data:`TUNING_NAMES`.
        num_points: T, number of points (for the paper's five the last equals the first).

    Returns:
        ``(T, 2)`` float64 array ``(pitch, yaw)`` in degrees.

    Raises:
        ValueError: an unknown name or fewer than 2 points.
        TypeError: ``name`` is not a string or ``num_points`` is not an integer.
    """
    num_points = whole_number("num_points", num_points)
    if not isinstance(name, str):
        # A list failed as "unhashable type" in the name lookup.
        raise TypeError(f"name must be a reference name (str), got {name!r} "
                        f"({type(name).__name__})")
    if name not in _BUILDERS and name not in _SUITES:
        raise ValueError(
            f"unknown reference {name!r}; choose one of {list(REFERENCE_NAMES)}, "
            f"{list(SUITE_NAMES)} or {list(TUNING_NAMES)}"
        )
    if num_points < 2:
        raise ValueError(f"num_points must be >= 2, got {num_points}")
    if name in _SUITES:
        return _SUITES[name](num_points)
    s = np.linspace(0.0, 1.0, num_points)
    return _BUILDERS[name](s)


def _check_points(points: Any, where: str) -> np.ndarray:
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: points must be numbers [pitch, yaw]") from None
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 2:
        raise ValueError(f"{where}: expected (T >= 2, 2) points [pitch, yaw], got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{where}: points contain NaN or inf")
    return arr


def load_reference(path: str | Path) -> np.ndarray:
    """A user reference from a CSV with columns ``pitch,yaw`` in degrees (header required).

    Returns:
        ``(T, 2)`` float64 array.

    Raises:
        TypeError: ``path`` is not a path.
        ValueError: naming the file, when it is missing, unreadable (e.g. not UTF-8 text),
            has no ``pitch``/``yaw`` columns or non-numeric values, or its curve leaves
            ±:data:`MAX_ANGLE_DEG` as the built-in references may not.
    """
    p = require_path("path", path)
    if not p.is_file():
        raise ValueError(f"{p}: reference file not found")
    try:
        with p.open(newline="") as fh:
            reader = csv.DictReader(fh)
            fields = reader.fieldnames or []
            if "pitch" not in fields or "yaw" not in fields:
                raise ValueError(f"{p}: CSV needs columns 'pitch' and 'yaw' (deg), got {fields}")
            try:
                rows = [[float(r["pitch"]), float(r["yaw"])] for r in reader]
            except UnicodeDecodeError:
                raise  # a bad byte past the first buffer: not a number's fault
            except (TypeError, ValueError):
                raise ValueError(f"{p}: non-numeric pitch/yaw value") from None
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        # A binary file's UnicodeDecodeError named no file (results.read_results_csv's rule).
        raise ValueError(f"{p}: cannot read the reference CSV ({err})") from None
    return _finish(_check_points(rows, str(p)), str(p))


def reference_key(name: str) -> str:
    """The name a run reports a requested reference under (its rows' ``reference``): the file
    stem of a ``.csv`` path, else the name itself."""
    return Path(name).stem if name.endswith(".csv") else name


def resolve_references(
    names: Sequence[str], num_points: int, custom: Mapping[str, Any] | None = None
) -> dict[str, np.ndarray]:
    """Map each requested reference to its ``(T, 2)`` points.

    Each entry of ``names`` is a built-in name (:data:`REFERENCE_NAMES`,
    :data:`SUITE_NAMES`, :data:`TUNING_NAMES`), a key of ``custom`` (a list of
    ``[pitch, yaw]`` points given in YAML) or the path of a CSV file.
    """
    if isinstance(names, str):
        # A bare string would be read as its characters ('s', 't', ...).
        raise TypeError(f"names must be a sequence of reference names, got the string "
                        f"{names!r}; pass [{names!r}]")
    if not isinstance(names, Sequence):
        raise TypeError(f"names must be a sequence of reference names, got "
                        f"{type(names).__name__}")
    if custom is not None and not isinstance(custom, Mapping):
        # dict() of a list failed with "cannot convert dictionary update sequence".
        raise TypeError(f"custom must be a mapping of reference name to [pitch, yaw] points, "
                        f"got {type(custom).__name__}")
    custom = dict(custom or {})
    for key in custom:
        if key in _BUILDERS or key in _SUITES:
            raise ValueError(f"experiment.custom_references.{key}: the name of a built-in "
                             "reference; give the custom one another name")
    out: dict[str, np.ndarray] = {}
    for name in names:
        if not isinstance(name, str):
            raise TypeError(f"reference names must be strings, got {name!r} "
                            f"({type(name).__name__})")
        key = reference_key(name)
        if key in out:
            raise ValueError(f"reference {key!r} is named twice (as {name!r}); a run reports "
                             "each reference once")
        if name in _BUILDERS or name in _SUITES:
            out[name] = reference_trajectory(name, num_points)
        elif name in custom:
            out[name] = _custom_points(custom[name], name)
        elif name.endswith(".csv"):
            out[Path(name).stem] = load_reference(name)
        else:
            raise ValueError(
                f"unknown reference {name!r}: use one of {list(REFERENCE_NAMES)}, "
                f"{list(SUITE_NAMES)}, {list(TUNING_NAMES)}, a key of "
                "experiment.custom_references, or a .csv path"
            )
    for key, pts in custom.items():
        if key not in out and key not in names:
            _custom_points(pts, key)
    return out


def _custom_points(points: Any, key: str) -> np.ndarray:
    """A custom reference's points, held to the built-ins' ±MAX_ANGLE_DEG (``_finish``): a
    curve out to 1e6 deg ran and reported an RMSE of 1e6."""
    where = f"experiment.custom_references.{key}"
    return _finish(_check_points(points, where), where)
