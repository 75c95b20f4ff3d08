"""Gradient-based MPC baseline: the paper's "conventional MPC" (SPEC §7).

Key symbols::

    B  episodes in a batch     H  horizon     D  degrees of freedom

Each control step minimises the same cost as MPPI (SPEC §6) over the whole control sequence
``U (B, H, D)`` by backpropagating through the differentiable dynamics model (the adaptive
RBF identifier, a frozen copy of it, or any module with ``model(x, u) -> x_next``), with
L-BFGS (strong-Wolfe line search, the default) or Adam, warm-started from the shifted
previous solution.

Actuator limits (SPEC §1) are kept by a smooth reparametrisation rather than by projection:
L-BFGS and Adam are unconstrained methods, and clipping inside their iterations would break
the line search and the curvature pairs, while clipping only at the end would return the
projection of the unconstrained optimum, which is not the constrained optimum. Instead::

    lo_k = max(-a, motor_min - theta_k)      hi_k = min(a, motor_max - theta_k)
    u_k  = (hi_k + lo_k) / 2 + (hi_k - lo_k) / 2 * tanh(v_k)        theta_{k+1} = theta_k + u_k

with ``a = max_increment``. Without ``theta`` this is ``u = a tanh(v)``. The map is a bijection
from all of ``R^{H x D}`` onto the interior of the feasible set, so every iterate is feasible,
the optimum of the problem in ``v`` is the optimum in ``u`` whenever no limit is active, and an
active limit is approached as ``|v|`` grows (the remaining cost gap is about half the
``v``-gradient there, so ``tolerance_grad`` bounds it). Near ``u = 0`` the map is almost linear
(the paper's increments are a few percent of ``a``), so it barely changes the conditioning.
The returned sequence is passed through :func:`project_controls` as a final guard (a no-op up
to rounding) and its cost is recomputed when that changed anything.

Batching: the B episodes' problems are independent, so their costs are summed and optimised
jointly; the gradient of the sum is each episode's own gradient. L-BFGS's line search,
curvature pairs and stopping test are then shared by the batch: every episode is stopped
by the same test (the largest gradient entry over the batch), ``iterations`` is the same for
all episodes, and a batched solve that has converged agrees with per-episode solves only to
the solver tolerance (not bitwise). The identifier keeps per-episode weights, so a
per-episode loop would need per-episode models; the joint solve needs none.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..config import ControlLimits, MPCConfig
from ..types import ControlResult
from .base import Controller, project_controls
from .cost import QuadraticCost

__all__ = ["GradientMPC", "reparametrize_controls", "inverse_reparametrize_controls"]

# A warm start on an active limit is pulled this fraction inside it before inverting the
# tanh map: exactly on the limit ``v`` would be infinite, and deep in the tanh tail the
# gradient vanishes (sech^2), so the optimiser could not leave the limit if the new optimum
# is interior. At 1e-3 the gradient is scaled by ~2e-3 at worst, which L-BFGS's curvature
# scaling recovers in one or two iterations.
_WARM_MARGIN = 1e-3


def _bounds(theta: Tensor, limits: ControlLimits) -> tuple[Tensor, Tensor]:
    """Centre and half-width of the feasible increment at motor angle ``theta`` (B, D)."""
    a = limits.max_increment
    lo = (limits.motor_min - theta).clamp(min=-a)
    hi = (limits.motor_max - theta).clamp(max=a)
    return 0.5 * (hi + lo), 0.5 * (hi - lo)


def reparametrize_controls(V: Tensor, limits: ControlLimits, theta: Tensor | None) -> Tensor:
    """Feasible increments from unconstrained variables (module docstring).

    Args:
        V: ``(B, H, D)`` unconstrained decision variables.
        limits: actuator limits.
        theta: ``(B, D)`` motor angles [rad] or ``None`` (increment limit only).

    Returns:
        ``(B, H, D)`` increments [rad] with ``|u| < max_increment`` and, when ``theta`` is
        given, ``motor_min < theta + cumsum(u) < motor_max``.
    """
    if theta is None:
        return limits.max_increment * torch.tanh(V)
    # The plant clips the motor angle (SPEC §1), so a theta outside the range acts as the
    # nearest limit.
    angle = theta.to(V.dtype).clamp(limits.motor_min, limits.motor_max)
    out = []
    for k in range(V.shape[-2]):
        mid, half = _bounds(angle, limits)
        u = mid + half * torch.tanh(V[:, k])  # (B, D)
        out.append(u)
        angle = angle + u
    return torch.stack(out, dim=-2)


def inverse_reparametrize_controls(
    U: Tensor, limits: ControlLimits, theta: Tensor | None, margin: float = _WARM_MARGIN
) -> Tensor:
    """Unconstrained variables of a feasible sequence (inverse of the tanh map).

    ``U`` is first projected onto the limits and then kept ``margin`` (relative) inside them.

    Args:
        U: ``(B, H, D)`` increments [rad].
        limits: actuator limits.
        theta: ``(B, D)`` motor angles [rad] or ``None``.
        margin: relative distance kept from an active limit.

    Returns:
        ``(B, H, D)`` variables ``V`` with ``reparametrize_controls(V) ~= U``.
    """
    clip = 1.0 - margin
    if theta is None:
        r = (U / limits.max_increment).clamp(-clip, clip)
        return torch.atanh(r)
    angle = theta.to(U.dtype).clamp(limits.motor_min, limits.motor_max)
    out = []
    for k in range(U.shape[-2]):
        mid, half = _bounds(angle, limits)
        v = torch.atanh(((U[:, k] - mid) / half).clamp(-clip, clip))  # (B, D)
        out.append(v)
        # Follow the angle the forward map will produce, so both stay consistent.
        angle = angle + mid + half * torch.tanh(v)
    return torch.stack(out, dim=-2)


class GradientMPC(Controller):
    """Gradient-based MPC over the control sequence ``U (B, H, D)`` (SPEC §7).

    Args:
        dynamics: differentiable model ``dynamics(x, u) -> x_next`` with ``(B, D)`` inputs,
            e.g. the adaptive ``RBFIdentifier`` or a frozen copy of it (non-adaptive MPC).
        cfg: optimiser, iteration and tolerance limits, actuator limits. L-BFGS uses its
            natural unit step (``lr = 1``) and a strong-Wolfe line search;
            ``learning_rate`` is Adam's step size.
        cost: ``cost(states, controls, targets) -> (B, D)`` per DoF or ``(B,)`` joint;
            default the paper's :class:`QuadraticCost` (Q = 0.2, R = 0.6, Q_H = 17).

    Buffers:
        U: ``(B, H, D)`` initial guess for the next call: the previous solution shifted left
            by one step with its last increment repeated. Empty until the first call after
            :meth:`reset` (then zeros).

    The model is never changed: gradients are taken with ``torch.autograd.grad`` with respect
    to the decision variable only, so no ``.grad`` is written to the model's parameters and
    no graph outlives a call. Works under an outer ``torch.no_grad()`` or
    ``torch.inference_mode()``; all returned tensors are detached.
    """

    U: Tensor

    def __init__(
        self,
        dynamics: nn.Module,
        cfg: MPCConfig | None = None,
        cost: nn.Module | None = None,
    ) -> None:
        cfg = MPCConfig() if cfg is None else cfg
        if not isinstance(cfg, MPCConfig):
            raise ValueError(f"cfg must be an MPCConfig, got {type(cfg).__name__}")
        super().__init__(dynamics, QuadraticCost() if cost is None else cost, cfg.horizon,
                         cfg.limits)
        self.cfg = cfg
        self.register_buffer("U", torch.zeros(0, cfg.horizon, 0))

    def reset(self, batch_size: int) -> None:
        """Forget the warm start; the next call starts from ``U = 0`` for ``batch_size``."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.U = torch.zeros(batch_size, self.horizon, 0, dtype=self.U.dtype,
                             device=self.U.device)

    def warm_start(self, U: Tensor) -> None:
        """Set the initial guess of the next call.

        Args:
            U: ``(B, H, D)`` increments [rad]; projected onto the limits at the next call.
        """
        if U.ndim != 3 or U.shape[1] != self.horizon:
            raise ValueError(f"U must have shape (B, H={self.horizon}, D), got {tuple(U.shape)}")
        if not torch.isfinite(U).all():
            raise ValueError("U contains NaN or inf")
        self.U = U.detach().clone()

    def extra_repr(self) -> str:
        c = self.cfg
        return (
            f"horizon={c.horizon}, optimizer={c.optimizer!r}, max_iterations={c.max_iterations}, "
            f"tolerance_grad={c.tolerance_grad}, tolerance_change={c.tolerance_change}"
        )

    # ------------------------------------------------------------------------------------

    def rollout(self, x: Tensor, U: Tensor) -> Tensor:
        """Predicted states ``x_1 .. x_H`` ``(B, H, D)`` from ``x (B, D)`` under ``U (B, H, D)``."""
        states = []
        for k in range(U.shape[1]):
            nxt = self.dynamics(x, U[:, k])
            if k == 0 and nxt.shape != x.shape:
                raise ValueError(
                    f"dynamics(x, u) must return shape {tuple(x.shape)}, got {tuple(nxt.shape)}"
                )
            states.append(nxt)
            x = nxt
        return torch.stack(states, dim=1)

    def _evaluate(
        self, P: Tensor, x: Tensor, targets: Tensor, theta: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Per-episode objective ``(B,)``, per-DoF cost ``(B, D)``, ``U`` and states."""
        V = torch.diff(P, dim=1, prepend=torch.zeros_like(P[:, :1]))  # (B, H, D)
        U = reparametrize_controls(V, self.limits, theta)  # (B, H, D)
        states = self.rollout(x, U)  # (B, H, D)
        return (*self._cost(states, U, targets), U, states)

    def _cost(self, states: Tensor, U: Tensor, targets: Tensor) -> tuple[Tensor, Tensor]:
        c = self.cost(states, U, targets)
        B, D = U.shape[0], U.shape[-1]
        if c.shape == (B, D):
            return c.sum(-1), c
        if c.shape == (B,):
            # A joint cost is reported on every DoF (cost.py convention).
            return c, c.unsqueeze(-1).expand(B, D)
        raise ValueError(f"cost must return shape {(B, D)} or {(B,)}, got {tuple(c.shape)}")

    def _initial_guess(self, x: Tensor) -> Tensor:
        B, D = x.shape
        U0 = self.U
        if U0.shape[0] not in (0, B):
            raise ValueError(
                f"x has batch size {B} but the controller was reset for {U0.shape[0]} "
                "episodes; call reset(batch_size) first"
            )
        if U0.shape[0] == 0 or U0.shape[-1] == 0:
            return torch.zeros(B, self.horizon, D, dtype=x.dtype, device=x.device)
        if U0.shape[-1] != D:
            raise ValueError(f"x has D = {D} DoFs but the warm start U has shape "
                             f"{tuple(U0.shape)}; call reset(batch_size) first")
        return U0.to(dtype=x.dtype, device=x.device)

    def _solve(
        self, x: Tensor, targets: Tensor, generator: torch.Generator | None, theta: Tensor | None
    ) -> ControlResult:
        if not x.is_floating_point():
            raise ValueError(f"x must be a floating-point tensor, got {x.dtype}")
        U0 = self._initial_guess(x)
        # Inputs may come from inference mode or carry a graph: use plain detached copies.
        with torch.inference_mode(False), torch.enable_grad():
            x = x.detach().clone()
            targets = targets.detach().to(x.dtype).clone()
            theta = None if theta is None else theta.detach().to(x.dtype).clone()
            V = inverse_reparametrize_controls(U0.detach().clone(), self.limits, theta)
            V = V.cumsum(dim=1).requires_grad_(True)
            if self.cfg.optimizer == "lbfgs":
                iters, evals = self._run_lbfgs(V, x, targets, theta)
            else:
                iters, evals = self._run_adam(V, x, targets, theta)
            per_ep, cost, U, states = self._evaluate(V, x, targets, theta)
            (grad,) = torch.autograd.grad(per_ep.sum(), V)
        with torch.no_grad():
            U = U.detach()
            feasible = project_controls(U, self.limits, theta)
            if not torch.equal(feasible, U):
                U = feasible
                states = self.rollout(x, U)
                cost = self._cost(states, U, targets)[1]
            B = x.shape[0]
            self.U = torch.cat([U[:, 1:], U[:, -1:]], dim=1)
            return ControlResult(
                u=U[:, 0].clone(),
                U=U,
                cost=cost.detach().clone(),
                predicted=states.detach(),
                iterations=torch.full((B,), iters, dtype=torch.long, device=x.device),
                grad_norm=grad.flatten(1).norm(dim=1),
                extras={
                    "function_evaluations": torch.full(
                        (B,), evals, dtype=torch.long, device=x.device
                    )
                },
            )

    def _run_lbfgs(
        self, V: Tensor, x: Tensor, targets: Tensor, theta: Tensor | None
    ) -> tuple[int, int]:
        c = self.cfg
        opt = torch.optim.LBFGS(
            [V],
            lr=1.0,
            max_iter=c.max_iterations,
            tolerance_grad=c.tolerance_grad,
            tolerance_change=c.tolerance_change,
            history_size=c.history_size,
            line_search_fn="strong_wolfe",
        )

        def closure() -> Tensor:
            loss = self._evaluate(V, x, targets, theta)[0].sum()
            V.grad = torch.autograd.grad(loss, V)[0].contiguous()
            return loss.detach()

        opt.step(closure)
        state = opt.state[V]
        return int(state.get("n_iter", 0)), int(state.get("func_evals", 0))

    def _run_adam(
        self, V: Tensor, x: Tensor, targets: Tensor, theta: Tensor | None
    ) -> tuple[int, int]:
        c = self.cfg
        opt = torch.optim.Adam([V], lr=c.learning_rate)
        iters = evals = 0
        while iters < c.max_iterations:
            loss = self._evaluate(V, x, targets, theta)[0].sum()
            V.grad = torch.autograd.grad(loss, V)[0].contiguous()
            evals += 1
            # Adam's loss is not monotone, so only the gradient test stops it early.
            if V.grad.abs().max() <= c.tolerance_grad:
                break
            opt.step()
            iters += 1
        return iters, evals
