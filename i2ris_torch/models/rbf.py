"""RBF identifier of the increment dynamics with a batched Kalman weight update
(``docs/method.md`` §3–4).

Per DoF d (the DoFs are decoupled in the paper's model) the identifier learns ``f`` in
``x[k+1] = x[k] + f(x[k], u[k]) · u[k]`` (paper eq. for the process model) with N Gaussian
basis functions over the standardised pair ``s = [(x - mu_x)/sd_x, (u - mu_u)/sd_u]``::

    phi_i = exp(-||s - c_i||^2 / (2 sigma_i^2)),   f_hat = phi^T w,   x_hat = x + f_hat · u.

``phi`` is dimensionless, so the weights carry the unit of ``f`` (deg/rad).

Two modules keep the fitted model apart from the online filter state:

- :class:`RBFModel` — what is fitted on bench data (standardisation, centres, widths, prior
  weights, noise statistics). Its ``forward`` uses the prior weights (or weights passed in)
  and does not depend on any batch: it is the non-adaptive ("frozen") model.
- :class:`RBFIdentifier` — an :class:`RBFModel` plus each episode's weights ``w (B, D, N)``
  and covariance ``P (B, D, N, N)`` (kept in float64), which :meth:`RBFIdentifier.update`
  adapts with the linear Kalman step of :func:`i2ris_torch.estimation.kalman.kalman_update`
  (``H = d f_hat / d w = phi``, ``docs/method.md`` §4). It is the adaptive model.

Key symbols: ``B`` episodes, ``M`` MPPI samples, ``D`` DoFs, ``N`` basis functions,
``T`` bench transitions. Units: ``x`` deg, ``u`` rad (increment), ``f`` deg/rad.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor, nn

from ..config import KalmanConfig, NoiseConfig, RBFConfig
from ..estimation.kalman import kalman_update
from ..noise import increment_variance
from ..types import (
    KalmanStep,
    real_number,
    require_generator,
    require_instance,
    require_tensor,
    resize_to_saved,
    whole_number,
)
from ._checks import check_dtype_device, grid_points, read_metadata, sklearn_seed

__all__ = ["RBFModel", "CoupledRBFModel", "RBFIdentifier", "PRESETS", "shipped_asset",
           "shipped_assets"]

# Noise presets of docs/method.md §4. ``paper``: the paper's P0 = I, Q' = 0.07 I, R' = 0.1
# (R' in the ratio measurement's units). ``default``: P0 = I, a small random-walk Q' and R from
# the noise law (``measurement_noise`` None here means "from the noise law", see ``update``).
PRESETS: dict[str, dict[str, float | None]] = {
    "paper": {"p0": 1.0, "process_noise": 0.07, "measurement_noise": 0.1},
    "default": {"p0": 1.0, "process_noise": 1e-4, "measurement_noise": None},
}

_ASSET = "identifier"


def _as_tensor(a: Any, name: str) -> Tensor:
    t = torch.as_tensor(np.asarray(a, dtype=np.float64) if not isinstance(a, Tensor) else a)
    t = t.detach().to(torch.float64).cpu()
    if t.dim() == 1:
        t = t.unsqueeze(-1)
    if t.dim() != 2:
        raise ValueError(f"{name} must have shape (T, D), got {tuple(t.shape)}")
    return t


def _structure(num_dofs: object, num_basis: object) -> tuple[int, int]:
    """``(D, N)`` of a model; a float would otherwise be truncated (2.7 -> 2) silently."""
    return grid_points("num_dofs", num_dofs, 1), grid_points("num_basis", num_basis, 1)


def _kmeans_args(seed: object, n_init: object) -> tuple[int, int]:
    """``seed`` and ``n_init`` checked here: scikit-learn's errors name ``random_state``."""
    return sklearn_seed("seed", seed), grid_points("n_init", n_init, 1)


def _kmeans_basis(s: np.ndarray, N: int, seed: int, n_init: int, where: str
                  ) -> tuple[Tensor, float]:
    """Centres ``(N, k)`` by scikit-learn's ``KMeans`` on standardised inputs ``s (T, k)``
    and the width ``sigma = d_max / sqrt(2N)`` of ``docs/method.md`` §3 (paper ref.
    [yang2018fast]); ``ValueError`` naming ``where`` when the centres coincide (zero widths:
    every basis value 0/0)."""
    from sklearn.cluster import KMeans

    km = KMeans(n_clusters=N, random_state=seed, n_init=n_init).fit(s)
    c = torch.as_tensor(km.cluster_centers_, dtype=torch.float64)
    d_max = float(torch.cdist(c, c).max()) if N > 1 else 1.0
    if not d_max > 0.0:
        raise ValueError(f"{where}: the {s.shape[0]} (x, u) rows have no spread (the centres "
                         "coincide); fit on data that moves the motor")
    return c, d_max / math.sqrt(2.0 * N)


def _refresh_after_load(module: RBFModel, _incompatible_keys: Any) -> None:
    module._refresh()


def _value_problem(key: str, t: Tensor) -> str | None:
    """What is wrong with the values of fitted buffer ``key`` (None: nothing): every buffer
    must be finite, and the two that the fused feature constants divide by (``_refresh``)
    positive; NaN/inf or zero widths made every prediction and Kalman update non-finite."""
    if not torch.isfinite(t).all():
        return "has non-finite values"
    if key in ("input_std", "widths") and not (t > 0).all():
        return "must be positive"
    return None


def _check_before_load(module: nn.Module, state_dict: Mapping[str, Any], prefix: str,
                       *_args: Any) -> None:
    """``load_state_dict`` pre hook (module level so that the module stays picklable): the
    fitted buffers' values (:func:`_value_problem`) before any of them is copied. An
    :class:`RBFIdentifier` runs the same check before it loads its own weights."""
    for key in RBFModel._ASSET_BUFFERS:
        t = state_dict.get(prefix + key)
        if not isinstance(t, Tensor) or not t.dtype.is_floating_point:
            continue  # a missing or mistyped entry: load_state_dict's own error
        problem = _value_problem(key, t)
        if problem is not None:
            raise ValueError(f"load_state_dict: {prefix + key} {problem}")


def shipped_asset() -> Path:
    """Path of the shipped identifier asset (``i2ris_torch/assets/identifier.pt``)."""
    return Path(str(resources.files("i2ris_torch") / "assets" / f"{_ASSET}.pt"))


def shipped_assets() -> list[Path]:
    """Paths of every shipped identifier asset: :func:`shipped_asset` (N = 10, the paper's
    structure) first, then the other fitted structures, ``identifier_*.pt`` (e.g.
    ``identifier_n15.pt`` for ``tuned.yaml``'s 15 basis functions), by name."""
    folder = shipped_asset().parent
    return [shipped_asset(), *sorted(folder.glob(f"{_ASSET}_*.pt"))]


class RBFModel(nn.Module):
    """The fitted per-DoF RBF model ``x_next = x + f_hat(x, u) · u`` (``docs/method.md`` §3).

    Satisfies the dynamics protocol with the prior weights: it is the non-adaptive model, and
    its output does not depend on any batch. Build it with :meth:`from_data` (k-means centres
    + ridge pretraining on bench transitions) or :meth:`pretrained` (the shipped asset); the
    bare constructor gives placeholder centres and zero prior weights.

    Args:
        num_dofs: D.
        num_basis: N basis functions per DoF.

    Buffers:
        input_mean, input_std: ``(D, 2)`` standardisation of ``[x, u]``.
        centers: ``(D, N, 2)`` in standardised units. widths: ``(D, N)``.
        prior_weights: ``(D, N)`` pretrained (or zero) weights [deg/rad].
        model_error_var: ``(D,)`` variance of the increment model's error on the bench data
            with the measurement noise removed [deg^2] (used by the ``default`` preset's R).
        residual_var: ``(D,)`` total increment residual variance on the bench data [deg^2].
    """

    input_mean: Tensor
    input_std: Tensor
    centers: Tensor
    widths: Tensor
    prior_weights: Tensor
    model_error_var: Tensor
    residual_var: Tensor
    _x_scale: Tensor
    _x_shift: Tensor
    _u_scale: Tensor
    _u_shift: Tensor
    _x_scale_n: Tensor
    _x_shift_n: Tensor
    _u_scale_n: Tensor
    _u_shift_n: Tensor

    def __init__(self, num_dofs: int = 2, num_basis: int = 10) -> None:
        super().__init__()
        D, N = _structure(num_dofs, num_basis)
        self.register_buffer("input_mean", torch.zeros(D, 2))
        self.register_buffer("input_std", torch.ones(D, 2))
        # Placeholder layout (a row of centres along x); from_data/pretrained replace it.
        centers = torch.zeros(D, N, 2)
        centers[..., 0] = torch.linspace(-2.0, 2.0, N) if N > 1 else 0.0
        self.register_buffer("centers", centers)
        self.register_buffer("widths", torch.ones(D, N))
        self.register_buffer("prior_weights", torch.zeros(D, N))
        self.register_buffer("model_error_var", torch.zeros(D))
        self.register_buffer("residual_var", torch.zeros(D))
        # Derived constants of the fused feature map (see _refresh); not saved, rebuilt on load.
        self.register_buffer("_x_scale", torch.ones(D, N), persistent=False)
        self.register_buffer("_x_shift", torch.zeros(D, N), persistent=False)
        self.register_buffer("_u_scale", torch.ones(D, N), persistent=False)
        self.register_buffer("_u_shift", torch.zeros(D, N), persistent=False)
        # The same constants as (N, 1, D, 1), basis slowest: the layout of the samples-
        # innermost path of f_hat (see _f_hat_samples_innermost).
        for name in ("_x_scale", "_x_shift", "_u_scale", "_u_shift"):
            self.register_buffer(name + "_n", torch.zeros(N, 1, D, 1), persistent=False)
        self._refresh()
        self.register_load_state_dict_pre_hook(_check_before_load)
        self.register_load_state_dict_post_hook(_refresh_after_load)

    @property
    def num_dofs(self) -> int:
        """``D``."""
        return self.centers.shape[0]

    @property
    def num_basis(self) -> int:
        """``N``."""
        return self.centers.shape[1]

    def extra_repr(self) -> str:
        """Structure shown by ``repr``."""
        return f"num_dofs={self.num_dofs}, num_basis={self.num_basis}"

    @torch.no_grad()
    def _refresh(self) -> None:
        """Fold standardisation, centres and widths into ``dx = x·a + b`` (one fused op each).

        ``((x - mu)/sd - c) / (sqrt(2)·sigma)`` equals ``x·a + b`` with
        ``a = 1/(sqrt(2)·sigma·sd)`` and ``b = -(mu/sd + c)/(sqrt(2)·sigma)``, so
        ``phi = exp(-(dx^2 + du^2))``.
        """
        denom = math.sqrt(2.0) * self.widths  # (D, N)
        mean, std = self.input_mean, self.input_std  # (D, 2)
        self._x_scale.copy_(1.0 / (denom * std[:, :1]))
        self._x_shift.copy_(-(mean[:, :1] / std[:, :1] + self.centers[..., 0]) / denom)
        self._u_scale.copy_(1.0 / (denom * std[:, 1:]))
        self._u_shift.copy_(-(mean[:, 1:] / std[:, 1:] + self.centers[..., 1]) / denom)
        for name in ("_x_scale", "_x_shift", "_u_scale", "_u_shift"):
            src = getattr(self, name)  # (D, N)
            getattr(self, name + "_n").copy_(src.T.reshape(src.shape[1], 1, src.shape[0], 1))

    def _apply(self, fn, recurse: bool = True):  # noqa: ANN001
        out = super()._apply(fn, recurse)
        self._refresh()  # rebuild the folded constants at the new precision
        return out

    # ------------------------------------------------------------------------------------
    # Prediction (differentiable; the MPPI/MPC hot path)
    # ------------------------------------------------------------------------------------

    def features(self, x: Tensor, u: Tensor) -> Tensor:
        """Basis values ``phi (..., D, N)`` for ``x, u (..., D)``: four fused ops plus the exp."""
        dx = torch.addcmul(self._x_shift, x.unsqueeze(-1), self._x_scale)  # (..., D, N)
        du = torch.addcmul(self._u_shift, u.unsqueeze(-1), self._u_scale)
        return torch.exp(-torch.addcmul(dx * dx, du, du))

    def f_hat(self, x: Tensor, u: Tensor, weights: Tensor | None = None) -> Tensor:
        """The paper's ``f_hat(x, u) = phi(x, u)^T w`` [deg/rad].

        Args:
            x: ``(..., D)`` tip angles [deg].
            u: motor increments [rad], broadcastable with ``x``.
            weights: ``(D, N)`` or weights already viewed to broadcast against
                ``(..., D, N)``; ``None`` uses ``prior_weights``.
        """
        w = self.prior_weights if weights is None else weights
        if self._samples_innermost(x, u, w):
            return self._f_hat_samples_innermost(x, u, w)
        return (self.features(x, u) * w).sum(-1)

    #: Layout hint for sampling controllers (``MPPIConfig.samples_innermost``): :meth:`f_hat`
    #: has a samples-innermost path (the decoupled features only).
    samples_innermost = True

    def _samples_innermost(self, x: Tensor, u: Tensor, w: Tensor) -> bool:
        """Whether ``u (B, M, D)`` is laid out with the samples contiguous (the layout of
        MPPI's samples) and the weights are ``(D, N)`` or ``(B, 1, D, N)``."""
        return (self.samples_innermost and u.ndim == 3 and x.ndim == 3
                and u.shape[1] > 1 and u.stride(1) == 1 and u.stride(2) != 1
                and (w.ndim == 2 or (w.ndim == 4 and w.shape[1] == 1)))

    def _f_hat_samples_innermost(self, x: Tensor, u: Tensor, w: Tensor) -> Tensor:
        """:meth:`f_hat` for samples-innermost ``(B, M, D)`` inputs, computed as ``(N, B, D,
        M)`` with the basis sum as the outer loop, so that inductor vectorises along the
        samples (16 of 16 lanes) instead of along the N = 10 basis functions with a
        horizontal reduction per element (measured: the (1, 4096, 20) rollout in 1.4 ms
        instead of 2.5 ms). The same sum, in another order (equal to rounding)."""
        xt, ut = x.transpose(-1, -2), u.transpose(-1, -2)  # (B, D, M), M contiguous
        if w.ndim == 2:
            wt = w.T[:, None, :, None]  # (N, 1, D, 1)
        else:
            wt = w.movedim(-1, 0).transpose(-1, -2)  # (B, 1, D, N) -> (N, B, D, 1)
        dx = torch.addcmul(self._x_shift_n, xt, self._x_scale_n)  # (N, B, D, M)
        du = torch.addcmul(self._u_shift_n, ut, self._u_scale_n)
        f = (torch.exp(-torch.addcmul(dx * dx, du, du)) * wt).sum(0)  # (B, D, M)
        return f.transpose(-1, -2)

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        """Predicted next state ``x + f_hat(x, u) · u`` with the prior weights.

        Args:
            x: ``(..., D)`` tip angles [deg]. u: motor increments [rad], broadcastable.

        Returns:
            ``x_next`` with the broadcast shape of ``x`` and ``u`` [deg].
        """
        if not (isinstance(x, Tensor) and isinstance(u, Tensor)):  # one test on the hot path
            require_tensor("x", x)
            require_tensor("u", u)
        shape = torch.broadcast_shapes(x.shape, u.shape)
        if len(shape) == 0 or shape[-1] != self.num_dofs:
            raise ValueError(f"x and u must have shape (..., {self.num_dofs}), got "
                             f"{tuple(shape)}")
        return torch.addcmul(x, self.f_hat(x, u), u)

    # ------------------------------------------------------------------------------------
    # Fitting
    # ------------------------------------------------------------------------------------

    @classmethod
    def from_data(
        cls,
        x: Tensor | np.ndarray,
        u: Tensor | np.ndarray,
        x_next: Tensor | np.ndarray,
        cfg: RBFConfig | None = None,
    ) -> RBFModel:
        """Fit centres/widths and pretrained weights on bench transitions (``docs/method.md``
        §3).

        Args:
            x: ``(T, D)`` measured tip angles [deg] (consecutive transitions of one continuous
                recording: the noise estimate uses the lag-1 correlation of the residuals).
            u: ``(T, D)`` motor increments [rad].
            x_next: ``(T, D)`` measured next tip angles [deg].
            cfg: structure (N, ridge, k-means seed); ``cfg.coupled`` returns a
                :class:`CoupledRBFModel` (docs/method.md §10).
        """
        cfg = cfg if cfg is not None else RBFConfig()
        require_instance("cfg", cfg, RBFConfig, "an")
        if cfg.coupled and cls is RBFModel:
            return CoupledRBFModel.from_data(x, u, x_next, cfg)
        xt = _as_tensor(x, "x")
        model = cls(xt.shape[1], cfg.num_basis).to(torch.float64)
        model.fit_centers(x, u, seed=cfg.kmeans_seed, n_init=cfg.kmeans_n_init)
        model.pretrain(x, u, x_next, ridge=cfg.ridge)
        return model.to(torch.get_default_dtype())

    @torch.no_grad()
    def fit_centers(
        self, x: Tensor | np.ndarray, u: Tensor | np.ndarray, seed: int = 0, n_init: int = 10
    ) -> RBFModel:
        """Standardise ``[x, u]``, place centres by k-means and set ``sigma = d_max/sqrt(2N)``.

        Args:
            x: ``(T, D)`` tip angles [deg]. u: ``(T, D)`` motor increments [rad].
            seed: ``random_state`` of scikit-learn's ``KMeans``. n_init: its restarts.
        """
        seed, n_init = _kmeans_args(seed, n_init)
        xt, ut = _as_tensor(x, "x"), _as_tensor(u, "u")
        D, N = self.num_dofs, self.num_basis
        if xt.shape != ut.shape or xt.shape[1] != D:
            raise ValueError(
                f"x and u must both have shape (T, {D}), got {tuple(xt.shape)} and "
                f"{tuple(ut.shape)}"
            )
        mean = torch.zeros(D, 2, dtype=torch.float64)
        std = torch.ones(D, 2, dtype=torch.float64)
        centers = torch.zeros(D, N, 2, dtype=torch.float64)
        widths = torch.zeros(D, N, dtype=torch.float64)
        for d in range(D):
            pair = torch.stack([xt[:, d], ut[:, d]], dim=-1)  # (T, 2)
            pair = pair[torch.isfinite(pair).all(-1)]
            if pair.shape[0] < N:
                raise ValueError(f"need at least {N} finite pairs for DoF {d}, got {pair.shape[0]}")
            mean[d] = pair.mean(0)
            std[d] = pair.std(0).clamp_min(1e-12)
            s = ((pair - mean[d]) / std[d]).numpy()
            centers[d], widths[d] = _kmeans_basis(s, N, seed, n_init, f"DoF {d}")
        self.input_mean.copy_(mean)
        self.input_std.copy_(std)
        self.centers.copy_(centers)
        self.widths.copy_(widths)
        self._refresh()
        return self

    @torch.no_grad()
    def pretrain(
        self,
        x: Tensor | np.ndarray,
        u: Tensor | np.ndarray,
        x_next: Tensor | np.ndarray,
        ridge: float = 1e-3,
    ) -> dict[str, list[float]]:
        """Ridge least squares of the increment model ``x_next - x ~ u · phi^T w``
        (``docs/method.md`` §3).

        Sets ``prior_weights``, ``residual_var`` and
        ``model_error_var``. The measured increment carries the camera noise of both samples:
        its residual ``e_k`` has lag-1 autocovariance ``-sigma_v^2`` from the shared sample, so
        ``sigma_v^2 ≈ -cov(e_k, e_{k+1})`` and the model-error variance is
        ``var(e) - 2 sigma_v^2`` (floored at 0). This separates the bench data's own noise
        (not present in the plant) from what the 10 basis functions cannot represent.

        Args:
            x, u, x_next: ``(T, D)`` consecutive transitions [deg, rad, deg].
            ridge: relative penalty; ``lambda = ridge · trace(A^T A) / N``.

        Returns:
            per-DoF lists ``rmse``, ``residual_var``, ``noise_var``, ``model_error_var``.
        """
        xt, ut, xn = _as_tensor(x, "x"), _as_tensor(u, "u"), _as_tensor(x_next, "x_next")
        D, N = self.num_dofs, self.num_basis
        if not (xt.shape == ut.shape == xn.shape) or xt.shape[1] != D:
            raise ValueError(
                f"x, u, x_next must all have shape (T, {D}), got {tuple(xt.shape)}, "
                f"{tuple(ut.shape)}, {tuple(xn.shape)}"
            )
        if ridge < 0:
            raise ValueError(f"ridge must be >= 0, got {ridge}")
        ref = copy.deepcopy(self).to("cpu", torch.float64)  # fit in float64 on the CPU
        out: dict[str, list[float]] = {"rmse": [], "residual_var": [], "noise_var": [],
                                       "model_error_var": []}
        weights = torch.zeros(D, N, dtype=torch.float64)
        phi_all = ref.features(xt.nan_to_num(), ut.nan_to_num())  # (T, D, N)
        for d in range(D):
            ok = torch.isfinite(xt[:, d]) & torch.isfinite(ut[:, d]) & torch.isfinite(xn[:, d])
            if not ok.any():
                # No equation at all: the ridge term is then 0 too and the solve is singular.
                where = "x_next" if not torch.isfinite(xn[:, d]).any() else "(x, u, x_next)"
                raise ValueError(f"{where} has no finite rows (DoF {d})")
            A = (ut[:, d : d + 1] * phi_all[:, d])[ok]  # (T, N)
            z = (xn[:, d] - xt[:, d])[ok]  # (T,)
            AtA = A.T @ A
            lam = ridge * torch.trace(AtA) / N
            wd = torch.linalg.solve(AtA + lam * torch.eye(N, dtype=torch.float64), A.T @ z)
            e = z - A @ wd
            var = float((e * e).mean())
            # Lag-1 autocovariance over transitions that are consecutive in the recording.
            both = ok[1:] & ok[:-1]
            e_full = torch.zeros_like(xt[:, d])
            e_full[ok] = e
            lag1 = float((e_full[1:] * e_full[:-1])[both].mean()) if both.any() else 0.0
            noise = max(-lag1, 0.0)
            weights[d] = wd
            out["rmse"].append(math.sqrt(var))
            out["residual_var"].append(var)
            out["noise_var"].append(noise)
            out["model_error_var"].append(max(var - 2.0 * noise, 0.0))
        dt = self.prior_weights.dtype
        self.prior_weights.copy_(weights.to(dt))
        self.residual_var.copy_(torch.tensor(out["residual_var"], dtype=dt))
        self.model_error_var.copy_(torch.tensor(out["model_error_var"], dtype=dt))
        return out

    # ------------------------------------------------------------------------------------
    # Assets
    # ------------------------------------------------------------------------------------

    _ASSET_BUFFERS = (
        "input_mean", "input_std", "centers", "widths", "prior_weights", "model_error_var",
        "residual_var",
    )

    def save(self, path: str | Path, metadata: dict[str, Any] | None = None) -> tuple[Path, Path]:
        """Write ``<path>.pt`` (the fitted buffers, float64) and ``<path>.json`` (metadata).

        Returns:
            the two paths written.
        """
        base = Path(path).with_suffix("")
        tensors = {k: getattr(self, k).detach().to("cpu", torch.float64).clone()
                   for k in self._ASSET_BUFFERS}
        pt, js = base.with_suffix(".pt"), base.with_suffix(".json")
        torch.save(tensors, pt)
        meta = {"num_dofs": self.num_dofs, "num_basis": self.num_basis, **(metadata or {})}
        meta["buffers"] = {k: v.tolist() for k, v in tensors.items()}
        js.write_text(json.dumps(meta, indent=2) + "\n")
        return pt, js

    #: How an asset's layout is named in messages.
    _LAYOUT = ""

    @staticmethod
    def _input_columns(D: int) -> int:
        """The standardised input columns of each DoF's basis for ``D`` DoFs: its own
        ``x, u``."""
        return 2

    @classmethod
    def _check_asset_tensors(cls, pt: Path, tensors: dict[str, Any], D: int, N: int) -> None:
        """Reject a loaded asset whose buffers have the wrong shape or non-finite values.

        ``copy_`` would broadcast e.g. a ``(D, N, 1)`` centres tensor into ``(D, N, 2)``
        silently, and NaN/inf buffers would make every prediction NaN, so both are checked
        against the layout implied by ``D, N`` (from ``centers``) before anything is copied.
        """
        k = cls._input_columns(D)
        expected = {
            "input_mean": (D, k), "input_std": (D, k), "centers": (D, N, k), "widths": (D, N),
            "prior_weights": (D, N), "model_error_var": (D,), "residual_var": (D,),
        }
        for key, shape in expected.items():
            t = tensors[key]
            if not isinstance(t, Tensor) or not t.dtype.is_floating_point:
                raise ValueError(f"{pt}: identifier asset buffer {key!r} must be a floating "
                                 f"tensor, got {type(t).__name__}")
            if tuple(t.shape) != shape:
                raise ValueError(f"{pt}: identifier asset buffer {key!r} has shape "
                                 f"{tuple(t.shape)}, expected {shape} ({cls._LAYOUT}D={D}, "
                                 f"N={N})")
            problem = _value_problem(key, t)
            if problem is not None:
                raise ValueError(f"{pt}: identifier asset buffer {key!r} {problem}")

    @classmethod
    def load(
        cls,
        path: str | Path,
        num_basis: int | None = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> RBFModel:
        """Load a model written by :meth:`save` (``path`` with or without ``.pt``).

        ``dtype`` defaults to ``torch.get_default_dtype()`` (the asset itself is float64);
        ``num_basis``, when given, must match the asset.
        """
        check_dtype_device(dtype, device)
        pt = Path(path).with_suffix(".pt")
        if not pt.is_file():
            raise FileNotFoundError(f"{pt}: identifier asset not found")
        try:
            tensors = torch.load(pt, map_location="cpu", weights_only=True)
            D, N = tensors["centers"].shape[:2]
            missing = [k for k in cls._ASSET_BUFFERS if k not in tensors]
        except Exception as err:  # torch raises many types for a bad zip/pickle
            raise ValueError(f"{pt}: cannot read identifier asset ({err})") from None
        if missing:
            raise ValueError(f"{pt}: identifier asset lacks {missing}")
        cls._check_asset_tensors(pt, tensors, int(D), int(N))
        if num_basis is not None and num_basis != N:
            raise ValueError(
                f"rbf.num_basis={num_basis} but the asset {pt} has N={N}; refit it with "
                f"train/fit_identifier.py --set rbf.num_basis={num_basis} --out PATH"
            )
        model = cls(int(D), int(N)).to(torch.float64)
        with torch.no_grad():
            for k in cls._ASSET_BUFFERS:
                getattr(model, k).copy_(tensors[k])
        model._refresh()
        dtype = torch.get_default_dtype() if dtype is None else dtype
        return model.to(dtype=dtype, device=device)

    @classmethod
    def pretrained(
        cls,
        num_basis: int | None = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
    ) -> RBFModel:
        """The model fitted on the shipped bench data (``i2ris_torch/assets``, no network);
        arguments as in :meth:`load`."""
        return cls.load(shipped_asset(), num_basis=num_basis, dtype=dtype, device=device)

    @staticmethod
    def asset_metadata(path: str | Path | None = None) -> dict[str, Any]:
        """The ``.json`` metadata written beside a saved model (the shipped one by default)."""
        js = Path(shipped_asset() if path is None else path).with_suffix(".json")
        return read_metadata(js, "identifier") if js.is_file() else {}



class CoupledRBFModel(RBFModel):
    """The RBF model of a coupled robot (``rbf.coupled: true``, ``docs/method.md`` §10).

    Same increment model and weights as :class:`RBFModel`, ``x_d[k+1] = x_d + phi_d^T w_d ·
    u_d``, but every DoF's basis is over the standardised vector of *all* DoFs' tip angles
    and increments, ``s = [(x_1..x_D, u_1..u_D) - mu] / sd`` (4-D for pitch and yaw), so
    pitch's slope can depend on the yaw state and increment. The Kalman update keeps its form
    (``H = u_d · phi_d``, :meth:`RBFIdentifier.update`). Per DoF the other DoFs' columns enter
    the distance with ``rbf.coupled_cross_weight`` (k-means centres and widths per DoF in that
    weighted space); the buffers keep the per-DoF layout of :class:`RBFModel` with ``2D``
    input columns. Note that with this form DoF d moves only when its own motor does: a
    cross increment (pitch following a yaw move at ``u_pitch = 0``) is not representable.

    Args:
        num_dofs: D.
        num_basis: N basis functions per DoF.

    Buffers:
        input_mean, input_std: ``(D, 2D)``. centers: ``(D, N, 2D)``. widths, prior_weights:
        ``(D, N)``. model_error_var, residual_var: ``(D,)`` (as in :class:`RBFModel`).
    """

    _scale: Tensor
    _shift: Tensor
    samples_innermost = False  # joint features: the generic path only

    def __init__(self, num_dofs: int = 2, num_basis: int = 10) -> None:
        nn.Module.__init__(self)
        D, N = _structure(num_dofs, num_basis)
        k = 2 * D
        self.register_buffer("input_mean", torch.zeros(D, k))
        self.register_buffer("input_std", torch.ones(D, k))
        centers = torch.zeros(D, N, k)
        centers[..., 0] = torch.linspace(-2.0, 2.0, N) if N > 1 else 0.0
        self.register_buffer("centers", centers)
        self.register_buffer("widths", torch.ones(D, N))
        self.register_buffer("prior_weights", torch.zeros(D, N))
        self.register_buffer("model_error_var", torch.zeros(D))
        self.register_buffer("residual_var", torch.zeros(D))
        self.register_buffer("_scale", torch.ones(D, N, k), persistent=False)
        self.register_buffer("_shift", torch.zeros(D, N, k), persistent=False)
        self._refresh()
        self.register_load_state_dict_pre_hook(_check_before_load)
        self.register_load_state_dict_post_hook(_refresh_after_load)

    def extra_repr(self) -> str:
        """Structure shown by ``repr``."""
        return f"num_dofs={self.num_dofs}, num_basis={self.num_basis}, coupled=True"

    @torch.no_grad()
    def _refresh(self) -> None:
        """Fold standardisation, centres and widths into ``d = s·a + b`` per input column."""
        denom = math.sqrt(2.0) * self.widths.unsqueeze(-1)  # (D, N, 1)
        mean, std = self.input_mean.unsqueeze(1), self.input_std.unsqueeze(1)  # (D, 1, 2D)
        self._scale.copy_(1.0 / (denom * std))
        self._shift.copy_(-(mean / std + self.centers) / denom)

    def features(self, x: Tensor, u: Tensor) -> Tensor:
        """Basis values ``phi (..., D, N)`` for ``x, u (..., D)`` over the joint ``(x, u)``."""
        x, u = torch.broadcast_tensors(x, u)
        z = torch.cat([x, u], dim=-1)[..., None, None, :]  # (..., 1, 1, 2D)
        d = torch.addcmul(self._shift, z, self._scale)  # (..., D, N, 2D)
        return torch.exp(-(d * d).sum(-1))

    @classmethod
    def from_data(
        cls,
        x: Tensor | np.ndarray,
        u: Tensor | np.ndarray,
        x_next: Tensor | np.ndarray,
        cfg: RBFConfig | None = None,
    ) -> CoupledRBFModel:
        """Fit centres/widths (weighted by ``cfg.coupled_cross_weight``) and the pretrained
        weights on bench transitions, as :meth:`RBFModel.from_data`.

        Args:
            x, u, x_next: ``(T, D)`` consecutive transitions [deg, rad, deg].
            cfg: structure (N, ridge, k-means seed, cross weight); ``coupled`` is implied.
        """
        cfg = cfg if cfg is not None else RBFConfig(coupled=True)
        require_instance("cfg", cfg, RBFConfig, "an")
        xt = _as_tensor(x, "x")
        model = cls(xt.shape[1], cfg.num_basis).to(torch.float64)
        model.fit_centers(x, u, seed=cfg.kmeans_seed, n_init=cfg.kmeans_n_init,
                          cross_weight=cfg.coupled_cross_weight)
        model.pretrain(x, u, x_next, ridge=cfg.ridge)
        return model.to(torch.get_default_dtype())

    @torch.no_grad()
    def fit_centers(
        self, x: Tensor | np.ndarray, u: Tensor | np.ndarray, seed: int = 0, n_init: int = 10,
        cross_weight: float = 0.25,
    ) -> CoupledRBFModel:
        """Per DoF d: standardise the joint ``[x, u]`` ``(T, 2D)``, multiply the other DoFs'
        columns by ``cross_weight``, place N centres by k-means in that space and set
        ``sigma = d_max/sqrt(2N)`` (``docs/method.md`` §3). The weight is folded into
        ``input_std`` (``sd / weight``), so :meth:`features` needs nothing else.

        Args:
            x: ``(T, D)`` tip angles [deg]. u: ``(T, D)`` motor increments [rad].
            seed: ``random_state`` of scikit-learn's ``KMeans``. n_init: its restarts.
            cross_weight: in ``(0, 1]``; 1 is the isotropic joint basis.
        """
        seed, n_init = _kmeans_args(seed, n_init)
        xt, ut = _as_tensor(x, "x"), _as_tensor(u, "u")
        D, N = self.num_dofs, self.num_basis
        if xt.shape != ut.shape or xt.shape[1] != D:
            raise ValueError(
                f"x and u must both have shape (T, {D}), got {tuple(xt.shape)} and "
                f"{tuple(ut.shape)}"
            )
        if not 0.0 < real_number("cross_weight", cross_weight) <= 1.0:
            raise ValueError(f"cross_weight must be in (0, 1], got {cross_weight!r}")
        z = torch.cat([xt, ut], dim=1)  # (T, 2D)
        z = z[torch.isfinite(z).all(-1)]
        if z.shape[0] < N:
            raise ValueError(f"need at least {N} finite rows of (x, u), got {z.shape[0]}")
        mean, std = z.mean(0), z.std(0).clamp_min(1e-12)
        dt = self.centers.dtype
        for d in range(D):
            w = torch.full((2 * D,), float(cross_weight), dtype=torch.float64)
            w[d] = w[D + d] = 1.0  # the DoF's own x and u
            s = ((z - mean) / std * w).numpy()
            c, width = _kmeans_basis(s, N, seed, n_init, f"DoF {d}")
            self.input_mean[d] = mean.to(dt)
            self.input_std[d] = (std / w).to(dt)
            self.centers[d] = c.to(dt)
            self.widths[d] = width
        self._refresh()
        return self

    def save(self, path: str | Path, metadata: dict[str, Any] | None = None) -> tuple[Path, Path]:
        """As :meth:`RBFModel.save`, with ``"coupled": true`` in the metadata."""
        return super().save(path, {"coupled": True, **(metadata or {})})

    _LAYOUT = "coupled, "

    @staticmethod
    def _input_columns(D: int) -> int:
        """Every DoF's ``x`` and ``u``."""
        return 2 * D


class RBFIdentifier(nn.Module):
    """The adaptive identifier: an :class:`RBFModel` plus per-episode Kalman filter state.

    Satisfies :class:`~i2ris_torch.types.Identifier`. Call :meth:`reset` before a batch of
    episodes; until then (or with ``batch_size=1``) one set of weights broadcasts over any
    batch. The fitted model is ``self.model``; the non-adaptive (frozen) dynamics is that
    model itself, so "adaptive or frozen" is the choice of which of the two a controller
    gets (:mod:`i2ris_torch.factory`).

    Args:
        model: the fitted :class:`RBFModel` (shared, not copied).
        kalman: noise settings of the weight update (``docs/method.md`` §4); default preset
            if ``None``.
        init: ``pretrained`` (each episode starts from the prior weights) or ``random``
            (each episode draws the paper's ``w0 ~ N(0, I)`` at :meth:`reset`).
        noise: the plant's noise model, used by the ``default`` preset's R.

    Buffers:
        weights: ``(B, D, N)`` per-episode weights. covariance: ``(B, D, N, N)`` (float64).
    """

    weights: Tensor
    covariance: Tensor

    def __init__(
        self,
        model: RBFModel | None = None,
        kalman: KalmanConfig | None = None,
        init: Literal["random", "pretrained"] = "pretrained",
        noise: NoiseConfig | None = None,
    ) -> None:
        super().__init__()
        if init not in ("random", "pretrained"):
            raise ValueError(f"init must be 'random' or 'pretrained', got {init!r}")
        model = RBFModel() if model is None else model
        if not isinstance(model, RBFModel):
            raise ValueError(f"model must be an RBFModel, got {type(model).__name__}")
        self.model = model
        self.kalman = kalman if kalman is not None else KalmanConfig()
        self.noise = noise if noise is not None else NoiseConfig()
        # A dict would fail with an AttributeError naming no argument: kalman at once (_p0
        # below), noise only in the first update.
        require_instance("kalman", self.kalman, KalmanConfig)
        require_instance("noise", self.noise, NoiseConfig)
        self.init = init
        D, N = model.num_dofs, model.num_basis
        ref = model.prior_weights
        self.register_buffer("weights", ref.detach().unsqueeze(0).clone())
        eye = torch.eye(N, dtype=torch.float64, device=ref.device)
        self.register_buffer("covariance", (self._p0() * eye).expand(1, D, N, N).clone())

    # ------------------------------------------------------------------------------------
    # Construction
    # ------------------------------------------------------------------------------------

    @classmethod
    def from_data(
        cls,
        x: Tensor | np.ndarray,
        u: Tensor | np.ndarray,
        x_next: Tensor | np.ndarray,
        cfg: RBFConfig | None = None,
        kalman: KalmanConfig | None = None,
        noise: NoiseConfig | None = None,
    ) -> RBFIdentifier:
        """An identifier on a model fitted with :meth:`RBFModel.from_data`."""
        cfg = cfg if cfg is not None else RBFConfig()
        return cls(RBFModel.from_data(x, u, x_next, cfg), kalman, cfg.init, noise)

    @classmethod
    def pretrained(
        cls,
        kalman: KalmanConfig | None = None,
        rbf: RBFConfig | None = None,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        noise: NoiseConfig | None = None,
    ) -> RBFIdentifier:
        """An identifier on the shipped model; ``rbf`` gives the init mode (its ``num_basis``
        must match the asset)."""
        if rbf is not None:
            require_instance("rbf", rbf, RBFConfig, "an")
        model = RBFModel.pretrained(None if rbf is None else rbf.num_basis, dtype, device)
        return cls(model, kalman, "pretrained" if rbf is None else rbf.init, noise)

    # ------------------------------------------------------------------------------------
    # Properties and settings
    # ------------------------------------------------------------------------------------

    @property
    def num_dofs(self) -> int:
        """``D``."""
        return self.model.num_dofs

    @property
    def num_basis(self) -> int:
        """``N``."""
        return self.model.num_basis

    @property
    def samples_innermost(self) -> bool:
        """Layout hint for sampling controllers (``MPPIConfig.samples_innermost``): True
        where :meth:`f_hat` has its samples-innermost path (the decoupled model)."""
        return self.model.samples_innermost

    @property
    def batch_size(self) -> int:
        """B of the per-episode state (1 before :meth:`reset`)."""
        return self.weights.shape[0]

    def _setting(self, name: str) -> float | None:
        value = getattr(self.kalman, name)
        return PRESETS[self.kalman.preset][name] if value is None else value

    def _p0(self) -> float:
        return float(self._setting("p0"))  # type: ignore[arg-type]

    def extra_repr(self) -> str:
        """Settings shown by ``repr``."""
        k = self.kalman
        return f"init={self.init!r}, preset={k.preset!r}, measurement={k.measurement!r}"

    def _apply(self, fn, recurse: bool = True):  # noqa: ANN001
        # .to()/.float()/.cuda() move P but keep it in float64 (the Kalman covariance may be
        # kept in float64 internally, docs/design.md); the weights follow the module dtype.
        cov = self.covariance
        out = super()._apply(fn, recurse)
        self.covariance = cov.to(device=self.weights.device, dtype=self._cov_dtype())
        return out

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:  # noqa: ANN001
        # torch loads a parent before its children: the model's buffers are checked here, so
        # that a state the model refuses leaves the weights and covariance as they were too.
        if isinstance(self.model, RBFModel):
            _check_before_load(self.model, state_dict, prefix + "model.")
        resize_to_saved(self, state_dict, prefix, ("weights", "covariance"))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ------------------------------------------------------------------------------------
    # Episodes
    # ------------------------------------------------------------------------------------

    def _cov_dtype(self) -> torch.dtype:
        return torch.float32 if self.weights.device.type == "mps" else torch.float64

    def _initial_covariance(self, batch_size: int) -> Tensor:
        D, N = self.num_dofs, self.num_basis
        eye = torch.eye(N, dtype=self._cov_dtype(), device=self.weights.device)
        return (self._p0() * eye).expand(batch_size, D, N, N).clone()

    @torch.no_grad()
    def reset(self, batch_size: int = 1, generator: torch.Generator | None = None) -> None:
        """Give each of ``batch_size`` episodes its own weights and ``P = p0·I``.

        With ``init='pretrained'`` every episode copies the model's prior weights; with
        ``init='random'`` it draws the paper's ``w0 ~ N(0, I)`` from ``generator``.
        """
        batch_size = whole_number("batch_size", batch_size)
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        require_generator("generator", generator)
        D, N = self.num_dofs, self.num_basis
        ref = self.model.prior_weights.to(self.weights.dtype)
        if self.init == "random":
            gdev = generator.device if generator is not None else ref.device
            w = torch.randn((batch_size, D, N), generator=generator, dtype=ref.dtype,
                            device=gdev).to(ref.device)
        else:
            w = ref.unsqueeze(0).expand(batch_size, D, N).clone()
        self.weights = w
        self.covariance = self._initial_covariance(batch_size)

    # ------------------------------------------------------------------------------------
    # Prediction with the episodes' weights (differentiable)
    # ------------------------------------------------------------------------------------

    def _episode_weights(self, shape: torch.Size) -> Tensor:
        """Weights viewed to broadcast against ``(B, ..., D, N)`` for inputs of ``shape``."""
        w = self.weights  # (Bw, D, N)
        Bw, D, N = w.shape
        if len(shape) == 0 or shape[-1] != D:
            raise ValueError(f"x and u must have shape (..., {D}), got {tuple(shape)}")
        if len(shape) == 1:
            if Bw != 1:
                raise ValueError(
                    f"x of shape {tuple(shape)} has no batch dim but {Bw} episodes are reset; "
                    f"pass (B, ..., {D})"
                )
            return w[0]
        if Bw != 1 and shape[0] != Bw:
            raise ValueError(
                f"x and u must have leading dim B={Bw} (episodes after reset), got shape "
                f"{tuple(shape)}"
            )
        return w.view(Bw, *([1] * (len(shape) - 2)), D, N)

    def f_hat(self, x: Tensor, u: Tensor) -> Tensor:
        """The paper's ``f_hat(x, u) = phi(x, u)^T w`` with each episode's weights [deg/rad].

        Args:
            x: ``(B, D)``, ``(B, M, D)`` or ``(B, M, ..., D)`` tip angles [deg].
            u: motor increments [rad], broadcastable with ``x``.

        Returns:
            f_hat with the broadcast shape of ``x`` and ``u``.
        """
        shape = torch.broadcast_shapes(x.shape, u.shape)
        return self.model.f_hat(x, u, self._episode_weights(shape))

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        """Predicted next state ``x + f_hat(x, u) · u`` (the dynamics protocol).

        Args:
            x: ``(B, D)``, ``(B, M, D)`` or ``(B, M, ..., D)`` tip angles [deg]; each episode's
                weights broadcast over the middle dims (a single set over everything).
            u: motor increments [rad], broadcastable with ``x``.

        Returns:
            ``x_next`` with the broadcast shape of ``x`` and ``u`` [deg].
        """
        if not (isinstance(x, Tensor) and isinstance(u, Tensor)):  # one test on the hot path
            require_tensor("x", x)
            require_tensor("u", u)
        return torch.addcmul(x, self.f_hat(x, u), u)

    def predict_next(self, x: Tensor, u: Tensor) -> Tensor:
        """Same as :meth:`forward`."""
        return self(x, u)

    # ------------------------------------------------------------------------------------
    # Kalman weight update (docs/method.md §4)
    # ------------------------------------------------------------------------------------

    @torch.no_grad()
    def update(self, x: Tensor, u: Tensor, x_next: Tensor) -> KalmanStep:
        """One Kalman step of every episode's weights from the transition ``x -u-> x_next``.

        Random-walk predict ``P <- P + Q'``, then the measurement of
        ``KalmanConfig.measurement``: ``increment`` (default) ``z = x_next - x``, ``H = u·phi``;
        ``ratio`` (paper) ``z = (x_next - x)/u``, ``H = phi``. The measurement update is skipped
        (the predict kept) for a non-finite ``x``/``u``/``x_next`` or ``|u| < u_eps``.

        Args:
            x: ``(B, D)`` measured tip angles [deg] (B = batch of the last :meth:`reset`).
            u: ``(B, D)`` applied motor increments [rad].
            x_next: ``(B, D)`` measured next tip angles [deg] (NaN allowed: missing).

        Returns:
            :class:`~i2ris_torch.types.KalmanStep` with ``(B, D)`` diagnostics; its
            ``prediction_error`` is ``x_next - x_hat`` with the weights before the update.
        """
        B, D = self.weights.shape[:2]
        for name, t in (("x", x), ("u", u), ("x_next", x_next)):
            require_tensor(name, t)
            if t.shape != (B, D):
                raise ValueError(
                    f"{name} must have shape ({B}, {D}) (batch of the last reset), "
                    f"got {tuple(t.shape)}"
                )
        k = self.kalman
        dt = self.weights.dtype
        cdt = self.covariance.dtype  # the whole step runs in the covariance's float64
        x, u, x_next = x.to(dt), u.to(dt), x_next.to(dt)
        # A NaN/inf in any input propagates into the sum; |t| < inf is isfinite in two kernels.
        finite = (x + u + x_next).abs() < math.inf
        mask = finite & (u.abs() >= k.u_eps)
        phi = self.model.features(torch.where(finite, x, 0.0),
                                  torch.where(finite, u, 0.0)).to(cdt)
        x, u, x_next = x.to(cdt), u.to(cdt), x_next.to(cdt)
        x0, u0, xn0 = (torch.where(finite, t, 0.0) for t in (x, u, x_next))
        w = self.weights.to(cdt)
        x_hat = torch.addcmul(x, (phi * w).sum(-1), u)  # NaN where an input is missing
        dx = xn0 - x0

        # R in the units of the measurement form (docs/method.md §4); see KalmanConfig.
        r_form: Tensor | float
        if k.measurement_noise is not None:
            r_form = k.measurement_noise
            inc_units = k.measurement == "increment"
        elif k.preset == "paper":
            r_form = float(PRESETS["paper"]["measurement_noise"])  # type: ignore[arg-type]
            inc_units = False
        else:
            mev = self.model.model_error_var if k.model_error_var is None else k.model_error_var
            r_form = increment_variance(x0, xn0, self.noise, mev)  # deg^2
            inc_units = True
        u_safe = torch.where(mask, u0, 1.0)
        if k.measurement == "increment":
            H = u0.unsqueeze(-1) * phi
            z = dx
            R = r_form if inc_units else r_form * (u_safe * u_safe)
        else:
            H = phi
            z = dx / u_safe
            R = r_form / (u_safe * u_safe) if inc_units else r_form

        q = float(self._setting("process_noise"))  # type: ignore[arg-type]
        w_new, P_new, info = kalman_update(w, self.covariance, H, z, R, q, mask,
                                           store_dtype=self.weights.dtype)
        self.weights.copy_(w_new)
        self.covariance.copy_(P_new)
        return KalmanStep(
            innovation=info.innovation.to(dt),
            innovation_variance=info.innovation_variance.to(dt),
            gain_norm=info.gain_norm.to(dt),
            skipped=info.skipped,
            prediction_error=(x_next - x_hat).to(dt),
        )
