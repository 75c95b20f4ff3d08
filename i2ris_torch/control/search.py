"""Adaptive search of the MPPI step (``docs/method.md`` §5): the feed-forward sequence through
the model's inverse, AR(1) smooth sampling noise and the adapted sampling std.

Key symbols: ``B`` episodes, ``M`` samples, ``H`` horizon, ``D`` DoFs.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from ..config import ControlLimits

__all__ = ["feedforward_controls", "ar1_noise", "adapt_sigma"]

# Central-difference step of the feed-forward inversion [rad]: the identifier's slope changes
# over ~0.1 rad, and a 1e-3 rad step keeps the float32 rounding of x (~1e-6 deg) far below
# the difference (~2e-2 deg at 20 deg/rad).
_FD_STEP = 1e-3
# Slopes below this [deg/rad] are treated as zero by the feed-forward Newton step.
_MIN_SLOPE = 1e-6


def ar1_noise(eps: Tensor, beta: float) -> Tensor:
    """AR(1) noise along the horizon: ``e_0 = n_0``, ``e_k = beta e_{k-1} + sqrt(1-beta^2) n_k``.

    Every ``e_k`` keeps unit variance (``e_0`` starts stationary) and the lag-l correlation is
    ``beta^l``: smooth (coloured) samples at the same per-step exploration
    (``docs/method.md`` §5; §11 item 13). ``beta = 0`` returns ``eps`` itself.

    Args:
        eps: ``(..., H, D)`` standard normal noise.
        beta: lag-1 correlation in ``[0, 1)``.

    Returns:
        ``(..., H, D)`` correlated standard normal noise.
    """
    if beta == 0.0:
        return eps
    scale = math.sqrt(1.0 - beta * beta)
    out = [eps[..., 0, :]]
    for k in range(1, eps.shape[-2]):
        out.append(beta * out[-1] + scale * eps[..., k, :])
    return torch.stack(out, dim=-2)


def feedforward_controls(
    dynamics: Callable[[Tensor, Tensor], Tensor],
    x: Tensor,
    targets: Tensor,
    U: Tensor,
    theta: Tensor | None,
    limits: ControlLimits,
    iterations: int,
) -> Tensor:
    """Controls that make the model's rollout hit the previewed targets, inside the limits.

    Step by step along the horizon, per DoF, ``iterations`` Newton steps on the scalar
    equation ``dynamics(x_k, u) = r_{k+1}`` in ``u``, starting from the warm start ``U_k``;
    the slope is a central finite difference through ``dynamics`` (any model of the protocol;
    the DoFs are decoupled, ``docs/method.md`` §1, so perturbing every DoF at once gives
    every DoF's own slope). Each Newton iterate is clipped to the increment limit and, with
    ``theta``, to the motor range left at that step. ``x_{k+1}`` is the model's state under
    the final ``u_k``, so a clipped step is caught up later. The three evaluations of one
    Newton step are one ``dynamics`` call on ``(B, 3, D)``. Where the model is not finite (or
    flat) around an iterate, it stays where it was: the result is finite whenever ``U`` is.

    Args:
        dynamics: ``dynamics(x, u) -> x_next`` for ``(B, M, D)`` inputs.
        x: ``(B, D)`` current state.
        targets: ``(B, H, D)`` desired ``x_1 .. x_H``.
        U: ``(B, H, D)`` warm start (Newton's starting point).
        theta: ``(B, D)`` motor angles or ``None``.
        limits: actuator limits.
        iterations: Newton steps per horizon step.

    Returns:
        ``(B, H, D)`` feasible increments.
    """
    h = _FD_STEP
    a = limits.max_increment
    lo_u = torch.full_like(x, -a)
    hi_u = torch.full_like(x, a)
    angle = None if theta is None else theta.to(x.dtype)
    xk = x
    out = []
    for k in range(U.shape[1]):
        lo, hi = lo_u, hi_u
        if angle is not None:
            lo = torch.maximum(lo, limits.motor_min - angle)
            hi = torch.minimum(hi, limits.motor_max - angle)
        u = torch.minimum(torch.maximum(U[:, k], lo), hi)
        r = targets[:, k]
        x3 = xk.unsqueeze(1).expand(-1, 3, -1)  # (B, 3, D)
        for _ in range(iterations):
            u3 = torch.stack([u - h, u, u + h], dim=1)  # (B, 3, D)
            f3 = dynamics(x3, u3)
            slope = (f3[:, 2] - f3[:, 0]) / (2.0 * h)
            # A flat model (|slope| ~ 0) gives no usable Newton step: keep u there; so does a
            # model that is not finite around u (a fit that refuses to extrapolate): its NaN
            # would reach the samples, and a zero weight times NaN is NaN in the mean.
            flat = slope.abs() < _MIN_SLOPE
            step = (f3[:, 1] - r) / torch.where(flat, torch.ones_like(slope), slope)
            u = torch.where(flat | ~torch.isfinite(step), u, u - step)
            u = torch.minimum(torch.maximum(u, lo), hi)
        xk = dynamics(xk.unsqueeze(1), u.unsqueeze(1))[:, 0]
        if angle is not None:
            angle = angle + u
        out.append(u)
    return torch.stack(out, dim=1)


def adapt_sigma(sigma: Tensor, samples: Tensor, weights: Tensor, centre: Tensor,
                 valid: Tensor, alpha: float, lo: float, hi: float) -> Tensor:
    """Smoothed weighted std of the samples about ``centre`` (``docs/method.md`` §5).

    ``s = sqrt(sum_i rho_i mean_k (u_ik - c_k)^2)`` per ``(B, D)``, then
    ``clip((1 - alpha) sigma + alpha s, lo, hi)``; a column without a finite cost keeps its
    sigma. Shapes: ``sigma (B, D)``, ``samples (B, M, H, D)``, ``weights (B, M, D)``,
    ``centre (B, H, D)``, ``valid (B, D)``.
    """
    dev2 = (samples - centre[:, None]).square().mean(dim=2)  # (B, M, D)
    s = (weights * dev2).sum(dim=1).sqrt()  # (B, D)
    new = ((1.0 - alpha) * sigma + alpha * s).clamp(lo, hi)
    return torch.where(valid, new, sigma)
