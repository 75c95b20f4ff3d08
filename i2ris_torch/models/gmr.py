"""Gaussian mixture regression as an ``nn.Module`` (docs/method.md §2).

A Gaussian mixture over the joint standardised vector ``s = [(in - mu_in)/sd_in,
(out - mu_out)/sd_out]`` with ``K`` full-covariance components. Splitting each component into
the input block ``i`` and the output block ``o``:

    h_k(s_i)   ∝ pi_k N(s_i; mu_k^i, S_k^ii)                 (responsibilities, log domain)
    m_k(s_i)   = mu_k^o + S_k^oi (S_k^ii)^-1 (s_i - mu_k^i)   (conditional means)
    C_k        = S_k^oo - S_k^oi (S_k^ii)^-1 S_k^io           (conditional covariances)
    E[s_o|s_i] = sum_k h_k m_k
    Cov[s_o|s_i] = sum_k h_k (C_k + (m_k - E)(m_k - E)^T)

and the moments are mapped back to the output units. Shapes: ``K`` components, ``d_in``
inputs, ``d_out`` outputs, ``d = d_in + d_out``; any leading batch shape ``...``.

The mixture (weights, means, covariances) and the standardisation statistics are persistent
buffers (the ``state_dict``); everything ``forward`` needs (input precisions, log normalisers,
regression matrices, conditional covariances) is derived from them in float64 and kept as
non-persistent buffers, recomputed after ``load_state_dict`` and after ``.to()``/``.double()``
so that the two can never disagree.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..types import real_number, whole_number
from ._checks import sklearn_seed

__all__ = ["GaussianMixtureRegression"]


def _refresh_after_load(module: GaussianMixtureRegression, _incompatible: Any) -> None:
    """``load_state_dict`` post hook (module level so that the module stays picklable)."""
    module._refresh()


def _as_2d(name: str, value: Any) -> np.ndarray:
    arr = value.detach().cpu().numpy() if isinstance(value, Tensor) else np.asarray(value)
    arr = arr.astype(np.float64)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2 or arr.shape[0] < 2:
        raise ValueError(f"{name} must have shape (n, d) with n >= 2, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite")
    return arr


class GaussianMixtureRegression(nn.Module):
    """GMR ``E[out | in]`` and ``Var[out | in]`` of a full-covariance Gaussian mixture.

    Args:
        weights: ``(K,)`` mixture weights (positive; renormalised to sum 1).
        means: ``(K, d)`` component means in standardised units.
        covariances: ``(K, d, d)`` symmetric positive-definite covariances (standardised).
        input_dim: ``d_in``; the first ``d_in`` coordinates are the inputs.
        data_mean: ``(d,)`` standardisation mean (default zeros: mixture in data units).
        data_std: ``(d,)`` standardisation scale (default ones).

    Buffers keep the dtype of ``means`` (or the default dtype for non-tensors).
    """

    weights: Tensor
    means: Tensor
    covariances: Tensor
    data_mean: Tensor
    data_std: Tensor

    def __init__(
        self,
        weights: Tensor | np.ndarray,
        means: Tensor | np.ndarray,
        covariances: Tensor | np.ndarray,
        input_dim: int,
        data_mean: Tensor | np.ndarray | None = None,
        data_std: Tensor | np.ndarray | None = None,
    ) -> None:
        super().__init__()
        if isinstance(means, Tensor) and not means.dtype.is_floating_point:
            # The buffers take the dtype of ``means``: integer buffers would truncate the
            # derived precisions and regression matrices to whole numbers.
            raise TypeError(f"means must be a floating-point tensor, got {means.dtype}")
        dtype = means.dtype if isinstance(means, Tensor) else torch.get_default_dtype()
        device = means.device if isinstance(means, Tensor) else None
        opts: dict[str, Any] = {"dtype": dtype, "device": device}
        w = torch.as_tensor(weights, **opts)
        mu = torch.as_tensor(means, **opts)
        cov = torch.as_tensor(covariances, **opts)
        if mu.ndim != 2:
            raise ValueError(f"means must have shape (K, d), got {tuple(mu.shape)}")
        k, d = mu.shape
        if w.shape != (k,):
            raise ValueError(f"weights must have shape ({k},), got {tuple(w.shape)}")
        if cov.shape != (k, d, d):
            raise ValueError(f"covariances must have shape ({k}, {d}, {d}), got {tuple(cov.shape)}")
        input_dim = whole_number("input_dim", input_dim)
        if not 1 <= input_dim < d:
            raise ValueError(f"input_dim must be an integer in [1, {d - 1}], got {input_dim!r}")
        m0 = torch.zeros(d, **opts) if data_mean is None else torch.as_tensor(data_mean, **opts)
        s0 = torch.ones(d, **opts) if data_std is None else torch.as_tensor(data_std, **opts)
        if m0.shape != (d,) or s0.shape != (d,):
            raise ValueError(
                f"data_mean and data_std must have shape ({d},), got "
                f"{tuple(m0.shape)} and {tuple(s0.shape)}"
            )
        self.input_dim = input_dim
        self.register_buffer("weights", w.clone())
        self.register_buffer("means", mu.clone())
        self.register_buffer("covariances", cov.clone())
        self.register_buffer("data_mean", m0.clone())
        self.register_buffer("data_std", s0.clone())
        for name in ("_precision_in", "_log_norm", "_regression", "_cond_cov"):
            self.register_buffer(name, torch.empty(0, **opts), persistent=False)
        self._refresh()
        self.register_load_state_dict_post_hook(_refresh_after_load)

    # ---------------------------------------------------------------- structure and buffers
    @property
    def num_components(self) -> int:
        """``K``."""
        return int(self.means.shape[0])

    @property
    def output_dim(self) -> int:
        """``d_out``."""
        return int(self.means.shape[1]) - self.input_dim

    def get_extra_state(self) -> dict[str, int]:
        """The input dimension, saved with the ``state_dict``."""
        return {"input_dim": self.input_dim}

    def set_extra_state(self, state: Mapping[str, Any]) -> None:
        """Restore the input dimension from a ``state_dict``."""
        input_dim = state.get("input_dim") if isinstance(state, Mapping) else None
        if input_dim != self.input_dim:
            raise ValueError(
                f"state_dict has input_dim {input_dim!r}, this module has {self.input_dim}"
            )

    @classmethod
    def from_state_dict(cls, state: Mapping[str, Any]) -> GaussianMixtureRegression:
        """Build a module of the right shape from a ``state_dict`` (as saved by this class).

        Raises:
            ValueError: a key is missing, or a buffer is not a finite floating tensor (a NaN
                ``data_mean`` would otherwise load and make every output NaN).
        """
        for name in ("weights", "means", "covariances", "data_mean", "data_std"):
            t = state.get(name) if isinstance(state, Mapping) else None
            if isinstance(t, Tensor) and not t.is_floating_point():
                raise ValueError(f"GMR buffer {name!r} must be a floating tensor, got {t.dtype}")
            if isinstance(t, Tensor) and not torch.isfinite(t).all():
                raise ValueError(f"GMR buffer {name!r} must be finite, got non-finite values "
                                 f"(shape {tuple(t.shape)})")
        try:
            extra = state["_extra_state"]
            module = cls(
                state["weights"], state["means"], state["covariances"], int(extra["input_dim"]),
                state["data_mean"], state["data_std"],
            )
        except (KeyError, TypeError) as err:
            raise ValueError(f"not a GaussianMixtureRegression state_dict: missing {err}") from None
        module.load_state_dict(state)
        return module

    def _apply(self, fn: Any, recurse: bool = True) -> GaussianMixtureRegression:
        # .to()/.double()/.cuda(): move the primary buffers, then derive the rest again in
        # float64 so that a float32 -> float64 move does not keep float32-rounded derivatives.
        super()._apply(fn, recurse)
        self._refresh()
        return self

    @torch.no_grad()
    def _refresh(self) -> None:
        """Recompute the derived buffers from the mixture (float64, then the buffer dtype)."""
        dtype, device = self.means.dtype, self.means.device
        wd = torch.float64 if dtype.is_floating_point else dtype
        w = self.weights.to(wd)
        mu = self.means.to(wd)
        cov = self.covariances.to(wd)
        std = self.data_std.to(wd)
        if not (torch.isfinite(w).all() and torch.isfinite(mu).all() and torch.isfinite(cov).all()):
            raise ValueError("GMR weights, means and covariances must be finite")
        if not (w > 0).all():
            raise ValueError("GMR weights must be positive")
        if not (std > 0).all() or not torch.isfinite(std).all():
            raise ValueError("GMR data_std must be positive and finite")
        if not torch.isfinite(self.data_mean).all():
            raise ValueError("GMR data_mean must be finite")
        di = self.input_dim
        cov = 0.5 * (cov + cov.transpose(-1, -2))
        s_ii, s_io = cov[:, :di, :di], cov[:, :di, di:]
        s_oi, s_oo = cov[:, di:, :di], cov[:, di:, di:]
        chol, info = torch.linalg.cholesky_ex(s_ii)
        if (info != 0).any():
            raise ValueError("GMR input covariance blocks must be positive definite")
        precision = torch.cholesky_inverse(chol)  # (K, d_in, d_in)
        logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)  # (K,)
        log_w = torch.log(w / w.sum())
        log_norm = log_w - 0.5 * logdet - 0.5 * di * math.log(2.0 * math.pi)  # (K,)
        regression = s_oi @ precision  # (K, d_out, d_in)
        cond_cov = s_oo - regression @ s_io  # (K, d_out, d_out)
        cond_cov = 0.5 * (cond_cov + cond_cov.transpose(-1, -2))
        # With S_ii positive definite the whole covariance is positive semi-definite exactly
        # when its Schur complement C_k is; a negative eigenvalue would come out of predict as
        # a negative variance. The tolerance admits rounding of a singular (PSD) component,
        # in the stored dtype: a float32 mixture (or .float() of a float64 one) carries
        # ~1e-7 relative rounding into C_k.
        lowest = torch.linalg.eigvalsh(cond_cov).amin(-1)  # (K,)
        scale = torch.diagonal(cov, dim1=-2, dim2=-1).abs().amax(-1)  # (K,)
        tol = max(1e-9, 1e3 * torch.finfo(dtype).eps) if dtype.is_floating_point else 1e-9
        bad = torch.nonzero(lowest < -tol * scale).flatten().tolist()
        if bad:
            raise ValueError(
                f"GMR covariances must be positive semi-definite, got component {bad[0]} with "
                f"a conditional output variance of {float(lowest[bad[0]]):.3g}"
            )
        self._precision_in = precision.to(dtype=dtype, device=device)
        self._log_norm = log_norm.to(dtype=dtype, device=device)
        self._regression = regression.to(dtype=dtype, device=device)
        self._cond_cov = cond_cov.to(dtype=dtype, device=device)

    # ---------------------------------------------------------------- fitting
    @classmethod
    def fit(
        cls,
        inputs: Tensor | np.ndarray,
        outputs: Tensor | np.ndarray,
        num_components: int = 15,
        seed: int = 0,
        dtype: torch.dtype = torch.float64,
        **gmm_kwargs: Any,
    ) -> GaussianMixtureRegression:
        """Fit by EM (scikit-learn ``GaussianMixture``, full covariances) on standardised data.

        Args:
            inputs: ``(n, d_in)`` (or ``(n,)``).
            outputs: ``(n, d_out)`` (or ``(n,)``).
            num_components: ``K``.
            seed: ``random_state`` of the EM initialisation.
            dtype: dtype of the returned module's buffers.
            **gmm_kwargs: passed to ``GaussianMixture`` (``reg_covar``, ``max_iter``, ``n_init``,
                ``tol``, ``init_params``, ...).
        """
        from sklearn.mixture import GaussianMixture

        x_in = _as_2d("inputs", inputs)
        x_out = _as_2d("outputs", outputs)
        if x_in.shape[0] != x_out.shape[0]:
            raise ValueError(
                f"inputs and outputs must have the same number of rows, got "
                f"{x_in.shape} and {x_out.shape}"
            )
        num_components = whole_number("num_components", num_components)
        if not 1 <= num_components <= x_in.shape[0]:
            raise ValueError(
                f"num_components must be in [1, {x_in.shape[0]}], got {num_components!r}"
            )
        # scikit-learn's own errors name its parameters (random_state), not these arguments.
        seed = sklearn_seed("seed", seed)
        reg_covar = gmm_kwargs.get("reg_covar", 0.0)
        if not 0.0 <= real_number("reg_covar", reg_covar) < math.inf:
            raise ValueError(f"reg_covar must be a finite number >= 0, got {reg_covar!r}")
        data = np.concatenate([x_in, x_out], axis=1)
        mean = data.mean(axis=0)
        std = data.std(axis=0)
        if not (std > 0).all():
            raise ValueError("inputs and outputs must not be constant (zero std)")
        gmm = GaussianMixture(
            n_components=num_components, covariance_type="full", random_state=seed, **gmm_kwargs
        )
        gmm.fit((data - mean) / std)
        order = np.argsort(gmm.means_[:, 0], kind="stable")  # sort by input: stable layout
        return cls(
            torch.as_tensor(gmm.weights_[order], dtype=dtype),
            torch.as_tensor(gmm.means_[order], dtype=dtype),
            torch.as_tensor(gmm.covariances_[order], dtype=dtype),
            x_in.shape[1],
            torch.as_tensor(mean, dtype=dtype),
            torch.as_tensor(std, dtype=dtype),
        )

    # ---------------------------------------------------------------- regression
    def _check_input(self, inputs: Tensor) -> None:
        if not isinstance(inputs, Tensor) or not inputs.dtype.is_floating_point:
            raise ValueError("inputs must be a floating-point tensor")
        if inputs.ndim < 1 or inputs.shape[-1] != self.input_dim:
            raise ValueError(
                f"inputs must have shape (..., {self.input_dim}), got {tuple(inputs.shape)}"
            )
        if inputs.device != self.means.device:
            raise ValueError(
                f"inputs are on {inputs.device} but the GMR buffers are on {self.means.device}"
            )

    def _moments(self, inputs: Tensor, want_var: bool) -> tuple[Tensor, Tensor | None, Tensor]:
        """Standardised conditional mean ``(..., d_out)``, covariance ``(..., d_out, d_out)``
        (or ``None``) and responsibilities ``(..., K)``, computed in ``inputs.dtype``."""
        dt = inputs.dtype
        di = self.input_dim
        std = self.data_std.to(dt)
        mean = self.data_mean.to(dt)
        mu = self.means.to(dt)
        s_in = (inputs - mean[:di]) / std[:di]  # (..., d_in)
        diff = s_in.unsqueeze(-2) - mu[:, :di]  # (..., K, d_in)
        precision = self._precision_in.to(dt)
        regression = self._regression.to(dt)
        if di == 1:
            # One input (the plant's GMRs): the quadratic form and the regression are products;
            # an eager einsum costs ~50 µs per call at B = 1, the closed loop's plant step
            # makes four per step.
            d = diff.squeeze(-1)  # (..., K)
            maha = d * d * precision[:, 0, 0]
            reg = diff * regression[:, :, 0]  # (..., K, d_out)
        else:
            maha = torch.einsum("...ki,kij,...kj->...k", diff, precision, diff)  # (..., K)
            reg = torch.einsum("koi,...ki->...ko", regression, diff)
        log_r = self._log_norm.to(dt) - 0.5 * maha  # (..., K)
        resp = torch.softmax(log_r, dim=-1)  # log-domain normalisation (logsumexp inside)
        cond = mu[:, di:] + reg
        m = (resp.unsqueeze(-1) * cond).sum(-2)  # (..., d_out)
        if not want_var:
            return m, None, resp
        dev = cond - m.unsqueeze(-2)  # (..., K, d_out)
        spread = self._cond_cov.to(dt) + dev.unsqueeze(-1) * dev.unsqueeze(-2)  # (..., K, o, o)
        cov = (resp[..., None, None] * spread).sum(-3)  # (..., d_out, d_out)
        return m, cov, resp

    def forward(self, inputs: Tensor) -> Tensor:
        """Conditional mean ``E[out | in]``: ``(..., d_in) -> (..., d_out)`` (output units)."""
        self._check_input(inputs)
        m, _, _ = self._moments(inputs, want_var=False)
        di = self.input_dim
        return m * self.data_std[di:].to(inputs.dtype) + self.data_mean[di:].to(inputs.dtype)

    def predict(self, inputs: Tensor, full_covariance: bool = False) -> tuple[Tensor, Tensor]:
        """Conditional mean and variance.

        Args:
            inputs: ``(..., d_in)``.
            full_covariance: return ``(..., d_out, d_out)`` covariances instead of the
                ``(..., d_out)`` variances.

        Returns:
            ``(mean (..., d_out), var (..., d_out))`` in output units (squared for ``var``).
        """
        self._check_input(inputs)
        m, cov, _ = self._moments(inputs, want_var=True)
        assert cov is not None
        di = self.input_dim
        so = self.data_std[di:].to(inputs.dtype)
        mean = m * so + self.data_mean[di:].to(inputs.dtype)
        cov = cov * so.unsqueeze(-1) * so.unsqueeze(-2)
        if full_covariance:
            return mean, cov
        return mean, torch.diagonal(cov, dim1=-2, dim2=-1)

    def responsibilities(self, inputs: Tensor) -> Tensor:
        """``h_k`` of each component, ``(..., d_in) -> (..., K)`` (sums to 1)."""
        self._check_input(inputs)
        return self._moments(inputs, want_var=False)[2]

    def extra_repr(self) -> str:
        """Sizes shown by ``repr``."""
        return f"K={self.num_components}, d_in={self.input_dim}, d_out={self.output_dim}"
