"""The one noise model of the simulated robot (``docs/method.md`` §2), used by the plant, the
identifier's Kalman measurement variance (§4) and the tip-angle estimator (§7).

Per DoF, with the noise-free model output ``x_model`` [deg]:

- process noise ``W_k ~ N(0, Q_k)``, ``Q_k = c·|x_model|`` (a variance, deg²; the paper's law);
- camera noise ``V_k ~ N(0, r)`` on every measurement ``z_k = x_k + V_k``;
- noise floor of an episode ``sqrt(mean_k Q_k)``: no controller can track the true tip angle
  better than the noise injected into it, so every RMSE is also reported as a ratio to it.

The law is written once here; ``c`` and ``r`` come from :class:`~i2ris_torch.config.NoiseConfig`.
"""

from __future__ import annotations

import math

from torch import Tensor

from .config import NoiseConfig
from .types import require_tensor

__all__ = [
    "NoiseConfig",
    "process_variance",
    "measurement_variance",
    "increment_variance",
    "noise_floor",
]


def process_variance(x_model: Tensor, noise: NoiseConfig) -> Tensor:
    """``Q_k = c·|x_model|`` [deg²], any shape."""
    return noise.process_coeff * x_model.abs()


def measurement_variance(x: Tensor, noise: NoiseConfig) -> Tensor:
    """Variance of a measurement around the persistent tip angle ``x``: ``c·|x| + r`` [deg²].

    The process noise of the output-form plant is white, so for an estimate of the persistent
    part of the tip angle it adds to the camera noise (``docs/method.md`` §7).
    """
    return noise.process_coeff * x.abs() + noise.camera_var


def increment_variance(x: Tensor, x_next: Tensor, noise: NoiseConfig,
                       model_error_var: Tensor | float = 0.0) -> Tensor:
    """Variance of a measured increment ``z_{k+1} - z_k`` [deg²] (``docs/method.md`` §4).

    Both samples carry independent ``W + V``, so ``Var = c(|x_k| + |x_{k+1}|) + 2r``, plus what
    the identifier's basis cannot represent (``model_error_var``). ``x`` and ``x_next`` are
    the measured angles, standing in for the unknown ``x_model``.
    """
    return (x.abs() + x_next.abs()) * noise.process_coeff + (
        model_error_var + 2.0 * noise.camera_var
    )


def noise_floor(noise_variance: Tensor, dim: int = -2) -> Tensor:
    """``sqrt(mean_k Q_k)`` over the step dimension: ``(B, S, D) -> (B, D)`` [deg].

    Called once per finished run, not per step, so the sign check may read the device.

    Raises:
        TypeError: ``noise_variance`` is not a tensor.
        ValueError: a variance is negative or NaN (its square root would be a silent NaN).
    """
    require_tensor("noise_variance", noise_variance)
    if bool((noise_variance < 0).any()) or bool(noise_variance.isnan().any()):
        low = float(noise_variance.nan_to_num(nan=math.inf).min())
        raise ValueError("noise_variance must be >= 0 (variances), got "
                         + ("NaN" if low >= 0 else f"a minimum of {low:.3g}"))
    return noise_variance.mean(dim=dim).sqrt()
