"""Reference trajectories of the paper's experiment (SPEC §8) and user-supplied ones.

All references are ``(T, D)`` arrays of tip angles in degrees, columns ``(pitch, yaw)``;
pitch is drawn on the horizontal axis of the pitch–yaw plane, so a "horizontal" shape has
the larger amplitude in pitch. Closed shapes end where they start.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["REFERENCE_NAMES", "reference_trajectory", "load_reference", "resolve_references"]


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


def reference_trajectory(name: str, num_points: int = 200) -> np.ndarray:
    """One of the paper's five references.

    Args:
        name: one of :data:`REFERENCE_NAMES`.
        num_points: T, number of points (the last equals the first).

    Returns:
        ``(T, 2)`` float64 array ``(pitch, yaw)`` in degrees.
    """
    if name not in _BUILDERS:
        raise ValueError(f"unknown reference {name!r}; choose one of {list(REFERENCE_NAMES)}")
    if num_points < 2:
        raise ValueError(f"num_points must be >= 2, got {num_points}")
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
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: reference file not found")
    with p.open(newline="") as fh:
        reader = csv.DictReader(fh)
        fields = reader.fieldnames or []
        if "pitch" not in fields or "yaw" not in fields:
            raise ValueError(f"{p}: CSV needs columns 'pitch' and 'yaw' (deg), got {fields}")
        try:
            rows = [[float(r["pitch"]), float(r["yaw"])] for r in reader]
        except (TypeError, ValueError):
            raise ValueError(f"{p}: non-numeric pitch/yaw value") from None
    return _check_points(rows, str(p))


def resolve_references(
    names: Sequence[str], num_points: int, custom: Mapping[str, Any] | None = None
) -> dict[str, np.ndarray]:
    """Map each requested reference to its ``(T, 2)`` points.

    Each entry of ``names`` is a built-in name, a key of ``custom`` (a list of
    ``[pitch, yaw]`` points given in YAML) or the path of a CSV file.
    """
    custom = dict(custom or {})
    out: dict[str, np.ndarray] = {}
    for name in names:
        if name in _BUILDERS:
            out[name] = reference_trajectory(name, num_points)
        elif name in custom:
            out[name] = _check_points(custom[name], f"experiment.custom_references.{name}")
        elif name.endswith(".csv"):
            out[Path(name).stem] = load_reference(name)
        else:
            raise ValueError(
                f"unknown reference {name!r}: use one of {list(REFERENCE_NAMES)}, a key of "
                "experiment.custom_references, or a .csv path"
            )
    for key, pts in custom.items():
        if key not in out and key not in names:
            _check_points(pts, f"experiment.custom_references.{key}")
    return out
