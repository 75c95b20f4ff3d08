"""Controller base class shared by MPPI and the gradient MPC.

A controller owns its model (any module satisfying :class:`~i2ris_torch.types.Dynamics`),
its cost and its actuator limits; ``forward`` validates inputs at the public boundary and
then calls the subclass hook :meth:`Controller._solve`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import torch
from torch import Tensor, nn

from ..config import ControlLimits
from ..types import ControlResult

__all__ = ["Controller", "project_controls"]


def project_controls(U: Tensor, limits: ControlLimits, theta: Tensor | None = None) -> Tensor:
    """Project increments onto the actuator limits (SPEC §1).

    Every increment is clipped to ``±max_increment``; when ``theta`` is given the motor
    angle ``theta + cumsum(u)`` is also kept inside ``[motor_min, motor_max]`` by clipping the
    running angle step by step, exactly what the plant would do.

    Args:
        U: ``(B, ..., H, D)`` increments [rad].
        limits: the actuator limits.
        theta: ``(B, D)`` current motor angles [rad] or ``None``.

    Returns:
        ``(B, ..., H, D)`` feasible increments.
    """
    U = U.clamp(-limits.max_increment, limits.max_increment)
    if theta is None:
        return U
    # Broadcast theta (B, D) over any sample dims between B and H.
    view = (theta.shape[0],) + (1,) * (U.ndim - 3) + (theta.shape[-1],)
    angle = theta.to(U.dtype).reshape(view)
    out = []
    for k in range(U.shape[-2]):
        nxt = (angle + U[..., k, :]).clamp(limits.motor_min, limits.motor_max)
        out.append(nxt - angle)
        angle = nxt
    return torch.stack(out, dim=-2)


class Controller(nn.Module, ABC):
    """Base class: ``reset(batch_size)`` then ``forward(x, target, generator, theta)`` per step.

    Args:
        dynamics: module with ``dynamics(x, u) -> x_next`` for ``(..., D)`` inputs.
        cost: module with ``cost(states, controls, targets) -> (..., D)`` (or ``(...,)``).
        horizon: H.
        limits: actuator limits kept by every returned (and sampled) sequence.
    """

    def __init__(
        self, dynamics: nn.Module, cost: nn.Module, horizon: int, limits: ControlLimits
    ) -> None:
        super().__init__()
        if not callable(dynamics):
            raise ValueError("dynamics must be callable as dynamics(x, u) -> x_next")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.dynamics = dynamics
        self.cost = cost
        self.horizon = int(horizon)
        self.limits = limits

    @abstractmethod
    def reset(self, batch_size: int) -> None:
        """Forget the warm start; prepare for ``batch_size`` episodes."""

    @staticmethod
    def _check_reset(batch_size: int, num_dofs: int) -> None:
        """Validate the arguments of :meth:`reset` (shared by the subclasses)."""
        if batch_size < 1 or num_dofs < 1:
            raise ValueError(
                f"batch_size and num_dofs must be >= 1, got {batch_size}, {num_dofs}"
            )

    @abstractmethod
    def _solve(
        self, x: Tensor, targets: Tensor, generator: torch.Generator | None, theta: Tensor | None
    ) -> ControlResult:
        """Hook: ``x (B, D)``, ``targets (B, H, D)`` -> ControlResult."""

    def expand_target(self, x: Tensor, target: Tensor) -> Tensor:
        """``(B, D)`` target held over the horizon (paper) or a ``(B, H, D)`` preview."""
        if target.ndim == 2:
            if target.shape != x.shape:
                raise ValueError(
                    f"target must have shape {tuple(x.shape)} or (B, H={self.horizon}, D), "
                    f"got {tuple(target.shape)}"
                )
            return target.unsqueeze(1).expand(-1, self.horizon, -1)
        if target.ndim == 3:
            if target.shape != (x.shape[0], self.horizon, x.shape[1]):
                raise ValueError(
                    f"preview target must have shape {(x.shape[0], self.horizon, x.shape[1])},"
                    f" got {tuple(target.shape)}"
                )
            return target
        raise ValueError(f"target must be (B, D) or (B, H, D), got {tuple(target.shape)}")

    def forward(
        self,
        x: Tensor,
        target: Tensor,
        generator: torch.Generator | None = None,
        theta: Tensor | None = None,
    ) -> ControlResult:
        """One control step.

        Args:
            x: ``(B, D)`` current state (measurement or estimate) [deg].
            target: ``(B, D)`` held over the horizon, or ``(B, H, D)`` preview [deg].
            generator: source of randomness (sampling controllers).
            theta: ``(B, D)`` current motor angles [rad]; when given, the motor range is kept.

        Returns:
            :class:`ControlResult` with ``u (B, D)`` to apply.
        """
        if x.ndim != 2:
            raise ValueError(f"x must have shape (B, D), got {tuple(x.shape)}")
        if not torch.isfinite(x).all():
            raise ValueError("x contains NaN or inf; pass a finite state estimate")
        targets = self.expand_target(x, target)
        if not torch.isfinite(targets).all():
            raise ValueError("target contains NaN or inf")
        if theta is not None and theta.shape != x.shape:
            raise ValueError(f"theta must have shape {tuple(x.shape)}, got {tuple(theta.shape)}")
        return self._solve(x, targets, generator, theta)
