"""Tip-angle state estimate (``docs/method.md`` §7): a per-DoF scalar Kalman filter on the
persistent part of the tip angle, predicting with any dynamics module (typically the RBF
identifier).

Model, per episode and DoF::

    x[k+1] = x[k] + f(x[k], u[k]) u[k] + model error      (process noise q_k)
    z[k]   = x[k] + v[k],  v ~ N(0, r_k),  r_k = c |x| + r_cam   (the plant's noise law)

The process noise is ``q_min`` plus the model-error variance estimated online: a running
mean (decay ``a``) of the squared innovation minus its expected part ``r_k + P_pred``,
floored at zero. Missing (NaN) measurements run the predict step only.

Imports no model: any module satisfying the dynamics protocol works.
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import Tensor, nn

from ..config import EstimatorConfig, NoiseConfig
from ..noise import measurement_variance
from ..types import Dynamics, require_tensor, resize_to_saved

__all__ = ["TipAngleEstimator"]


class TipAngleEstimator(nn.Module):
    """Batched scalar Kalman filter per DoF on the tip angle.

    Buffers: ``x`` (B, D) estimate [deg], ``P`` (B, D) its variance [deg^2],
    ``innovation_ms`` (B, D) running mean of squared innovations [deg^2],
    ``process_noise`` (B, D) the last process-noise variance used [deg^2]; all (0, D) until
    :meth:`reset`.

    Args:
        dynamics: ``dynamics(x, u) -> x_next`` for ``(B, D)`` inputs.
        cfg: :class:`~i2ris_torch.config.EstimatorConfig`.
        noise: the plant's noise model (measurement variance ``c·|x| + r``).
    """

    x: Tensor
    P: Tensor
    innovation_ms: Tensor
    process_noise: Tensor
    _EPISODE_BUFFERS: ClassVar[tuple[str, ...]] = ("x", "P", "innovation_ms", "process_noise")

    def __init__(self, dynamics: Dynamics, cfg: EstimatorConfig | None = None,
                 noise: NoiseConfig | None = None) -> None:
        super().__init__()
        if not callable(dynamics):  # None failed only at the first step()
            raise TypeError(f"dynamics must be a callable dynamics(x, u) (an nn.Module), got "
                            f"{type(dynamics).__name__}")
        self.dynamics = dynamics
        self.cfg = cfg or EstimatorConfig()
        self.noise = noise or NoiseConfig()
        # No episode until reset: (0, D) buffers, which step() reports instead of running on.
        for name in self._EPISODE_BUFFERS:
            self.register_buffer(name, torch.zeros(0, 2))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:  # noqa: ANN001
        resize_to_saved(self, state_dict, prefix, self._EPISODE_BUFFERS)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def measurement_variance(self, x: Tensor) -> Tensor:
        """Noise law at ``|x|`` plus the camera noise, ``(B, D)`` [deg^2]."""
        return measurement_variance(x, self.noise)

    @torch.no_grad()
    def reset(self, z0: Tensor) -> Tensor:
        """Start from a first measurement ``z0 (B, D)``; returns the estimate."""
        require_tensor("z0", z0)
        if z0.ndim != 2:
            raise ValueError(f"z0 must have shape (B, D), got {tuple(z0.shape)}")
        if not torch.isfinite(z0).all():
            raise ValueError("z0 must be finite to start the estimate")
        self.x = z0.clone()
        self.P = self.measurement_variance(z0).clamp_min(1e-12)
        self.innovation_ms = torch.zeros_like(z0)
        self.process_noise = torch.full_like(z0, self.cfg.process_noise_min)
        return self.x

    @torch.no_grad()
    def step(self, u: Tensor, z: Tensor) -> Tensor:
        """Predict with the dynamics under increment ``u (B, D)``, correct with ``z (B, D)``.

        NaN entries of ``z`` (dropped measurements) skip the correction for that entry, and
        so do non-finite ones and those whose squared innovation overflows.

        Returns:
            ``(B, D)`` the new estimate (also stored in ``self.x``).
        """
        require_tensor("u", u)
        require_tensor("z", z)
        if self.x.shape[0] == 0:
            raise ValueError("call reset(z0) before step(u, z)")
        if u.shape != self.x.shape or z.shape != self.x.shape:
            raise ValueError(
                f"u and z must have shape {tuple(self.x.shape)}, got {tuple(u.shape)} and "
                f"{tuple(z.shape)}"
            )
        cfg = self.cfg
        x_pred = self.dynamics(self.x, u)  # (B, D)
        pred_ok = torch.isfinite(x_pred)
        ok = torch.isfinite(z) & pred_ok
        x_pred = torch.where(pred_ok, x_pred, self.x)
        r = self.measurement_variance(x_pred)
        p_base = self.P + cfg.process_noise_min
        innov = torch.where(ok, z - x_pred, 0.0)
        # A finite but absurd measurement (a corrupt frame, 1e20) overflows the squared
        # innovation, and the estimate was NaN from then on: it counts as missing.
        square = innov.square()
        ok = ok & torch.isfinite(square)
        innov = torch.where(ok, innov, 0.0)
        # Model-error variance: what the innovations carry beyond their expected part.
        a = cfg.innovation_decay
        ms_new = a * self.innovation_ms + (1.0 - a) * torch.where(ok, square, 0.0)
        ms = torch.where(ok, ms_new, self.innovation_ms)
        q_model = (ms - (r + p_base)).clamp_min(0.0)
        q = cfg.process_noise_min + q_model
        # The scalar case (N = 1, H = 1) of kalman_update in closed form: a dozen eager ops
        # instead of the batched matrix step's ~40 (this runs once per closed-loop step).
        # Joseph form (1 - K)^2 P + K^2 r; K = 0 where the measurement is missing.
        p_pred = self.P + q
        gain = torch.where(ok, p_pred / (p_pred + r), 0.0)
        self.x = torch.addcmul(x_pred, gain, innov)
        keep = 1.0 - gain
        self.P = torch.addcmul(keep * keep * p_pred, gain * gain, r).clamp_min(1e-12)
        self.innovation_ms = ms
        self.process_noise = q
        return self.x
