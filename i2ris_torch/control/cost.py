"""Quadratic tracking cost of the paper (``docs/method.md`` §5, paper Eq. for Phi and c).

``J = sum_{k=0}^{H-1} [Q (x_{k+1} - x_d)^2 + R u_k^2] + Q_H (x_H - x_d)^2`` per DoF, with x in
degrees and u in radians. DoFs are decoupled (``docs/method.md`` §1), so the cost is returned
per DoF ``(..., D)``; a user's cost may instead return a joint ``(...,)`` cost and the
controllers broadcast it over the DoFs (:func:`~i2ris_torch.control.base.per_dof_cost`).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from ..config import CostConfig
from ..types import require_tensor

__all__ = ["QuadraticCost"]


class QuadraticCost(nn.Module):
    """Per-DoF quadratic tracking cost.

    Weights are scalars or ``(D,)`` tensors (one per DoF) and are kept as float64 buffers of
    shape ``(1,)`` (a scalar) or ``(D,)``. Not 0-d: ``torch.compile`` reads a 0-d float64
    tensor as a Python float, guarded by an ``.item()`` on every call of the compiled step
    (~10 µs at M = 20, ``docs/method.md`` §5, compile); a 0-d weight of an older state dict
    loads into the ``(1,)`` buffer.

    Args:
        state_weight: Q, stage weight on the tracking error [1/deg^2].
        control_weight: R, weight on the motor increment [1/rad^2].
        terminal_weight: Q_H, weight on the final tracking error [1/deg^2].
    """

    state_weight: Tensor
    control_weight: Tensor
    terminal_weight: Tensor

    def __init__(
        self,
        state_weight: float | Tensor = 0.2,
        control_weight: float | Tensor = 0.6,
        terminal_weight: float | Tensor = 17.0,
    ) -> None:
        super().__init__()
        for name, value in (
            ("state_weight", state_weight),
            ("control_weight", control_weight),
            ("terminal_weight", terminal_weight),
        ):
            # float64 so that a float64 cost gets the exact weights (cast to the states' dtype
            # on use); .float()/.double() on the module convert them like any buffer.
            try:
                t = torch.as_tensor(value, dtype=torch.float64)
            except (TypeError, ValueError, RuntimeError):
                raise TypeError(f"{name} must be a number or a (D,) tensor, got "
                                f"{value!r}") from None
            if t.ndim > 1 or not torch.isfinite(t).all() or (t < 0).any():
                raise ValueError(
                    f"{name} must be a finite non-negative scalar or (D,) tensor, got {value!r}"
                )
            self.register_buffer(name, t.reshape(-1).clone())

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any,
                              **kwargs: Any) -> None:
        for name in ("state_weight", "control_weight", "terminal_weight"):
            key = prefix + name
            value = state_dict.get(key)
            if isinstance(value, Tensor) and value.ndim == 0:  # saved before weights were (1,)
                state_dict[key] = value.reshape(1)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @classmethod
    def from_config(cls, cfg: CostConfig) -> QuadraticCost:
        """The cost with the weights of a :class:`~i2ris_torch.config.CostConfig`."""
        return cls(cfg.state_weight, cfg.control_weight, cfg.terminal_weight)

    def forward(self, states: Tensor, controls: Tensor, targets: Tensor) -> Tensor:
        """Cost of trajectories.

        Args:
            states: ``(..., H, D)`` predicted states ``x_1 .. x_H`` [deg].
            controls: ``(..., H, D)`` increments ``u_0 .. u_{H-1}`` [rad].
            targets: ``(..., H, D)`` desired states for ``x_1 .. x_H`` (broadcastable) [deg].

        Returns:
            ``(..., D)`` cost per DoF.
        """
        # Static under compile (no graph op): a wrong horizon would sum silently, and integer
        # states would cast the weights to integers (0.2 -> 0).
        if not (isinstance(states, Tensor) and isinstance(controls, Tensor)
                and isinstance(targets, Tensor)):
            for name, value in (("states", states), ("controls", controls),
                                ("targets", targets)):
                require_tensor(name, value)
        if states.ndim < 2:
            raise ValueError(f"states must have shape (..., H, D), got {tuple(states.shape)}")
        if states.shape[-2:] != controls.shape[-2:]:
            raise ValueError(f"states and controls must have the same (H, D), got "
                             f"{tuple(states.shape)} and {tuple(controls.shape)}")
        if not (states.is_floating_point() and controls.is_floating_point()):
            raise TypeError(f"states and controls must be floating-point, got {states.dtype} "
                            f"and {controls.dtype}")
        D = states.shape[-1]
        for name in ("state_weight", "control_weight", "terminal_weight"):
            n = getattr(self, name).numel()
            if n not in (1, D):
                raise ValueError(f"{name} has {n} entries but the states have D={D}")
        try:
            joint = torch.broadcast_shapes(states.shape, targets.shape)
        except RuntimeError:
            joint = None
        if joint != states.shape:
            raise ValueError(f"targets must broadcast to the states' shape {tuple(states.shape)},"
                             f" got {tuple(targets.shape)}")
        err = states - targets  # (..., H, D)
        q = self.state_weight.to(states.dtype)
        r = self.control_weight.to(states.dtype)
        qh = self.terminal_weight.to(states.dtype)
        stage = q * err.square().sum(-2) + r * controls.square().sum(-2)  # (..., D)
        return stage + qh * err[..., -1, :].square()

    def extra_repr(self) -> str:
        """The three weights."""
        def show(t: Tensor) -> str:
            return str(t.item()) if t.numel() == 1 else str(t.tolist())

        return (
            f"Q={show(self.state_weight)}, R={show(self.control_weight)}, "
            f"Q_H={show(self.terminal_weight)}"
        )
