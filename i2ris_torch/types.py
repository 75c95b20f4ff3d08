"""Shape glossary, the dynamics protocol and the result dataclasses shared by all components.

Key symbols (used in every docstring and inline shape comment)::

    B  episodes / robots in a batch          M  MPPI samples
    H  horizon (control steps)               D  degrees of freedom (2: pitch, yaw)
    N  RBF basis functions                   K  mixture components
    T  reference points

Units: tip angles ``x`` in degrees, motor angles ``theta`` and increments ``u`` in radians
(SPEC §1). ``u`` is the motor increment applied in one control step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from torch import Tensor

__all__ = ["Dynamics", "ControlResult", "KalmanStep"]


@runtime_checkable
class Dynamics(Protocol):
    """The one dynamics protocol: ``model(x, u) -> x_next``.

    ``x`` and ``u`` have shape ``(..., D)`` (for MPPI rollouts ``(B, M, D)``); the result has the
    same shape as ``x``. Implementations must be differentiable in ``u`` so that gradient-based
    MPC can backpropagate through them, and must broadcast any per-episode parameters over
    the extra sample dimension.
    """

    def __call__(self, x: Tensor, u: Tensor) -> Tensor: ...


@dataclass(frozen=True)
class ControlResult:
    """What a controller returns for one control step.

    Attributes:
        u: ``(B, D)`` motor increment to apply now [rad].
        U: ``(B, H, D)`` the optimised control sequence (``U[:, 0] == u``).
        cost: ``(B, D)`` cost of the returned sequence under the controller's model, per DoF
            (DoFs are decoupled, SPEC §1).
        predicted: ``(B, H, D)`` states predicted by the model under ``U``.
        sample_costs: ``(B, M, D)`` per-sample costs (MPPI), else ``None``.
        weights: ``(B, M, D)`` softmin weights (MPPI), else ``None``.
        ess: ``(B, D)`` effective sample size ``1 / sum rho^2`` (MPPI), else ``None``.
        temperature: ``(B, D)`` temperature used (MPPI), else ``None``.
        iterations: ``(B,)`` optimiser iterations used (MPC), else ``None``.
        grad_norm: ``(B,)`` final gradient norm (MPC), else ``None``.
    """

    u: Tensor
    U: Tensor
    cost: Tensor
    predicted: Tensor
    sample_costs: Tensor | None = None
    weights: Tensor | None = None
    ess: Tensor | None = None
    temperature: Tensor | None = None
    iterations: Tensor | None = None
    grad_norm: Tensor | None = None
    extras: dict[str, Tensor] = field(default_factory=dict)


@dataclass(frozen=True)
class KalmanStep:
    """Diagnostics of one batched Kalman measurement update.

    Attributes:
        innovation: ``(B, D)`` ``z - H^T w`` before the update (0 where skipped).
        innovation_variance: ``(B, D)`` ``H^T P H + R`` (predicted; NaN-free).
        gain_norm: ``(B, D)`` Euclidean norm of the Kalman gain (0 where skipped).
        skipped: ``(B, D)`` bool, True where the measurement update was skipped
            (non-finite measurement or ``|u| < u_eps``); the predict step still ran.
        prediction_error: ``(B, D)`` one-step prediction error ``x_next - x_hat_next`` with the
            weights before the update [deg] (NaN where the measurement is missing).
    """

    innovation: Tensor
    innovation_variance: Tensor
    gain_norm: Tensor
    skipped: Tensor
    prediction_error: Tensor
