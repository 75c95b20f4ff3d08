"""The simulated I2RIS with hysteresis and cross-coupling: ``plant.model: gmr_hysteresis``
(``docs/method.md`` §10; disturbances and noise as in §2).

The static plant (:class:`~i2ris_torch.models.plant.I2RISPlant`) conditions the tip angle on
the motor angle alone and returns the middle of the bench loop. This plant keeps the loop: each
motor ``j`` drives a play (backlash) operator of half-width ``r_j`` [rad],

    p_j[k] = min(theta_j[k] + r_j, max(theta_j[k] - r_j, p_j[k-1]))      (the cable slack),

and DoF ``d``'s noise-free output is the conditional mean of a multi-input GMR,
``m_d = E[x_d | p_{I_d}]``, over the play states of its input motors ``I_d`` (its own motor
first; for a coupled robot also the motors it follows, e.g. pitch: ``(p_pitch, p_yaw)``). The
disturbances are the static plant's: ``x = m + load(m) + W`` (``output``) or the increment
form, ``W ~ N(0, c |m|)``, the camera ``z = x + V`` (:mod:`i2ris_torch.noise`), the motor
``theta <- clip(theta + u)``.

Fitting (:meth:`HysteresisPlant.fit`, ``train/fit_hysteresis_plant.py``):

1. *Play widths.* ``r_j`` is the width whose play state best explains DoF ``j``'s own output:
   a grid search (0 to 0.5 rad, refined to 1 mrad) on the residual of an additive
   piecewise-linear least-squares fit of ``x_j`` on the play states (fast proxy for the GMR).
2. *Coupling.* When the motor angles are not collinear (``|corr| < 0.9``; a shared sweep
   chain cannot tell the motors apart), motor ``j`` becomes an input of DoF ``d`` if it
   lowers that residual by at least ``coupling_threshold`` (5 %) of its own-motor value. On
   the realistic bench data pitch takes the yaw motor (-98 %) and yaw ignores the pitch motor
   (-0.5 %): the one-way coupling of the real robot.
3. *GMR.* One multi-input :class:`GaussianMixtureRegression` per DoF on its play states.
   Samples inside a run of ``min_rest_samples`` or more in which one of its input motors stands
   still are left out of that DoF's fit: they repeat one input value (the other motor of a
   single-motor sweep), and EM would collapse a component onto it, which makes the slope
   across it meaningless.

With every width 0 the play state is the motor angle and, with own-motor inputs, every GMR
is exactly the static plant's fit on the same data (same EM, same seed).

Starting at rest on a target (:meth:`HysteresisPlant.motor_angle_for`): an episode is taken
to start after the motors approached ``theta0`` from below, so :meth:`HysteresisPlant.reset`
puts the play states on the rising branch, ``p0 = theta0 - r``, and ``motor_angle_for``
inverts that branch (per-DoF bisection, Gauss-Seidel sweeps over the DoFs).

Shapes: ``B`` episodes, ``D`` = 2 DoFs, ``T`` samples. Units: theta, p, u in rad; x in deg.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..config import ControlLimits, GMRConfig, NoiseConfig, PlantConfig
from ..types import DOF_NAMES, PlantStep, real_number, require_generator, whole_number
from ._checks import check_dtype_device, grid_points
from .gmr import GaussianMixtureRegression
from .plant import ASSET_DIR, PlantSimulation, file_sha256, load_state, read_metadata, write_asset

__all__ = [
    "HysteresisPlant",
    "HYSTERESIS_ASSET_DIR",
    "PLANT_FILE",
    "METADATA_FILE",
    "hysteresis_asset_dir",
    "play_operator",
    "triangle_sweep",
    "triangle_loop_width",
    "data_loop_width",
    "fit_hysteresis_assets",
]

HYSTERESIS_ASSET_DIR: Path = ASSET_DIR / "hysteresis"
PLANT_FILE = "plant.pt"
METADATA_FILE = "plant.json"
_FORMAT = "i2ris_torch.hysteresis_plant"
_VERSION = 1
_GMR_KEYS = ("weights", "means", "covariances", "data_mean", "data_std", "_extra_state")
_COLLINEAR = 0.9  # |corr| of two motor angles above which a coupling is not identifiable
# Most samples of a triangle_sweep: 80 MB of float64, far above any plot or loop-width use.
_MAX_SWEEP_POINTS = 10_000_000


def hysteresis_asset_dir(bench_data: str = "realistic") -> Path:
    """Folder of the shipped hysteresis plant fitted on ``bench_data`` (``default`` or
    ``realistic``): ``i2ris_torch/assets/hysteresis/<bench_data>/``."""
    if bench_data not in ("default", "realistic"):
        raise ValueError(f"bench_data must be 'default' or 'realistic', got {bench_data!r}")
    return HYSTERESIS_ASSET_DIR / bench_data


# --------------------------------------------------------------------------------------------
# Play operator and sweeps (numpy; the plant advances its own state in torch)
# --------------------------------------------------------------------------------------------


def play_operator(
    theta: np.ndarray, width: Sequence[float] | np.ndarray, initial: np.ndarray | None = None
) -> np.ndarray:
    """Play (backlash) operator per motor along a path.

    ``p[t] = min(theta[t] + r, max(theta[t] - r, p[t-1]))`` with ``p[-1] = initial``
    (default ``theta[0]``: centred in the dead zone).

    Args:
        theta: ``(T, D)`` motor angles [rad] in time order.
        width: ``(D,)`` half-widths ``r >= 0`` [rad].
        initial: ``(D,)`` state before the first sample.

    Returns:
        ``(T, D)`` play states [rad].
    """
    th = np.asarray(theta, dtype=np.float64)
    if th.ndim != 2:
        raise ValueError(f"theta must have shape (T, D), got {th.shape}")
    if not np.isfinite(th).all():
        # min/max against NaN keep the other operand: the path would come back NaN silently.
        raise ValueError("theta must be finite")
    r = np.asarray(width, dtype=np.float64).reshape(-1)
    if r.shape != (th.shape[1],) or not np.isfinite(r).all() or (r < 0).any():
        raise ValueError(f"width must be {th.shape[1]} finite values >= 0, got {r.tolist()}")
    p0 = th[0] if initial is None else np.asarray(initial, dtype=np.float64).reshape(-1)
    if p0.shape != (th.shape[1],):
        raise ValueError(f"initial must have shape ({th.shape[1]},), got {p0.shape}")
    if not np.isfinite(p0).all():
        raise ValueError(f"initial must be finite, got {p0.tolist()}")
    out = np.empty_like(th)
    for j in range(th.shape[1]):
        out[:, j] = _play_1d(th[:, j], float(r[j]), float(p0[j]))
    return out


def _play_1d(theta: np.ndarray, r: float, p: float) -> np.ndarray:
    lo, hi = (theta - r).tolist(), (theta + r).tolist()
    out = []
    for a, b in zip(lo, hi, strict=True):
        p = min(b, max(a, p))
        out.append(p)
    return np.asarray(out, dtype=np.float64)


def triangle_sweep(amplitude: float = 1.5, cycles: int = 2, step: float = 0.05) -> np.ndarray:
    """Triangle motor path ``0 -> +A -> -A -> +A ...`` (``cycles`` full periods), ``(T,)`` [rad].

    Sampled at ``(k + 1/2) step`` for integers ``k`` from one index sequence, so the rising
    and falling branches visit bit-identical angles that sit mid-bin for
    :func:`~i2ris_torch.data.hysteresis_width` (bins of ``step``). Every reversal is a full
    one, so after the first ramp the path traces the major loop between about ``±A``.
    """
    real_number("amplitude", amplitude)
    real_number("step", step)
    cycles = whole_number("cycles", cycles)
    if not (amplitude > 0 and step > 0 and cycles >= 1):
        raise ValueError(f"need amplitude > 0, step > 0, cycles >= 1, got {amplitude}, "
                         f"{step}, {cycles}")
    points = (4 * cycles + 1) * max(1.0, amplitude / step) + 1  # float: inf stays comparable
    if not points <= _MAX_SWEEP_POINTS:
        raise ValueError(f"amplitude {amplitude} / step {step} with cycles {cycles} gives "
                         f"{points:.3g} points; at most {_MAX_SWEEP_POINTS:.0e} (a larger step)")
    n = max(1, round(amplitude / step))
    up = np.arange(0, n)
    period = np.concatenate([np.arange(n, -n - 1, -1), np.arange(-n + 1, n)])  # n .. -n .. n-1
    k = np.concatenate([up] + [period] * cycles + [np.array([n])])
    return (k + 0.5) * step


# --------------------------------------------------------------------------------------------
# Fitting helpers
# --------------------------------------------------------------------------------------------


def _hat_basis(v: np.ndarray, knots: int) -> np.ndarray:
    lo, hi = float(v.min()), float(v.max())
    if hi - lo <= 1e-12:
        return np.ones((v.shape[0], 1))
    grid = np.linspace(lo, hi, knots)
    h = grid[1] - grid[0]
    return np.clip(1.0 - np.abs(v[:, None] - grid[None, :]) / h, 0.0, None)


def _additive_residual(inputs: np.ndarray, y: np.ndarray, knots: int = 16) -> float:
    """Mean squared residual of ``y`` after an additive piecewise-linear fit on ``inputs``."""
    a = np.concatenate([_hat_basis(inputs[:, j], knots) for j in range(inputs.shape[1])], 1)
    ata = a.T @ a
    lam = 1e-6 * np.trace(ata) / ata.shape[0]
    w = np.linalg.solve(ata + lam * np.eye(ata.shape[0]), a.T @ y)
    e = y - a @ w
    return float(np.mean(e * e))


def _rest_mask(col: np.ndarray, min_run: int) -> np.ndarray:
    """True inside runs of at least ``min_run`` equal consecutive values of ``col`` ``(T,)``."""
    change = np.flatnonzero(np.diff(col) != 0) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [col.shape[0]]])
    out = np.zeros(col.shape[0], dtype=bool)
    for s, e in zip(starts, ends, strict=True):
        if e - s >= min_run:
            out[s:e] = True
    return out


def _best_width(theta: np.ndarray, x: np.ndarray, widths: np.ndarray, m: int,
                inputs: list[int], max_width: float) -> float:
    """Grid search (10 mrad, then 1 mrad) of motor ``m``'s width on DoF ``m``'s residual."""
    others = play_operator(theta, widths)

    def score(r: float) -> float:
        p = others.copy()
        p[:, m] = _play_1d(theta[:, m], r, float(theta[0, m]))
        return _additive_residual(p[:, inputs], x[:, m])

    coarse = np.arange(0.0, max_width + 1e-9, 0.01)
    best = float(coarse[int(np.argmin([score(float(r)) for r in coarse]))])
    fine = np.arange(max(0.0, best - 0.01), best + 0.01 + 1e-9, 0.001)
    return float(fine[int(np.argmin([score(float(r)) for r in fine]))])


def _as_pair(data: Any) -> tuple[np.ndarray, np.ndarray]:
    from ..data import REALISTIC_BENCH_CSV, BenchData, load_bench_data

    if data is None:
        data = load_bench_data(REALISTIC_BENCH_CSV)
    if isinstance(data, BenchData):
        theta, x = data.theta, data.x
    elif isinstance(data, Sequence) and len(data) == 2:
        theta, x = data
    else:
        raise ValueError("data must be a BenchData, a pair (theta, x) or None")
    theta = np.asarray(theta.detach().cpu() if isinstance(theta, Tensor) else theta, float)
    x = np.asarray(x.detach().cpu() if isinstance(x, Tensor) else x, float)
    if theta.ndim != 2 or theta.shape != x.shape or theta.shape[0] < 2:
        raise ValueError(
            f"theta and x must both have shape (T, D), T >= 2, got {theta.shape} and {x.shape}"
        )
    if not (np.isfinite(theta).all() and np.isfinite(x).all()):
        raise ValueError("theta and x must be finite")
    return theta, x


# --------------------------------------------------------------------------------------------
# The plant
# --------------------------------------------------------------------------------------------


class HysteresisPlant(PlantSimulation, nn.Module):
    """Batched simulated I2RIS with play-operator hysteresis and cross-coupling
    (``docs/method.md`` §10); satisfies :class:`~i2ris_torch.types.Plant`.

    Args:
        gmrs: ``D`` fitted GMRs (DoF ``d``: ``len(inputs[d])`` inputs, 1 output), or a plant
            state as saved by :meth:`save`.
        play_width: ``(D,)`` play half-widths ``r`` per motor [rad] (ignored for a state).
        inputs: per DoF the motors whose play states feed its GMR, its own first (ignored for
            a state); default ``[[0], [1], ...]`` (decoupled).
        cfg: disturbance settings; default :class:`PlantConfig`.
        noise: the noise law and camera noise; default :class:`NoiseConfig`.
        limits: the motor range; default :class:`ControlLimits`.

    Buffers: ``play_width (D,)`` (persistent); after :meth:`reset`, all ``(B, D)``: ``theta``
    motor angles, ``play`` play states [rad], ``state`` true tip angle, ``model_output`` GMR
    mean ``m(p)``, ``load``, ``noise_variance`` ``Q_k``, ``measurement`` the last ``z``.
    """

    play_width: Tensor
    theta: Tensor
    play: Tensor
    state: Tensor
    model_output: Tensor
    load: Tensor
    noise_variance: Tensor
    measurement: Tensor
    measurement_noise_var: Tensor

    def __init__(
        self,
        gmrs: Sequence[GaussianMixtureRegression] | Mapping[str, Any],
        play_width: Sequence[float] | Tensor | None = None,
        inputs: Sequence[Sequence[int]] | None = None,
        cfg: PlantConfig | None = None,
        *,
        noise: NoiseConfig | None = None,
        limits: ControlLimits | None = None,
    ) -> None:
        super().__init__()
        if isinstance(gmrs, Mapping):
            gmrs, play_width, inputs = _from_state(gmrs, "plant state")
        gmrs = list(gmrs)
        if len(gmrs) == 0 or not all(isinstance(g, GaussianMixtureRegression) for g in gmrs):
            raise ValueError("gmrs must be a non-empty sequence of GaussianMixtureRegression")
        d = len(gmrs)
        index: list[list[int]] = ([[i] for i in range(d)] if inputs is None
                                  else [list(map(int, s)) for s in inputs])
        _check_inputs(index, d, "inputs")
        for i, (g, idx) in enumerate(zip(gmrs, index, strict=True)):
            if g.input_dim != len(idx) or g.output_dim != 1:
                raise ValueError(f"gmrs[{i}] must map (..., {len(idx)}) -> (..., 1) for inputs "
                                 f"{idx}, got d_in={g.input_dim}, d_out={g.output_dim}")
        if play_width is None:
            raise ValueError("play_width must be given: (D,) half-widths [rad]")
        ref = gmrs[0].means
        width = torch.as_tensor(play_width, dtype=ref.dtype).reshape(-1).to(ref.device)
        if width.shape != (d,) or not torch.isfinite(width).all() or (width < 0).any():
            raise ValueError(f"play_width must have shape ({d},) with finite values >= 0, got "
                             f"{width.tolist()}")
        self.cfg = PlantConfig() if cfg is None else cfg
        if not isinstance(self.cfg, PlantConfig):
            raise ValueError(f"cfg must be a PlantConfig, got {type(self.cfg).__name__}")
        self.noise = NoiseConfig() if noise is None else noise
        self.limits = ControlLimits() if limits is None else limits
        self._check_settings(self.noise, self.limits)
        self.inputs: tuple[tuple[int, ...], ...] = tuple(tuple(s) for s in index)
        self.gmrs = nn.ModuleList(gmrs)
        self.gmrs.to(dtype=ref.dtype, device=ref.device)
        self.register_buffer("play_width", width.clone())
        for name in ("theta", "play", "state", "model_output", "load", "noise_variance",
                     "measurement"):
            self.register_buffer(name, ref.new_zeros(0, d), persistent=False)
        self.register_buffer(
            "measurement_noise_var",
            torch.tensor(self.noise.camera_var, dtype=ref.dtype, device=ref.device),
            persistent=False,
        )
        self._generator: torch.Generator | None = None
        self.fit_info: dict[str, Any] = {}

    # ---------------------------------------------------------------- fitting
    @classmethod
    @torch.no_grad()
    def fit(
        cls,
        gmr_cfg: GMRConfig | None = None,
        cfg: PlantConfig | None = None,
        data: Any = None,
        dtype: torch.dtype = torch.float64,
        *,
        play_width: Sequence[float] | None = None,
        coupled: bool | None = None,
        coupling_threshold: float = 0.05,
        min_rest_samples: int = 10,
        max_width: float = 0.5,
        noise: NoiseConfig | None = None,
        limits: ControlLimits | None = None,
    ) -> HysteresisPlant:
        """Fit play widths, coupling inputs and one GMR per DoF (module docstring, steps 1-3).

        Args:
            gmr_cfg: mixture size and EM settings (default :class:`GMRConfig`).
            cfg: plant settings of the returned plant.
            data: a :class:`~i2ris_torch.data.BenchData` or a pair ``(theta (T, D) [rad],
                x (T, D) [deg])``; ``None`` reads the shipped ``bench_data_realistic.csv``.
            dtype: buffer dtype of the returned plant.
            play_width: ``(D,)`` widths [rad] to use instead of the grid search (0: no play).
            coupled: ``None`` couples where the data show it (motor angles not collinear);
                ``False`` keeps every DoF on its own motor; ``True`` requires identifiable
                data and then selects the inputs as ``None`` does.
            coupling_threshold: relative residual reduction that makes a motor an input.
            min_rest_samples: standing-still runs at least this long leave the fit.
            max_width: upper end of the width search [rad].
            noise, limits: as in the constructor.

        The choices and their evidence are kept in ``fit_info`` (written to ``plant.json``).
        """
        gmr_cfg = GMRConfig() if gmr_cfg is None else gmr_cfg
        if not isinstance(gmr_cfg, GMRConfig):
            raise ValueError(f"gmr_cfg must be a GMRConfig, got {type(gmr_cfg).__name__}")
        if not 0.0 <= coupling_threshold < 1.0:
            raise ValueError(f"coupling_threshold must be in [0, 1), got {coupling_threshold}")
        if isinstance(min_rest_samples, bool) or not isinstance(min_rest_samples, int) \
                or min_rest_samples < 2:
            raise ValueError(f"min_rest_samples must be an integer >= 2, got {min_rest_samples!r}")
        theta, x = _as_pair(data)
        d = theta.shape[1]
        corr = np.corrcoef(theta.T) if d > 1 else np.ones((1, 1))
        corr = np.nan_to_num(corr, nan=1.0)
        off = np.abs(corr[~np.eye(d, dtype=bool)])
        identifiable = d > 1 and bool((off < _COLLINEAR).all())
        if coupled and not identifiable:
            raise ValueError(f"coupled=True but the motor angles are collinear (max |corr| = "
                             f"{off.max():.3f} >= {_COLLINEAR}): the data cannot tell the "
                             f"motors apart")
        allow = identifiable and coupled is not False
        candidates = [[i] + ([j for j in range(d) if j != i] if allow else []) for i in range(d)]

        if play_width is None:
            widths = np.zeros(d)
            for _ in range(2 if allow else 1):
                for m in range(d):
                    widths[m] = _best_width(theta, x, widths, m, candidates[m], max_width)
        else:
            widths = np.asarray(play_width, dtype=np.float64).reshape(-1)
            if widths.shape != (d,) or not np.isfinite(widths).all() or (widths < 0).any():
                raise ValueError(f"play_width must be {d} finite values >= 0, got "
                                 f"{widths.tolist()}")
        play = play_operator(theta, widths)

        inputs: list[list[int]] = []
        reduction: dict[str, dict[str, float]] = {}
        for i in range(d):
            chosen = [i]
            own = _additive_residual(play[:, [i]], x[:, i])
            for j in candidates[i][1:]:
                both = _additive_residual(play[:, [i, j]], x[:, i])
                gain = 1.0 - both / own if own > 0 else 0.0
                reduction.setdefault(DOF_NAMES[i], {})[DOF_NAMES[j]] = round(gain, 4)
                if gain >= coupling_threshold:
                    chosen.append(j)
            inputs.append(chosen)

        rest = np.stack([_rest_mask(theta[:, j], min_rest_samples) for j in range(d)], 1)
        gmrs, kept = [], []
        for i, idx in enumerate(inputs):
            keep = ~rest[:, idx].any(axis=1)
            kept.append(int(keep.sum()))
            gmrs.append(GaussianMixtureRegression.fit(
                play[keep][:, idx], x[keep, i], num_components=gmr_cfg.num_components,
                seed=gmr_cfg.seed, dtype=dtype, reg_covar=gmr_cfg.reg_covar,
                max_iter=gmr_cfg.max_iter, n_init=gmr_cfg.n_init,
            ))
        plant = cls(gmrs, torch.as_tensor(widths, dtype=dtype), inputs, cfg, noise=noise,
                    limits=limits)
        plant.fit_info = {
            "play_width_rad": [round(float(w), 6) for w in widths],
            "play_width_source": "given" if play_width is not None else "grid search",
            "inputs": {DOF_NAMES[i]: [DOF_NAMES[j] for j in idx] for i, idx in enumerate(inputs)},
            "motor_corr": round(float(off.max()) if off.size else 1.0, 4),
            "coupling_identifiable": identifiable,
            "residual_reduction_from_other_motor": reduction,
            "coupling_threshold": coupling_threshold,
            "fit_samples": {DOF_NAMES[i]: kept[i] for i in range(d)},
        }
        return plant

    # ---------------------------------------------------------------- assets
    def plant_state(self) -> dict[str, Any]:
        """What :meth:`save` writes: format tag, DoF names, widths, inputs and the GMRs."""
        return {
            "format": _FORMAT,
            "version": _VERSION,
            "dofs": list(DOF_NAMES[: self.num_dofs]),
            "play_width": [float(v) for v in self.play_width.detach().cpu().double()],
            "inputs": [list(s) for s in self.inputs],
            "gmrs": self._gmr_states(),
        }

    def save(self, directory: str | Path, metadata: Mapping[str, Any] | None = None) -> Path:
        """Write ``plant.pt`` (state, float64) and ``plant.json`` (metadata plus the sha256 of
        ``plant.pt``, and the fit's evidence :attr:`fit_info` under ``"fit"`` unless
        ``metadata`` gives one) into ``directory``; return the directory."""
        meta = dict(metadata or {})
        if self.fit_info and "fit" not in meta:
            # What fit() chose and why; from_directory restores it (it was dropped before).
            meta["fit"] = self.fit_info
        return write_asset(directory, self.plant_state(), meta, _FORMAT, _VERSION)

    @classmethod
    def from_directory(
        cls,
        directory: str | Path,
        cfg: PlantConfig | None = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        *,
        noise: NoiseConfig | None = None,
        limits: ControlLimits | None = None,
    ) -> HysteresisPlant:
        """Load a plant saved by :meth:`save`; both files are required and must agree.

        Raises:
            ValueError: missing, unreadable, corrupted or mismatched ``plant.pt`` or
                ``plant.json``; the message names the file.
        """
        check_dtype_device(dtype, device)
        directory = Path(directory)
        pt, js = directory / PLANT_FILE, directory / METADATA_FILE
        if not pt.is_file():
            raise ValueError(f"{pt}: hysteresis plant asset not found")
        if not js.is_file():
            raise ValueError(f"{js}: hysteresis plant metadata not found")
        meta = read_metadata(js, "hysteresis plant")
        if meta.get("format") != _FORMAT or meta.get("plant_file") != PLANT_FILE:
            raise ValueError(f"{js}: not the metadata of an i2ris_torch hysteresis plant")
        if meta.get("plant_sha256") != file_sha256(pt):
            raise ValueError(f"{pt}: sha256 does not match {js.name} (asset and metadata out "
                             f"of sync; rerun train/fit_hysteresis_plant.py)")
        gmrs, width, inputs = _from_state(load_state(pt, "hysteresis plant"), str(pt))
        plant = cls(gmrs, width, inputs, cfg, noise=noise, limits=limits)
        plant.fit_info = dict(meta.get("fit", {}))
        dtype = torch.get_default_dtype() if dtype is None else dtype
        return plant.to(dtype=dtype, device=device)

    @classmethod
    def pretrained(
        cls,
        bench_data: str = "realistic",
        cfg: PlantConfig | None = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        *,
        noise: NoiseConfig | None = None,
        limits: ControlLimits | None = None,
    ) -> HysteresisPlant:
        """The plant fitted by ``train/fit_hysteresis_plant.py`` on the shipped bench data
        ``bench_data`` (``realistic`` or ``default``); no network."""
        return cls.from_directory(hysteresis_asset_dir(bench_data), cfg=cfg, dtype=dtype,
                                  device=device, noise=noise, limits=limits)

    @staticmethod
    def asset_metadata(directory: str | Path | None = None) -> dict[str, Any]:
        """The ``plant.json`` of a saved plant (default: the shipped realistic one; empty
        when there is none)."""
        js = Path(hysteresis_asset_dir() if directory is None else directory) / METADATA_FILE
        return read_metadata(js, "hysteresis plant") if js.is_file() else {}

    # ---------------------------------------------------------------- model
    @property
    def coupled(self) -> bool:
        """Whether any DoF follows another motor."""
        return any(len(s) > 1 for s in self.inputs)

    def _dof_mean(self, play: Tensor, i: int) -> Tensor:
        return self._gmr(i)(play[..., list(self.inputs[i])])  # (..., 1)

    def mean(self, play: Tensor) -> Tensor:
        """GMR mean per DoF given the play states: ``(..., D)`` [rad] -> ``(..., D)`` [deg]
        (differentiable)."""
        self._check_dofs("play", play)
        return torch.cat([self._dof_mean(play, i) for i in range(self.num_dofs)], dim=-1)

    def forward(self, play: Tensor) -> Tensor:
        """Same as :meth:`mean`."""
        return self.mean(play)

    def predict(self, play: Tensor) -> tuple[Tensor, Tensor]:
        """GMR mean and variance per DoF, ``(..., D) -> ((..., D), (..., D))``."""
        self._check_dofs("play", play)
        out = [self._gmr(i).predict(play[..., list(self.inputs[i])])
               for i in range(self.num_dofs)]
        return torch.cat([m for m, _ in out], -1), torch.cat([v for _, v in out], -1)

    def jacobian(self, play: Tensor) -> Tensor:
        """``d m_d / d p_j`` [deg/rad], ``(..., D) -> (..., D, D)`` (row d: DoF, column j:
        motor); the off-diagonal entries are the coupling."""
        self._check_dofs("play", play)
        rows = []
        with torch.enable_grad():
            p = play.detach().requires_grad_(True)
            m = self.mean(p)
            for i in range(self.num_dofs):
                (g,) = torch.autograd.grad(m[..., i].sum(), p, retain_graph=True)
                rows.append(g)
        return torch.stack(rows, dim=-2)

    def rising_play(self, theta: Tensor) -> Tensor:
        """Play states of motors that reached ``theta (..., D)`` from below: ``theta - r``."""
        self._check_dofs("theta", theta)
        return theta - self.play_width.to(theta.dtype)

    def advance_play(self, play: Tensor, theta: Tensor) -> Tensor:
        """One play-operator step: ``clamp(play, theta - r, theta + r)``, ``(..., D)``."""
        r = self.play_width.to(theta.dtype)
        return torch.minimum(theta + r, torch.maximum(theta - r, play))

    def noise_free_output(self, play: Tensor) -> Tensor:
        """``m(p) + load(m(p))`` (output form without noise), ``(..., D)`` [deg]."""
        m = self.mean(play)
        return m + self.load_term(m)

    @torch.no_grad()
    def noise_free_path(self, theta: Tensor, play0: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Play states and GMR means along a motor path (no noise, no load).

        Args:
            theta: ``(T, D)`` motor angles [rad] in time order.
            play0: ``(D,)`` state before the first sample (default ``theta[0]``, centred).

        Returns:
            ``play (T, D)`` [rad] and ``m (T, D)`` [deg].
        """
        self._check_dofs("theta", theta)
        if theta.ndim != 2:
            raise ValueError(f"theta must have shape (T, {self.num_dofs}), got "
                             f"{tuple(theta.shape)}")
        p = theta[0] if play0 is None else play0.to(theta)
        out = []
        for t in range(theta.shape[0]):
            p = self.advance_play(p, theta[t])
            out.append(p)
        play = torch.stack(out)
        return play, self.mean(play)

    @torch.no_grad()
    def motor_angle_for(
        self, x_target: Tensor, include_load: bool = True, iterations: int = 60,
        sweeps: int = 20,
    ) -> Tensor:
        """Motor angles at which the noise-free plant shows ``x_target`` after the motors
        approached from below (play states ``theta - r``, as :meth:`reset` assumes).

        Per DoF, bisection on its own motor over ``[motor_min, motor_max]`` with the other
        motors fixed (each DoF's mean increases with its own play state over the bench
        data's range; ``plant.json`` records the smallest slope), repeated in Gauss-Seidel
        sweeps over the DoFs until no angle moves by more than 1e-12 rad (two sweeps for a
        one-way coupling). A target
        outside the reachable range gives the nearest motor limit.

        Args:
            x_target: ``(..., D)`` tip angles [deg].
            include_load: invert ``m + load(m)`` (start at rest on the target) instead of ``m``.
            iterations: bisection steps per DoF and sweep.
            sweeps: most Gauss-Seidel sweeps.

        Returns:
            ``(..., D)`` motor angles [rad] in ``x_target``'s dtype.
        """
        self._check_dofs("x_target", x_target)
        self._check_inversion(x_target, iterations)
        sweeps = grid_points("sweeps", sweeps, 1)  # 0 sweeps returned zeros as the answer
        target = x_target.to(device=self._ref().device, dtype=torch.float64)
        r = self.play_width.to(torch.float64)
        lo0, hi0 = self.limits.motor_min, self.limits.motor_max

        def out(theta: Tensor, i: int) -> Tensor:
            m = self._dof_mean(theta - r, i)[..., 0]
            return m + self.load_term(m) if include_load else m

        theta = torch.zeros_like(target)
        for _ in range(sweeps):
            previous = theta.clone()
            for i in range(self.num_dofs):
                lo, hi = torch.full_like(target[..., i], lo0), torch.full_like(target[..., i], hi0)

                def at(v: Tensor, i: int = i) -> Tensor:
                    th = theta.clone()
                    th[..., i] = v
                    return out(th, i)

                below = at(lo) >= target[..., i]
                above = at(hi) <= target[..., i]
                for _ in range(iterations):
                    mid = 0.5 * (lo + hi)
                    low_side = at(mid) < target[..., i]
                    lo = torch.where(low_side, mid, lo)
                    hi = torch.where(low_side, hi, mid)
                v = 0.5 * (lo + hi)
                v = torch.where(below, torch.full_like(v, lo0), v)
                theta[..., i] = torch.where(above, torch.full_like(v, hi0), v)
            if (theta - previous).abs().max() <= 1e-12:
                break
        return theta.to(device=x_target.device, dtype=x_target.dtype)

    @torch.no_grad()
    def monotonicity(self, num: int = 201, bounds: np.ndarray | None = None) -> Tensor:
        """Smallest finite-difference slope of each DoF's mean along its own play state,
        ``(D,)`` [deg/rad], on a grid of play states (every other input on a 21-point grid):
        positive means :meth:`motor_angle_for` is well posed there.

        Args:
            num: grid points along the own play state.
            bounds: ``(D, 2)`` ``[low, high]`` per play state [rad]; default the motor range
                (``motor_min - r`` to ``motor_max``), which may extrapolate beyond the data.
        """
        num = grid_points("num", num, 2)  # a slope needs two points
        ref = self._ref()
        d = self.num_dofs
        if bounds is None:
            lo = self.limits.motor_min - float(self.play_width.max())
            b = np.tile([lo, self.limits.motor_max], (d, 1))
        else:
            b = np.asarray(bounds, dtype=np.float64)
            if b.shape != (d, 2) or not (b[:, 1] > b[:, 0]).all():
                raise ValueError(f"bounds must have shape ({d}, 2) with low < high, got "
                                 f"{b.tolist()}")

        def grid(j: int, n: int) -> Tensor:
            return torch.linspace(float(b[j, 0]), float(b[j, 1]), n, dtype=torch.float64,
                                  device=ref.device)

        out = []
        for i in range(d):
            idx = self.inputs[i]
            own = grid(i, num)
            others = (torch.cartesian_prod(*[grid(j, 21) for j in idx[1:]]).reshape(
                -1, len(idx) - 1) if len(idx) > 1 else own.new_zeros(1, 0))
            pts = torch.cat([own[:, None, None].expand(num, others.shape[0], 1),
                             others[None].expand(num, -1, -1)], dim=-1)  # (num, n, k)
            m = self._gmr(i)(pts.to(ref.dtype))[..., 0].double()
            out.append((torch.diff(m, dim=0) / torch.diff(own)[:, None]).min())
        return torch.stack(out)

    # ---------------------------------------------------------------- simulation
    @torch.no_grad()
    def reset(
        self,
        batch_size: int,
        theta0: Tensor | None = None,
        generator: torch.Generator | None = None,
        play0: Tensor | None = None,
    ) -> PlantStep:
        """Start ``B`` episodes at rest at motor angles ``theta0``; report the first measurement.

        Args:
            batch_size: ``B``.
            theta0: ``(B, D)`` or ``(D,)`` motor angles [rad], clipped to the motor range;
                ``None`` is all zeros (use :meth:`motor_angle_for` to start on a target).
            generator: source of all noise of this episode batch; kept for the following
                :meth:`step` calls unless one passes its own.
            play0: ``(B, D)`` or ``(D,)`` play states [rad], clamped into ``theta0 ± r``;
                ``None``: the rising branch ``theta0 - r`` (motors came from below).

        Returns:
            :class:`~i2ris_torch.types.PlantStep` with ``z[0]`` ``(B, D)`` [deg].
        """
        batch_size = self._batch_size(batch_size)
        require_generator("generator", generator)
        self.theta = self._start_angles(batch_size, theta0)
        play = (self.rising_play(self.theta) if play0 is None
                else self._episode_batch("play0", play0, batch_size))
        self.play = self.advance_play(play, self.theta)
        self._generator = generator
        m = self.mean(self.play)
        return self._start_episode(m, generator)

    @torch.no_grad()
    def step(self, u: Tensor, generator: torch.Generator | None = None) -> PlantStep:
        """Apply motor increments; advance the play states; report the new measurement.

        Args:
            u: ``(B, D)`` motor increments [rad]; ``theta <- clip(theta + u)``.
            generator: overrides the generator given to :meth:`reset` for this step.

        Returns:
            :class:`~i2ris_torch.types.PlantStep` with ``z[k+1]`` ``(B, D)`` [deg].
        """
        require_generator("generator", generator)
        u = self._checked_increment(u)
        gen = self._generator if generator is None else generator
        self.theta = (self.theta + u).clamp(self.limits.motor_min, self.limits.motor_max)
        self.play = self.advance_play(self.play, self.theta)
        return self._advance(self.mean(self.play), gen)

    def extra_repr(self) -> str:
        """Settings shown by ``repr``."""
        widths = ", ".join(f"{float(v):.4f}" for v in self.play_width)
        inputs = "; ".join(f"{DOF_NAMES[i]} <- {[DOF_NAMES[j] for j in s]}"
                           for i, s in enumerate(self.inputs))
        return (f"D={self.num_dofs}, play_width=[{widths}] rad, inputs: {inputs}, "
                f"disturbance={self.cfg.disturbance!r}, motor=[{self.limits.motor_min}, "
                f"{self.limits.motor_max}]")


def _check_inputs(inputs: list[list[int]], d: int, where: str) -> None:
    if len(inputs) != d:
        raise ValueError(f"{where}: expected {d} input lists (one per DoF), got {len(inputs)}")
    for i, idx in enumerate(inputs):
        if not idx or idx[0] != i or len(set(idx)) != len(idx) or not all(
                0 <= j < d for j in idx):
            raise ValueError(f"{where}[{i}] must list distinct motors in [0, {d}) starting "
                             f"with its own ({i}), got {idx}")


def _from_state(
    state: Any, where: str
) -> tuple[list[GaussianMixtureRegression], list[float], list[list[int]]]:
    """Validate a saved plant state; its GMRs, widths and inputs (``ValueError`` naming
    ``where``)."""
    if not isinstance(state, Mapping) or state.get("format") != _FORMAT:
        raise ValueError(f"{where}: not an i2ris_torch hysteresis plant asset (format tag "
                         f"missing)")
    if state.get("version") != _VERSION:
        raise ValueError(f"{where}: hysteresis plant asset version {state.get('version')!r}, "
                         f"this library reads {_VERSION}")
    d = len(DOF_NAMES)
    sds, width, inputs = state.get("gmrs"), state.get("play_width"), state.get("inputs")
    if not isinstance(sds, Sequence) or len(sds) != d:
        raise ValueError(f"{where}: expected {d} GMR state_dicts ({', '.join(DOF_NAMES)})")
    if not isinstance(width, Sequence) or len(width) != d or not all(
            isinstance(v, float) and math.isfinite(v) and v >= 0 for v in width):
        raise ValueError(f"{where}: play_width must be {d} finite floats >= 0, got {width!r}")
    if not isinstance(inputs, Sequence) or not all(
            isinstance(s, Sequence) and all(isinstance(j, int) for j in s) for s in inputs):
        raise ValueError(f"{where}: inputs must be lists of motor indices, got {inputs!r}")
    inputs = [list(s) for s in inputs]
    _check_inputs(inputs, d, f"{where}: inputs")
    gmrs = []
    for i, sd in enumerate(sds):
        if not isinstance(sd, Mapping) or any(k not in sd for k in _GMR_KEYS):
            raise ValueError(f"{where}: GMR {i} must hold the keys {list(_GMR_KEYS)}")
        try:
            g = GaussianMixtureRegression.from_state_dict(sd)
        except (ValueError, RuntimeError, TypeError) as err:
            raise ValueError(f"{where}: GMR {i} ({DOF_NAMES[i]}) is invalid: {err}") from None
        if g.input_dim != len(inputs[i]) or g.output_dim != 1:
            raise ValueError(f"{where}: GMR {i} must be {len(inputs[i])}-in/1-out, got "
                             f"{g.input_dim}-in/{g.output_dim}-out")
        gmrs.append(g)
    return gmrs, [float(v) for v in width], inputs


# --------------------------------------------------------------------------------------------
# Loop widths and assets
# --------------------------------------------------------------------------------------------


def data_loop_width(theta: np.ndarray, x: np.ndarray, dof: int) -> float:
    """Loop width [deg] of DoF ``dof`` on its own motor in bench data (``hysteresis_width``):
    on the single-motor part of the recording when it has one (at least 10 % of the
    samples, so the other motor's contribution does not blur it), else on the whole record."""
    from ..data import hysteresis_width, single_motor_segment

    theta, x = np.asarray(theta, float), np.asarray(x, float)
    seg = single_motor_segment(theta, dof)
    if seg.stop - seg.start < 0.1 * theta.shape[0]:
        seg = slice(0, theta.shape[0])
    return hysteresis_width(theta[seg, dof], x[seg, dof])


@torch.no_grad()
def triangle_loop_width(
    plant: HysteresisPlant, dof: int, amplitude: float = 1.5, cycles: int = 2,
    step: float = 0.05,
) -> float:
    """Loop width [deg] of the fitted plant's noise-free mean on a triangle sweep of motor
    ``dof`` (the other motors at rest at 0, :func:`triangle_sweep`), measured like the data
    (``hysteresis_width`` over ``|theta| <= 0.5`` rad, bins of ``step``) from the first peak
    on."""
    from ..data import hysteresis_width

    if not 0 <= dof < plant.num_dofs:
        raise ValueError(f"dof must be in [0, {plant.num_dofs}), got {dof!r}")
    path = triangle_sweep(amplitude, cycles, step)
    ref = plant._ref()
    theta = torch.zeros(path.shape[0], plant.num_dofs, dtype=ref.dtype, device=ref.device)
    theta[:, dof] = torch.as_tensor(path, dtype=ref.dtype, device=ref.device)
    _, m = plant.noise_free_path(theta)
    first = int(np.argmax(path))  # measure from the first peak on: the first ramp starts
    return hysteresis_width(path[first:], m[first:, dof].double().cpu().numpy(),
                            bin_rad=step)  # in the dead zone, a transient


@torch.no_grad()
def plant_summary(plant: HysteresisPlant, theta: np.ndarray, x: np.ndarray) -> dict[str, Any]:
    """Per DoF: play width, inputs, loop widths (data vs plant), slopes at the centre (the
    coupling), smallest own slope (over the data's play states and over the whole motor range,
    where the GMR extrapolates) and RMS residual of the data about the plant's mean along
    the recorded motor path (recorded in ``plant.json``)."""
    ref = plant._ref()
    th = torch.as_tensor(theta, dtype=ref.dtype, device=ref.device)
    play, m = plant.noise_free_path(th)
    resid = torch.as_tensor(x, dtype=ref.dtype, device=ref.device) - m
    jac = plant.jacobian(torch.zeros(1, plant.num_dofs, dtype=ref.dtype, device=ref.device))[0]
    p_np = play.double().cpu().numpy()
    mono_data = plant.monotonicity(bounds=np.stack([p_np.min(0), p_np.max(0)], axis=1))
    mono = plant.monotonicity()
    out: dict[str, Any] = {}
    for i, name in enumerate(DOF_NAMES[: plant.num_dofs]):
        out[name] = {
            "play_width_rad": round(float(plant.play_width[i]), 6),
            "inputs": [DOF_NAMES[j] for j in plant.inputs[i]],
            "data_loop_width_deg": round(data_loop_width(theta, x, i), 4),
            "plant_loop_width_deg": round(triangle_loop_width(plant, i), 4),
            "slope_centre_deg_per_rad": {DOF_NAMES[j]: round(float(jac[i, j]), 4)
                                         for j in range(plant.num_dofs)},
            "min_own_slope_data_range_deg_per_rad": round(float(mono_data[i]), 4),
            "min_own_slope_motor_range_deg_per_rad": round(float(mono[i]), 4),
            "data_play_range_rad": [round(float(p_np[:, i].min()), 4),
                                    round(float(p_np[:, i].max()), 4)],
            "data_rms_residual_deg": round(float(resid[:, i].square().mean().sqrt()), 4),
        }
    out["coupling_ratio_pitch_from_yaw"] = round(float(jac[0, 1] / jac[0, 0]), 4)
    out["coupling_ratio_yaw_from_pitch"] = round(float(jac[1, 0] / jac[1, 1]), 4)
    return out


def fit_hysteresis_assets(
    csv_path: str | Path | None = None,
    gmr_cfg: GMRConfig | None = None,
    out_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Fit the hysteresis plant on a bench CSV (default: ``bench_data_realistic.csv``) and
    write ``plant.pt`` and ``plant.json`` to ``out_dir`` (default: the shipped folder of that
    CSV); return the metadata written (no dates: reproducible)."""
    from ..config import config_to_dict
    from ..data import DEFAULT_BENCH_CSV, REALISTIC_BENCH_CSV, load_bench_data

    csv_path = REALISTIC_BENCH_CSV if csv_path is None else Path(csv_path)
    if out_dir is None:
        if csv_path.resolve() == REALISTIC_BENCH_CSV.resolve():
            out_dir = hysteresis_asset_dir("realistic")
        elif csv_path.resolve() == DEFAULT_BENCH_CSV.resolve():
            out_dir = hysteresis_asset_dir("default")
        else:
            raise ValueError(f"out_dir must be given for a bench CSV other than the shipped "
                             f"ones, got {csv_path}")
    gmr_cfg = GMRConfig() if gmr_cfg is None else gmr_cfg
    data = load_bench_data(csv_path)
    plant = HysteresisPlant.fit(gmr_cfg, data=data)
    meta = {
        "dofs": list(DOF_NAMES),
        "model": "gmr_hysteresis",
        "gmr_config": config_to_dict(gmr_cfg),
        "bench_data_file": csv_path.name,
        "bench_data_sha256": file_sha256(csv_path),
        "bench_data_rows": len(data),
        "fit": plant.fit_info,
        "characteristics": plant_summary(plant, data.theta, data.x),
    }
    plant.save(out_dir, meta)
    return meta
