"""The simulated I2RIS: one GMR per DoF plus the disturbances of ``docs/method.md`` §2.

Per DoF (pitch, yaw; decoupled in the paper's model), with ``m(theta) = E[x | theta]`` of that
DoF's GMR, ``load(x) = c x sin(a x)`` (``x`` converted to rad inside the sine for
``load_unit="rad"``; the literal paper form for ``"deg"``, see ``docs/method.md`` §2) and
``W[k] ~ N(0, Q_k)``, ``Q_k = q |x_model|`` (a *variance*, deg², :mod:`i2ris_torch.noise`):

* ``output`` (the paper's model, default)::

      x_model = m(theta[k]);  x[k] = x_model + load(x_model) + W[k]

* ``increment`` (harder: noise, and optionally the load, accumulate in the state)::

      x[k+1] = x[k] + m(theta[k+1]) - m(theta[k]) + L[k] + W[k],   Q_k = q |m(theta[k+1])|
      L[k] = load(m(theta[k+1])) - load(m(theta[k]))   (increment_load="difference")
      L[k] = load(x[k])                                 (increment_load="state")

  With ``"difference"`` the noise-free part is identical to the output form and ``x - x_model
  - load(x_model)`` is a random walk of the ``W``; with ``"state"`` the load pushes every step
  (it is >= 0 for |x| < 18 deg, so the tip drifts unless the controller holds it).

The measurement is ``z[k] = x[k] + V[k]``, ``V ~ N(0, r)`` (H = I), ``r = noise.camera_var``.
The motor angle is ``theta[k+1] = clip(theta[k] + u[k], motor_min, motor_max)``
(``docs/method.md`` §1). ``reset`` and ``step`` return a :class:`~i2ris_torch.types.PlantStep`.
``reset`` draws ``W[0]`` and ``V[0]`` in both forms, around ``m(theta0) + load(m(theta0))``.

Shapes: ``B`` episodes, ``D`` = 2 DoFs, ``K`` mixture components. Units: theta, u in rad;
x, z in deg. All episode state lives in (non-persistent) buffers, so ``.to()``/``.double()``
move it; randomness only from the ``torch.Generator`` given to ``reset``/``step``.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..config import ControlLimits, GMRConfig, NoiseConfig, PlantConfig
from ..noise import process_variance
from ..types import DOF_NAMES, PlantStep, require_generator, require_instance, whole_number
from ._checks import check_dtype_device, grid_points, read_metadata
from .gmr import GaussianMixtureRegression

__all__ = ["I2RISPlant", "PlantSimulation", "ASSET_DIR", "PLANT_FILE", "METADATA_FILE", "DOF_NAMES"]

ASSET_DIR: Path = Path(__file__).resolve().parent.parent / "assets"
PLANT_FILE = "plant.pt"
METADATA_FILE = "plant.json"
_FORMAT = "i2ris_torch.plant"
_VERSION = 1
_GMR_KEYS = ("weights", "means", "covariances", "data_mean", "data_std", "_extra_state")


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file's bytes (the assets' checksums)."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_state(pt: Path, what: str) -> Any:
    """A plant asset's ``plant.pt`` (tensors only); ``ValueError`` naming the file."""
    try:
        return torch.load(pt, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a bad zip/pickle
        raise ValueError(f"{pt}: cannot read {what} asset ({type(err).__name__}: {err})"
                         ) from None


def write_asset(directory: str | Path, state: Mapping[str, Any], meta: dict[str, Any],
                fmt: str, version: int) -> Path:
    """Write ``state`` to ``plant.pt`` and ``meta`` plus the format tag and the sha256 of
    ``plant.pt`` to ``plant.json`` in ``directory`` (made if missing); return the directory."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    pt = directory / PLANT_FILE
    torch.save(dict(state), pt)
    meta.update({"format": fmt, "version": version, "plant_file": PLANT_FILE,
                 "plant_sha256": file_sha256(pt)})
    (directory / METADATA_FILE).write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return directory


class PlantSimulation:
    """The disturbance, noise draw and measurement shared by the simulated plants
    (``docs/method.md`` §2.3); the plant supplies ``cfg``, ``noise`` and its episode buffers."""

    cfg: PlantConfig
    theta: Tensor
    state: Tensor
    model_output: Tensor
    noise_variance: Tensor
    measurement: Tensor
    measurement_noise_var: Tensor
    noise: NoiseConfig
    limits: ControlLimits
    load: Tensor
    gmrs: nn.ModuleList
    _generator: torch.Generator | None

    @property
    def num_dofs(self) -> int:
        """``D``."""
        return len(self.gmrs)

    @property
    def batch_size(self) -> int:
        """``B`` of the current episode batch (0 before ``reset``)."""
        return int(self.theta.shape[0])

    def _ref(self) -> Tensor:
        return self._gmr(0).means

    def _gmr(self, i: int) -> GaussianMixtureRegression:
        g = self.gmrs[i]
        assert isinstance(g, GaussianMixtureRegression)
        return g

    def _check_dofs(self, name: str, value: Tensor) -> None:
        if not isinstance(value, Tensor) or not value.dtype.is_floating_point:
            raise ValueError(f"{name} must be a floating-point tensor")
        if value.ndim < 1 or value.shape[-1] != self.num_dofs:
            raise ValueError(
                f"{name} must have shape (..., {self.num_dofs}), got {tuple(value.shape)}"
            )

    def _gmr_states(self) -> list[dict[str, Any]]:
        """One GMR ``state_dict`` per DoF, float64 on the CPU, as the assets store them."""
        return [
            {k: (v.detach().to("cpu", torch.float64) if isinstance(v, Tensor) else v)
             for k, v in g.state_dict().items()}
            for g in self.gmrs
        ]

    def _episode_batch(self, name: str, value: Tensor, batch_size: int) -> Tensor:
        """``reset``'s per-episode argument ``value`` (``(B, D)`` or ``(D,)``, finite) as a
        ``(B, D)`` tensor in the plant's dtype/device."""
        ref, d = self._ref(), self.num_dofs
        value = torch.as_tensor(value)
        if value.shape not in ((batch_size, d), (d,)):
            raise ValueError(f"{name} must have shape ({batch_size}, {d}) or ({d},), got "
                             f"{tuple(value.shape)}")
        if not torch.isfinite(value).all():
            raise ValueError(f"{name} must be finite")
        return value.to(dtype=ref.dtype, device=ref.device).expand(batch_size, d).clone()

    def _start_angles(self, batch_size: int, theta0: Tensor | None) -> Tensor:
        """``reset``'s motor angles: ``theta0`` (zeros if ``None``) clipped to the motor range."""
        theta = (self._ref().new_zeros(batch_size, self.num_dofs) if theta0 is None
                 else self._episode_batch("theta0", theta0, batch_size))
        return theta.clamp(self.limits.motor_min, self.limits.motor_max)

    def _advance(self, m: Tensor, gen: torch.Generator | None) -> PlantStep:
        """A step's new state from the new model output ``m`` (``docs/method.md`` §2: the
        output or increment form, see the module docstring), then its measurement."""
        m_old = self.model_output
        self.noise_variance = process_variance(m, self.noise)
        w = self._randn(m, gen) * self.noise_variance.sqrt()
        if self.cfg.disturbance == "output":
            self.load = self.load_term(m)
            self.state = m + self.load + w
        elif self.cfg.increment_load == "difference":
            self.load = self.load_term(m) - self.load_term(m_old)
            self.state = self.state + (m - m_old) + self.load + w
        else:
            self.load = self.load_term(self.state)
            self.state = self.state + (m - m_old) + self.load + w
        self.model_output = m
        return self._measure(gen)

    @staticmethod
    def _check_settings(noise: object, limits: object) -> None:
        """The constructors' ``noise`` and ``limits``, read at once or at ``reset``: a dict
        would fail there with an ``AttributeError`` naming no argument."""
        require_instance("noise", noise, NoiseConfig)
        require_instance("limits", limits, ControlLimits)

    @staticmethod
    def _batch_size(batch_size: object) -> int:
        """``reset``'s ``batch_size`` as the controllers' ``reset`` takes it
        (:func:`~i2ris_torch.types.whole_number`: a numpy integer too, which was refused)."""
        batch_size = whole_number("batch_size", batch_size)
        if batch_size < 1:
            raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
        return batch_size

    @staticmethod
    def _check_inversion(x_target: Tensor, iterations: int) -> None:
        """Arguments of ``motor_angle_for``: a NaN target would come back from the bisection
        as a motor limit, a plausible-looking angle."""
        if whole_number("iterations", iterations) < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if not bool(torch.isfinite(x_target).all()):
            raise ValueError("x_target contains NaN or inf")

    def _checked_increment(self, u: Tensor) -> Tensor:
        """``u (B, D)`` validated against the episode batch, in the plant's dtype/device."""
        if self.theta.shape[0] == 0:
            raise ValueError("call reset(batch_size, ...) before step(u)")
        b, d = self.theta.shape
        if not isinstance(u, Tensor) or u.shape != (b, d):
            shape = tuple(u.shape) if isinstance(u, Tensor) else type(u).__name__
            raise ValueError(f"u must be a tensor of shape ({b}, {d}), got {shape}")
        if not torch.isfinite(u).all():
            raise ValueError("u must be finite")
        return u.to(dtype=self.theta.dtype, device=self.theta.device)

    def _start_episode(self, m: Tensor, generator: torch.Generator | None) -> PlantStep:
        """Output-form start at rest around the model output ``m``: ``x = m + load(m) + W``."""
        self.model_output = m
        self.load = self.load_term(m)
        self.noise_variance = process_variance(m, self.noise)
        w = self._randn(m, generator) * self.noise_variance.sqrt()
        self.state = m + self.load + w
        return self._measure(generator)

    def load_term(self, x: Tensor) -> Tensor:
        """Environmental load [deg] at tip angle ``x`` [deg] (``docs/method.md`` §2)."""
        c, a = self.cfg.load_coeff, self.cfg.load_frequency
        arg = a * x * (math.pi / 180.0) if self.cfg.load_unit == "rad" else a * x
        return c * x * torch.sin(arg)

    def _randn(self, like: Tensor, generator: torch.Generator | None) -> Tensor:
        if generator is None:
            return torch.randn(like.shape, dtype=like.dtype, device=like.device)
        eps = torch.randn(like.shape, generator=generator, dtype=like.dtype,
                          device=generator.device)
        return eps.to(like.device)

    def _measure(self, generator: torch.Generator | None) -> PlantStep:
        v = self._randn(self.state, generator) * self.measurement_noise_var.to(
            self.state.dtype).sqrt()
        self.measurement = self.state + v
        return PlantStep(
            measurement=self.measurement.clone(),
            theta=self.theta,
            state=self.state,
            model_output=self.model_output,
            noise_variance=self.noise_variance,
        )



class I2RISPlant(PlantSimulation, nn.Module):
    """Batched simulated I2RIS plant (``docs/method.md`` §2); satisfies
    :class:`~i2ris_torch.types.Plant`.

    Args:
        gmrs: ``D`` fitted :class:`GaussianMixtureRegression` (``d_in = d_out = 1``), one per
            DoF in the order pitch, yaw; or a plant state as saved by :meth:`save`
            (``{"gmrs": [state_dict, ...], ...}``).
        cfg: disturbance settings; default :class:`PlantConfig`.
        noise: the noise law and camera noise; default :class:`NoiseConfig`.
        limits: the motor range ``[motor_min, motor_max]``; default :class:`ControlLimits`.

    Buffers after :meth:`reset` (all ``(B, D)``): ``theta`` motor angles [rad], ``state`` true
    tip angle x [deg], ``model_output`` noise-free GMR mean ``m(theta)`` [deg], ``load`` the
    load term added this step [deg], ``noise_variance`` this step's ``Q_k`` [deg²],
    ``measurement`` the last ``z`` [deg].
    """

    theta: Tensor
    state: Tensor
    model_output: Tensor
    load: Tensor
    noise_variance: Tensor
    measurement: Tensor
    measurement_noise_var: Tensor

    def __init__(
        self,
        gmrs: Sequence[GaussianMixtureRegression] | Mapping[str, Any],
        cfg: PlantConfig | None = None,
        *,
        noise: NoiseConfig | None = None,
        limits: ControlLimits | None = None,
    ) -> None:
        super().__init__()
        if isinstance(gmrs, Mapping):
            gmrs = _gmrs_from_state(gmrs, "plant state")
        gmrs = list(gmrs)
        if len(gmrs) == 0 or not all(isinstance(g, GaussianMixtureRegression) for g in gmrs):
            raise ValueError("gmrs must be a non-empty sequence of GaussianMixtureRegression")
        for i, g in enumerate(gmrs):
            if g.input_dim != 1 or g.output_dim != 1:
                raise ValueError(
                    f"gmrs[{i}] must map (..., 1) -> (..., 1), got d_in={g.input_dim}, "
                    f"d_out={g.output_dim}"
                )
        self.cfg = PlantConfig() if cfg is None else cfg
        if not isinstance(self.cfg, PlantConfig):
            raise ValueError(f"cfg must be a PlantConfig, got {type(self.cfg).__name__}")
        self.noise = NoiseConfig() if noise is None else noise
        self.limits = ControlLimits() if limits is None else limits
        self._check_settings(self.noise, self.limits)
        self.gmrs = nn.ModuleList(gmrs)
        ref = gmrs[0].means
        self.gmrs.to(dtype=ref.dtype, device=ref.device)
        d = len(gmrs)
        for name in ("theta", "state", "model_output", "load", "noise_variance", "measurement"):
            self.register_buffer(name, ref.new_zeros(0, d), persistent=False)
        self.register_buffer(
            "measurement_noise_var",
            torch.tensor(self.noise.camera_var, dtype=ref.dtype, device=ref.device),
            persistent=False,
        )
        self._generator: torch.Generator | None = None

    # ---------------------------------------------------------------- construction / assets
    @classmethod
    @torch.no_grad()
    def fit(
        cls,
        gmr_cfg: GMRConfig | None = None,
        cfg: PlantConfig | None = None,
        data: Any = None,
        dtype: torch.dtype = torch.float64,
        *,
        noise: NoiseConfig | None = None,
        limits: ControlLimits | None = None,
    ) -> I2RISPlant:
        """Fit one GMR per DoF (``docs/method.md`` §2) on bench data.

        Args:
            gmr_cfg: mixture size and EM settings (default :class:`GMRConfig`: K = 15).
            cfg: plant settings of the returned plant.
            data: a :class:`~i2ris_torch.data.BenchData`, or a pair ``(theta (T, D) [rad],
                x (T, D) [deg])``; ``None`` reads the shipped ``bench_data.csv``.
            dtype: buffer dtype of the returned plant (float64 keeps the fit exact).
            noise, limits: as in the constructor.
        """
        from ..data import BenchData, load_bench_data

        gmr_cfg = GMRConfig() if gmr_cfg is None else gmr_cfg
        if not isinstance(gmr_cfg, GMRConfig):
            raise ValueError(f"gmr_cfg must be a GMRConfig, got {type(gmr_cfg).__name__}")
        if data is None:
            data = load_bench_data()
        if isinstance(data, BenchData):
            theta, x = data.theta, data.x
        elif isinstance(data, Sequence) and len(data) == 2:
            theta, x = data
        else:
            raise ValueError("data must be a BenchData, a pair (theta, x) or None")
        theta = np.asarray(theta.detach().cpu() if isinstance(theta, Tensor) else theta, float)
        x = np.asarray(x.detach().cpu() if isinstance(x, Tensor) else x, float)
        if theta.ndim != 2 or theta.shape != x.shape:
            raise ValueError(
                f"theta and x must both have shape (T, D), got {theta.shape} and {x.shape}"
            )
        gmrs = [
            GaussianMixtureRegression.fit(
                theta[:, i], x[:, i], num_components=gmr_cfg.num_components,
                seed=gmr_cfg.seed, dtype=dtype, reg_covar=gmr_cfg.reg_covar,
                max_iter=gmr_cfg.max_iter, n_init=gmr_cfg.n_init,
            )
            for i in range(theta.shape[1])
        ]
        return cls(gmrs, cfg, noise=noise, limits=limits)

    def plant_state(self) -> dict[str, Any]:
        """What :meth:`save` writes: format tag, DoF names and one GMR ``state_dict`` per DoF."""
        return {
            "format": _FORMAT,
            "version": _VERSION,
            "dofs": list(DOF_NAMES[: self.num_dofs]),
            "gmrs": self._gmr_states(),
        }

    def save(self, directory: str | Path, metadata: Mapping[str, Any] | None = None) -> Path:
        """Write ``plant.pt`` (GMR state_dicts, float64) and ``plant.json`` (metadata plus the
        sha256 of ``plant.pt``) into ``directory``; return the directory."""
        return write_asset(directory, self.plant_state(), dict(metadata or {}), _FORMAT,
                           _VERSION)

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
    ) -> I2RISPlant:
        """Load a plant saved by :meth:`save` (settings as in the constructor).

        Raises:
            ValueError: missing, truncated, corrupted or mismatched asset; the message names
                the file.
        """
        check_dtype_device(dtype, device)
        directory = Path(directory)
        pt, js = directory / PLANT_FILE, directory / METADATA_FILE
        if not pt.is_file():
            raise ValueError(f"{pt}: plant asset not found")
        if js.is_file():
            expected = read_metadata(js, "plant").get("plant_sha256")
            if expected is not None and expected != file_sha256(pt):
                raise ValueError(
                    f"{pt}: sha256 does not match {js.name} (asset and metadata out of sync; "
                    f"rerun train/fit_plant.py)"
                )
        gmrs = _gmrs_from_state(load_state(pt, "plant"), str(pt))
        plant = cls(gmrs, cfg, noise=noise, limits=limits)
        dtype = torch.get_default_dtype() if dtype is None else dtype
        return plant.to(dtype=dtype, device=device)

    @classmethod
    def pretrained(
        cls,
        cfg: PlantConfig | None = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        *,
        noise: NoiseConfig | None = None,
        limits: ControlLimits | None = None,
    ) -> I2RISPlant:
        """The plant fitted by ``train/fit_plant.py`` on the shipped bench data (no network).

        ``dtype`` defaults to ``torch.get_default_dtype()``; the asset itself is float64.
        """
        return cls.from_directory(ASSET_DIR, cfg=cfg, dtype=dtype, device=device, noise=noise,
                                  limits=limits)

    @staticmethod
    def asset_metadata(directory: str | Path = ASSET_DIR) -> dict[str, Any]:
        """The ``plant.json`` metadata of a saved plant (empty when there is none)."""
        js = Path(directory) / METADATA_FILE
        return read_metadata(js, "plant") if js.is_file() else {}

    # ---------------------------------------------------------------- model helpers
    def mean(self, theta: Tensor) -> Tensor:
        """GMR mean ``m(theta)`` per DoF: ``(..., D)`` [rad] -> ``(..., D)`` [deg]
        (differentiable)."""
        self._check_dofs("theta", theta)
        return torch.cat([self._gmr(i)(theta[..., i : i + 1]) for i in range(self.num_dofs)],
                         dim=-1)

    def forward(self, theta: Tensor) -> Tensor:
        """Same as :meth:`mean`."""
        return self.mean(theta)

    def predict(self, theta: Tensor) -> tuple[Tensor, Tensor]:
        """GMR mean and variance per DoF, ``(..., D) -> ((..., D), (..., D))``."""
        self._check_dofs("theta", theta)
        out = [self._gmr(i).predict(theta[..., i : i + 1]) for i in range(self.num_dofs)]
        return torch.cat([m for m, _ in out], -1), torch.cat([v for _, v in out], -1)

    def slope(self, theta: Tensor) -> Tensor:
        """Local slope ``dm/dtheta`` [deg/rad], ``(..., D) -> (..., D)`` (autograd; the DoFs are
        decoupled, so the gradient of the sum is the elementwise derivative)."""
        self._check_dofs("theta", theta)
        with torch.enable_grad():
            t = theta.detach().requires_grad_(True)
            (grad,) = torch.autograd.grad(self.mean(t).sum(), t)
        return grad

    def noise_free_output(self, theta: Tensor) -> Tensor:
        """``m(theta) + load(m(theta))``, the plant without noise (output form), ``(..., D)``."""
        m = self.mean(theta)
        return m + self.load_term(m)

    @torch.no_grad()
    def motor_angle_for(
        self, x_target: Tensor, include_load: bool = True, iterations: int = 60
    ) -> Tensor:
        """Motor angles at which the noise-free plant shows ``x_target``.

        Inverts ``m(theta) (+ load)`` per element by bisection in float64 on
        ``[motor_min, motor_max]``. The fitted means are increasing on the whole motor range
        (``train/fit_plant.py`` checks and records the smallest slope), so the root is unique;
        a target outside the reachable range gives the nearest motor limit.

        Args:
            x_target: ``(..., D)`` tip angles [deg].
            include_load: invert ``m + load(m)`` (start at rest on the target) instead of ``m``.
            iterations: bisection steps (60 reach float64 resolution on ±3.5 rad).

        Returns:
            ``(..., D)`` motor angles [rad] in ``x_target``'s dtype.
        """
        self._check_dofs("x_target", x_target)
        self._check_inversion(x_target, iterations)
        target = x_target.to(torch.float64)
        lo = torch.full_like(target, self.limits.motor_min)
        hi = torch.full_like(target, self.limits.motor_max)
        fn = self.noise_free_output if include_load else self.mean
        below = fn(lo) >= target  # target at or below the lower end
        above = fn(hi) <= target
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            low_side = fn(mid) < target
            lo = torch.where(low_side, mid, lo)
            hi = torch.where(low_side, hi, mid)
        theta = 0.5 * (lo + hi)
        theta = torch.where(below, torch.full_like(theta, self.limits.motor_min), theta)
        theta = torch.where(above, torch.full_like(theta, self.limits.motor_max), theta)
        return theta.to(x_target.dtype)

    @torch.no_grad()
    def monotonicity(self, num: int = 2001) -> Tensor:
        """Smallest finite-difference slope of ``m`` over the motor range, ``(D,)`` [deg/rad]
        (positive: the mean is increasing, so :meth:`motor_angle_for` is well posed)."""
        num = grid_points("num", num, 2)  # a slope needs two points
        ref = self._ref()
        grid = torch.linspace(self.limits.motor_min, self.limits.motor_max, num,
                              dtype=torch.float64,
                              device=ref.device)
        m = self.mean(grid[:, None].expand(num, self.num_dofs))
        return (torch.diff(m, dim=0) / torch.diff(grid)[:, None]).min(dim=0).values

    # ---------------------------------------------------------------- simulation
    @torch.no_grad()
    def reset(
        self,
        batch_size: int,
        theta0: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> PlantStep:
        """Start ``B`` episodes at motor angles ``theta0``; report the first measurement.

        Args:
            batch_size: ``B``.
            theta0: ``(B, D)`` or ``(D,)`` motor angles [rad], clipped to the motor range;
                ``None`` is all zeros (use :meth:`motor_angle_for` to start on a target).
            generator: source of all noise of this episode batch; kept for the following
                :meth:`step` calls unless one passes its own.

        Returns:
            :class:`~i2ris_torch.types.PlantStep` with ``z[0]`` ``(B, D)`` [deg].
        """
        batch_size = self._batch_size(batch_size)
        require_generator("generator", generator)
        self.theta = self._start_angles(batch_size, theta0)
        self._generator = generator
        m = self.mean(self.theta)
        return self._start_episode(m, generator)

    @torch.no_grad()
    def step(self, u: Tensor, generator: torch.Generator | None = None) -> PlantStep:
        """Apply motor increments; report the new measurement and state.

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
        return self._advance(self.mean(self.theta), gen)

    def extra_repr(self) -> str:
        """Settings shown by ``repr``."""
        c, lim = self.cfg, self.limits
        return (f"D={self.num_dofs}, disturbance={c.disturbance!r}, "
                f"noise_coeff={self.noise.process_coeff}, load={c.load_coeff}x "
                f"sin({c.load_frequency}x [{c.load_unit}]), "
                f"motor=[{lim.motor_min}, {lim.motor_max}]")


def _gmrs_from_state(state: Any, where: str) -> list[GaussianMixtureRegression]:
    """Validate a saved plant state and build its GMRs; ``ValueError`` naming ``where``."""
    if not isinstance(state, Mapping) or state.get("format") != _FORMAT:
        raise ValueError(f"{where}: not an i2ris_torch plant asset (format tag missing)")
    if state.get("version") != _VERSION:
        raise ValueError(f"{where}: plant asset version {state.get('version')!r}, "
                         f"this library reads {_VERSION}")
    sds = state.get("gmrs")
    if not isinstance(sds, Sequence) or len(sds) != len(DOF_NAMES):
        raise ValueError(f"{where}: expected {len(DOF_NAMES)} GMR state_dicts "
                         f"({', '.join(DOF_NAMES)})")
    gmrs = []
    for i, sd in enumerate(sds):
        if not isinstance(sd, Mapping) or any(k not in sd for k in _GMR_KEYS):
            raise ValueError(f"{where}: GMR {i} must hold the keys {list(_GMR_KEYS)}")
        try:
            g = GaussianMixtureRegression.from_state_dict(sd)
        except (ValueError, RuntimeError, TypeError) as err:
            raise ValueError(f"{where}: GMR {i} ({DOF_NAMES[i]}) is invalid: {err}") from None
        if g.input_dim != 1 or g.output_dim != 1:
            raise ValueError(f"{where}: GMR {i} must be 1-in/1-out, got "
                             f"{g.input_dim}-in/{g.output_dim}-out")
        gmrs.append(g)
    return gmrs


@torch.no_grad()
def plant_characteristics(
    plant: I2RISPlant, theta: np.ndarray, x: np.ndarray, working_deg: float = 12.0
) -> dict[str, Any]:
    """Summary numbers of a fitted plant against its bench data (recorded in ``plant.json``).

    Per DoF: slope of ``m`` at the centre [deg/rad], ``m`` at the motor limits, the smallest
    slope over the motor range (monotone if > 0), the slope range where ``|m| <=
    working_deg``, the GMR std at the centre, the data's loop width near the centre and the
    RMS residual of the data about ``m``.
    """
    from ..data import hysteresis_width

    ref = plant._ref()
    grid = torch.linspace(plant.limits.motor_min, plant.limits.motor_max, 1401,
                          dtype=torch.float64, device=ref.device)
    grid2 = grid[:, None].expand(-1, plant.num_dofs)
    m, var = plant.predict(grid2)
    slope = plant.slope(grid2)
    centre = torch.zeros(1, plant.num_dofs, dtype=torch.float64, device=ref.device)
    th = torch.as_tensor(theta, dtype=torch.float64, device=ref.device)
    resid = torch.as_tensor(x, dtype=torch.float64, device=ref.device) - plant.mean(th)
    out: dict[str, Any] = {}
    for i, name in enumerate(DOF_NAMES[: plant.num_dofs]):
        work = m[:, i].abs() <= working_deg
        out[name] = {
            "slope_centre_deg_per_rad": round(float(plant.slope(centre)[0, i]), 4),
            "mean_at_motor_min_deg": round(float(m[0, i]), 4),
            "mean_at_motor_max_deg": round(float(m[-1, i]), 4),
            "min_slope_deg_per_rad": round(float(slope[:, i].min()), 4),
            "max_slope_deg_per_rad": round(float(slope[:, i].max()), 4),
            "monotone": bool(float(slope[:, i].min()) > 0.0),
            "working_region_deg": working_deg,
            "working_slope_min_deg_per_rad": round(float(slope[work, i].min()), 4),
            "working_slope_max_deg_per_rad": round(float(slope[work, i].max()), 4),
            "gmr_std_centre_deg": round(float(var[700, i].sqrt()), 4),
            "data_hysteresis_width_deg": round(hysteresis_width(theta[:, i], x[:, i]), 4),
            "data_rms_residual_deg": round(float(resid[:, i].square().mean().sqrt()), 4),
        }
    return out


def fit_plant_assets(
    csv_path: str | Path | None = None,
    gmr_cfg: GMRConfig | None = None,
    out_dir: str | Path = ASSET_DIR,
) -> dict[str, Any]:
    """Fit the plant on a bench CSV (default: the shipped one) and write ``plant.pt`` and
    ``plant.json`` to ``out_dir``; return the metadata written (no dates: reproducible)."""
    from ..config import config_to_dict
    from ..data import DEFAULT_BENCH_CSV, load_bench_data

    csv_path = DEFAULT_BENCH_CSV if csv_path is None else Path(csv_path)
    gmr_cfg = GMRConfig() if gmr_cfg is None else gmr_cfg
    data = load_bench_data(csv_path)
    plant = I2RISPlant.fit(gmr_cfg, data=data)
    meta = {
        "dofs": list(DOF_NAMES),
        "num_components": gmr_cfg.num_components,
        "gmr_config": config_to_dict(gmr_cfg),
        "bench_data_file": Path(csv_path).name,
        "bench_data_sha256": file_sha256(Path(csv_path)),
        "bench_data_rows": len(data),
        "characteristics": plant_characteristics(plant, data.theta, data.x),
    }
    plant.save(out_dir, meta)
    return meta
