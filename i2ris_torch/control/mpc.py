"""Gradient-based MPC baseline: the paper's "conventional MPC" (SPEC §7).

Key symbols::

    B  episodes in a batch     H  horizon     D  degrees of freedom     n = H·D

Each control step minimises the same cost as MPPI (SPEC §6) over the whole control sequence
``U (B, H, D)`` by backpropagating through the differentiable dynamics model (the adaptive
RBF identifier, a frozen copy of it, or any module with ``model(x, u) -> x_next``), with
L-BFGS (the default) or Adam, warm-started from the shifted previous solution.

**Limits by reparametrisation.** Actuator limits (SPEC §1) are kept by a smooth change of
variables rather than by projection: L-BFGS and Adam are unconstrained methods, clipping
inside their iterations breaks the line search and the curvature pairs, and clipping only at
the end returns the projection of the unconstrained optimum, which is not the constrained
optimum. Instead (the sine transform MINUIT uses for doubly bounded parameters)::

    lo_k = max(-a, motor_min - theta_k)      hi_k = min(a, motor_max - theta_k)
    u_k  = (hi_k + lo_k) / 2 + (hi_k - lo_k) / 2 · sin(v_k)        theta_{k+1} = theta_k + u_k

with ``a = max_increment``; without ``theta`` this is ``u = a·sin(v)``. Every ``v`` gives a
feasible sequence and every feasible sequence has a ``v``, so the optimum in ``v`` is the
optimum in ``u``. A limit is reached at a finite ``v = ±π/2``, where the cost in ``v`` has
curvature ``|dJ/du|·half``: a minimum when the gradient pushes outward (the limit is active,
KKT) and a maximum when it pushes inward, so the optimiser leaves a limit it should not be
on. ``tanh`` was tried first and rejected: it reaches a limit only as ``|v| -> inf`` and its
gradient vanishes there whatever the sign of ``dJ/du``, so saturated increments stayed stuck
(measured: 9 % above the L-BFGS-B optimum on a 30° step). Near ``u = 0`` the map is almost
linear (the paper's increments are a few percent of ``a``). The result still passes through
:func:`project_controls` as a final guard (a no-op up to rounding); its cost is recomputed if
that changed anything.

**Preconditioning.** The decision variable is ``P = cumsum_k v_k``, a fixed linear change of
variables. The tip angle follows the motor angle (``x_k ≈ x_0 + g·sum_{j<k} u_j``), so in
``u`` the Hessian is ``g² L^T W L + R`` (``L`` the cumulative-sum matrix): condition numbers of
1e4–1e6 for the paper's weights, and L-BFGS needs hundreds of iterations. In ``P`` it is
nearly diagonal (measured on the shipped identifier: eigenvalues clustered at 3 with
outliers 1.5, 9 and 275, vs 20 to 1.4e5 in ``u``).

**Non-convexity.** The identifier's ``u·f_hat(x, u)`` is not monotone in ``u`` beyond the bench
data (``|u|`` above about 0.12 rad, 2 standard deviations of the bench increments), so a
target can be reached by a small and by a large increment, and the cost has spurious local
minima at the increment limit (measured: a minimiser at ``u_{H-1} = -max_increment`` with 100×
the optimal cost, found by L-BFGS whose first steepest-descent step in ``P`` loads the last
increments, which the terminal weight dominates). ``MPCConfig.max_step`` caps each step's
entries (a trust region), which keeps the iterates in the basin of the warm start; on a
50-step closed loop this removed every such case. A warm start that already sits in such a
minimum would hold the solver there at every later step (seen on the smoke config: the tip
driven 15° past its target at ``u = +max_increment``), so ``MPCConfig.hold_start`` starts each
problem from the cheaper of the warm start and ``u = 0``. A gradient method is a local
method: the reference solvers it is checked against (SciPy L-BFGS-B, IPOPT) are local too.

**Batching.** The problems of the ``B`` episodes are independent, and so are those of the
``D`` DoFs when the cost is per DoF (SPEC §1; ``MPCConfig.per_dof``). ``optimizer="lbfgs"`` is
a vectorised L-BFGS in which every such problem (a row) owns its memory, its backtracking
(Armijo) line search, its curvature test and its stopping test, so a batched solve
reproduces per-episode solves (measured: equal costs to 1e-15 relative, equal iteration
counts) and ``iterations`` is per episode (the largest over its DoFs). Splitting the DoFs
cut the iterations of a 50-step closed loop from 48 to 33 on average.
``optimizer="torch_lbfgs"`` runs ``torch.optim.LBFGS`` (strong-Wolfe line search) on the sum
of all costs: the gradient of the sum is every row's own gradient, but the step length, the
curvature pairs and the stopping test are shared, so the problems slow each other down
(measured on 4 episodes: 38–73 iterations alone, 142 together) and the result agrees with
per-episode solves only to the solver tolerance (measured: 3e-6 relative); its absolute
curvature threshold (``y^T s > 1e-10``) also stalls it on the small costs of this problem.
It is kept as the reference implementation. ``adam`` is vectorised per row as well.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from ..config import ControlLimits, MPCConfig
from ..types import ControlResult
from .base import Controller, project_controls
from .cost import QuadraticCost

__all__ = [
    "GradientMPC",
    "BatchedOptimResult",
    "batched_lbfgs",
    "batched_adam",
    "reparametrize_controls",
    "inverse_reparametrize_controls",
]

# A warm start on a limit is pulled this fraction inside it before inverting the sine map:
# exactly on the limit (v = ±π/2) the gradient in v is 0, so an increment that should leave
# the limit would never move. At 1e-3 the gradient keeps cos(asin(0.999)) ≈ 4.5 % of its size.
_WARM_MARGIN = 1e-3
# Armijo sufficient-decrease constant and trial budget of the backtracking line search
# (Nocedal & Wright, Alg. 3.1 with quadratic interpolation, steps kept in [0.1 t, 0.5 t]).
_ARMIJO = 1e-4
_MAX_LINE_SEARCH = 25

Objective = Callable[[Tensor], tuple[Tensor, Tensor]]


# --------------------------------------------------------------------------------------------
# Control reparametrisation
# --------------------------------------------------------------------------------------------


def _bounds(theta: Tensor, limits: ControlLimits) -> tuple[Tensor, Tensor]:
    """Centre and half-width of the feasible increment at motor angle ``theta`` (B, D)."""
    a = limits.max_increment
    lo = (limits.motor_min - theta).clamp(min=-a)
    hi = (limits.motor_max - theta).clamp(max=a)
    return 0.5 * (hi + lo), 0.5 * (hi - lo)


def reparametrize_controls(V: Tensor, limits: ControlLimits, theta: Tensor | None) -> Tensor:
    """Feasible increments from unconstrained variables (module docstring).

    Args:
        V: ``(B, H, D)`` unconstrained variables.
        limits: actuator limits.
        theta: ``(B, D)`` motor angles [rad] or ``None`` (increment limit only).

    Returns:
        ``(B, H, D)`` increments [rad] with ``|u| <= max_increment`` and, when ``theta`` is
        given, ``motor_min <= theta + cumsum(u) <= motor_max``.
    """
    if theta is None:
        return limits.max_increment * torch.sin(V)
    # The plant clips the motor angle (SPEC §1): a theta outside the range acts as the limit.
    angle = theta.to(V.dtype).clamp(limits.motor_min, limits.motor_max)
    out = []
    for k in range(V.shape[-2]):
        mid, half = _bounds(angle, limits)
        u = mid + half * torch.sin(V[:, k])  # (B, D)
        out.append(u)
        angle = angle + u
    return torch.stack(out, dim=-2)


def inverse_reparametrize_controls(
    U: Tensor, limits: ControlLimits, theta: Tensor | None, margin: float = _WARM_MARGIN
) -> Tensor:
    """Unconstrained variables of a sequence (the inverse of :func:`reparametrize_controls`
    on ``|v| <= π/2``).

    ``U`` is kept ``margin`` (relative to the half-width) inside the limits first.

    Args:
        U: ``(B, H, D)`` increments [rad].
        limits: actuator limits.
        theta: ``(B, D)`` motor angles [rad] or ``None``.
        margin: relative distance kept from an active limit, in ``[0, 1)``.

    Returns:
        ``(B, H, D)`` variables ``V``; ``reparametrize_controls(V)`` equals ``U`` wherever
        ``U`` is inside the margin.
    """
    clip = 1.0 - margin
    if theta is None:
        return torch.asin((U / limits.max_increment).clamp(-clip, clip))
    angle = theta.to(U.dtype).clamp(limits.motor_min, limits.motor_max)
    out = []
    for k in range(U.shape[-2]):
        mid, half = _bounds(angle, limits)
        v = torch.asin(((U[:, k] - mid) / half).clamp(-clip, clip))  # (B, D)
        out.append(v)
        # Follow the angle the forward map will produce, so both stay consistent.
        angle = angle + mid + half * torch.sin(v)
    return torch.stack(out, dim=-2)


# --------------------------------------------------------------------------------------------
# Batched optimisers: each row of X is its own problem
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BatchedOptimResult:
    """Outcome of a batched minimisation; every row is one independent problem.

    Attributes:
        x: ``(B, n)`` final points.
        value: ``(B,)`` objective at ``x``.
        grad: ``(B, n)`` gradient at ``x``.
        iterations: ``(B,)`` iterations taken.
        evaluations: ``(B,)`` objective evaluations that concerned the row.
    """

    x: Tensor
    value: Tensor
    grad: Tensor
    iterations: Tensor
    evaluations: Tensor


def _select(mask: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """Row-wise ``where``: ``mask (B,)`` picks rows of ``a`` else ``b``."""
    return torch.where(mask.view(-1, *([1] * (a.ndim - 1))), a, b)


def _two_loop(g: Tensor, S: Tensor, Y: Tensor, rho: Tensor, h0: Tensor) -> Tensor:
    """L-BFGS direction ``-H g`` per row (Nocedal & Wright Alg. 7.4).

    ``S, Y (B, m, n)`` oldest first; rows of ``rho (B, m)`` are 0 for empty slots, which then
    contribute nothing. ``h0 (B, n)`` is the diagonal of the initial inverse Hessian.
    """
    m = S.shape[1]
    q = -g
    alpha = [q.new_zeros(())] * m
    for i in range(m - 1, -1, -1):
        alpha[i] = rho[:, i] * (S[:, i] * q).sum(-1)  # (B,)
        q = q - alpha[i].unsqueeze(-1) * Y[:, i]
    r = h0 * q
    for i in range(m):
        beta = rho[:, i] * (Y[:, i] * r).sum(-1)
        r = r + (alpha[i] - beta).unsqueeze(-1) * S[:, i]
    return r


def batched_lbfgs(
    fun: Objective,
    x0: Tensor,
    max_iterations: int,
    tolerance_grad: float = 1e-7,
    tolerance_change: float = 1e-9,
    history_size: int = 10,
    max_step: float | None = None,
    direction: Callable[..., Tensor] | None = None,
) -> BatchedOptimResult:
    """Minimise ``B`` independent problems at once by L-BFGS with per-row state.

    Every row has its own curvature memory, its own backtracking line search (Armijo
    condition, quadratic interpolation) and its own stopping test, so the result for a row
    does not depend on the other rows. A curvature pair is stored only if
    ``y^T s > eps·|y||s|`` (a scale-free test; positive curvature keeps ``H`` positive
    definite); a non-descent direction restarts the row from steepest descent. A row stops
    when its largest gradient entry is ``<= tolerance_grad``, its largest step entry or its
    relative cost decrease is ``<= tolerance_change`` (at least machine epsilon), when the line
    search finds no decrease, or after ``max_iterations``.

    Args:
        fun: ``X (B, n) -> (f (B,), grad (B, n))``; row ``b`` of the output depends only on
            row ``b`` of ``X``.
        x0: ``(B, n)`` starting points.
        max_iterations: iteration limit per row.
        tolerance_grad, tolerance_change: stopping tolerances (above).
        history_size: curvature pairs kept per row.
        max_step: largest entry of a step (a trust region against jumps into another
            basin of a non-convex cost), or ``None``.
        direction: replacement for the two-loop recursion with its signature (e.g. a
            compiled copy), or ``None``.

    Returns:
        :class:`BatchedOptimResult`.
    """
    X = x0.detach().clone()
    B, n = X.shape
    eps = torch.finfo(X.dtype).eps
    ftol = max(tolerance_change, eps)
    f, g = fun(X)
    evals = torch.ones(B, dtype=torch.long, device=X.device)
    iters = torch.zeros(B, dtype=torch.long, device=X.device)
    S = X.new_zeros(B, history_size, n)
    Y = X.new_zeros(B, history_size, n)
    rho = X.new_zeros(B, history_size)
    h0 = X.new_ones(B, n)
    two_loop = _two_loop if direction is None else direction
    active = torch.isfinite(f) & (g.abs().amax(-1) > tolerance_grad)
    while bool(active.any()):
        d = two_loop(g, S, Y, rho, h0)
        gtd = (g * d).sum(-1)
        restart = ~(gtd < 0)
        if bool(restart.any()):
            rho = _select(restart, torch.zeros_like(rho), rho)
            h0 = _select(restart, torch.ones_like(h0), h0)
            d = _select(restart, -h0 * g, d)
            gtd = (g * d).sum(-1)
        # Without curvature information take torch's first L-BFGS step, min(1, 1/|g|_1).
        first = (1.0 / g.abs().sum(-1)).clamp(max=1.0)
        t = torch.where(rho[:, -1] > 0, torch.ones_like(first), first)
        if max_step is not None:
            t = torch.minimum(t, max_step / d.abs().amax(-1).clamp_min(torch.finfo(X.dtype).tiny))

        pending = active.clone()
        Xn, fn, gn = X, f, g
        for _ in range(_MAX_LINE_SEARCH):
            Xt = _select(pending, X + t.unsqueeze(-1) * d, X)
            ft, gt = fun(Xt)
            evals += pending.long()
            ok = pending & torch.isfinite(ft) & (ft <= f + _ARMIJO * t * gtd)
            Xn, fn, gn = _select(ok, Xt, Xn), torch.where(ok, ft, fn), _select(ok, gt, gn)
            pending = pending & ~ok
            if not bool(pending.any()):
                break
            # Minimiser of the quadratic through f, f'(0) = gtd and f(t); NaN/inf -> 0.1 t.
            tq = -gtd * t * t / (2.0 * (ft - f - gtd * t))
            tq = torch.where(torch.isfinite(tq), tq, 0.1 * t)
            t = torch.where(pending, torch.minimum(torch.maximum(tq, 0.1 * t), 0.5 * t), t)
        accepted = active & ~pending

        s, y = Xn - X, gn - g
        ys = (s * y).sum(-1)
        store = accepted & (ys > eps * s.norm(dim=-1) * y.norm(dim=-1))
        S = _select(store, torch.cat([S[:, 1:], s.unsqueeze(1)], 1), S)
        Y = _select(store, torch.cat([Y[:, 1:], y.unsqueeze(1)], 1), Y)
        rho = _select(store, torch.cat([rho[:, 1:], (1.0 / ys).unsqueeze(1)], 1), rho)
        h0 = _select(store, (ys / (y * y).sum(-1)).unsqueeze(-1).expand(B, n), h0)

        iters += active.long()
        converged = (
            (gn.abs().amax(-1) <= tolerance_grad)
            | ((f - fn).abs() <= ftol * f.abs())
            | (s.abs().amax(-1) <= tolerance_change)
        )
        X, f, g = Xn, fn, gn
        active = accepted & ~converged & (iters < max_iterations)
    return BatchedOptimResult(X, f, g, iters, evals)


def batched_adam(
    fun: Objective,
    x0: Tensor,
    max_iterations: int,
    learning_rate: float,
    tolerance_grad: float = 1e-7,
    betas: tuple[float, float] = (0.9, 0.999),
    eps: float = 1e-8,
) -> BatchedOptimResult:
    """Adam (the ``torch.optim.Adam`` update) on ``B`` independent problems.

    A row stops when its largest gradient entry is ``<= tolerance_grad`` (Adam's cost is not
    monotone, so no cost-change test) or after ``max_iterations``; the last iterate is
    returned.

    Args:
        fun: ``X (B, n) -> (f (B,), grad (B, n))``, rows independent.
        x0: ``(B, n)`` starting points.
        max_iterations: steps per row.
        learning_rate: Adam's step size.
        tolerance_grad: stopping tolerance.
        betas, eps: Adam's moment decays and denominator guard.

    Returns:
        :class:`BatchedOptimResult`.
    """
    X = x0.detach().clone()
    B = X.shape[0]
    b1, b2 = betas
    m1 = torch.zeros_like(X)
    m2 = torch.zeros_like(X)
    iters = torch.zeros(B, dtype=torch.long, device=X.device)
    f, g = fun(X)
    active = torch.isfinite(f)
    for _ in range(max_iterations):
        active = active & (g.abs().amax(-1) > tolerance_grad)
        if not bool(active.any()):
            break
        m1 = _select(active, b1 * m1 + (1 - b1) * g, m1)
        m2 = _select(active, b2 * m2 + (1 - b2) * g * g, m2)
        # Per-row bias correction: a row's step count is its iteration count.
        k = (iters + 1).to(X.dtype).unsqueeze(-1)
        upd = learning_rate * (m1 / (1 - b1**k)) / ((m2 / (1 - b2**k)).sqrt() + eps)
        X = _select(active, X - upd, X)
        iters += active.long()
        f, g = fun(X)
    return BatchedOptimResult(X, f, g, iters, iters + 1)


# --------------------------------------------------------------------------------------------
# The controller
# --------------------------------------------------------------------------------------------


class GradientMPC(Controller):
    """Gradient-based MPC over the control sequence ``U (B, H, D)`` (SPEC §7).

    Args:
        dynamics: differentiable model ``dynamics(x, u) -> x_next`` for ``(B, D)`` inputs, e.g.
            the adaptive ``RBFIdentifier`` or a frozen copy of it (non-adaptive MPC).
        cfg: optimiser, iteration and tolerance limits, actuator limits.
        cost: ``cost(states, controls, targets) -> (B, D)`` per DoF or ``(B,)`` joint
            (``(B, H, D)`` inputs); default the paper's :class:`QuadraticCost`.

    Buffers:
        U: ``(B, H, D)`` initial guess of the next call: the previous solution shifted left
            one step with its last increment repeated (zeros after :meth:`reset`; empty
            before, and then sized by the first call).

    ``forward(x, target, generator=None, theta=None)`` returns a
    :class:`~i2ris_torch.types.ControlResult` with ``iterations (B,)``, ``grad_norm (B,)``
    (Euclidean norm of the gradient with respect to the optimiser's variable ``P``, which
    is 0 at the optimum even where a limit is active) and
    ``extras["function_evaluations"] (B,)``. The model is never changed: gradients are taken
    with ``torch.autograd.grad`` with respect to the decision variable only, so no ``.grad``
    is written to the model's parameters and no graph outlives a call. Works under an outer
    ``torch.no_grad()`` or ``torch.inference_mode()``; returned tensors are detached.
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
        super().__init__(
            dynamics, QuadraticCost() if cost is None else cost, cfg.horizon, cfg.limits
        )
        self.cfg = cfg
        self.register_buffer("U", torch.zeros(0, cfg.horizon, 0))
        self._cost_is_joint: bool | None = None
        self._compiled: dict[str, Callable[..., Tensor]] = {}
        self._compile_failed = False

    def reset(self, batch_size: int, num_dofs: int = 2) -> None:
        """Forget the warm start: the next call starts from ``U = 0``.

        Args:
            batch_size: B.
            num_dofs: D (2: pitch, yaw).
        """
        self._check_reset(batch_size, num_dofs)
        self.U = self.U.new_zeros(batch_size, self.horizon, num_dofs)

    def warm_start(self, U: Tensor) -> None:
        """Set the initial guess of the next call.

        Args:
            U: ``(B, H, D)`` increments [rad]; kept inside the limits at the next call.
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

    def evaluate(
        self, x: Tensor, U: Tensor, targets: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Cost of a given sequence under the controller's model and cost.

        Args:
            x: ``(B, D)`` start [deg]. U: ``(B, H, D)`` increments [rad].
            targets: ``(B, H, D)`` desired states [deg].

        Returns:
            per-episode objective ``(B,)``, per-DoF cost ``(B, D)`` and states ``(B, H, D)``.
        """
        states = self.rollout(x, U)
        objective, cost = self._cost(states, U, targets)
        return objective, cost, states

    def _cost(self, states: Tensor, U: Tensor, targets: Tensor) -> tuple[Tensor, Tensor]:
        c = self.cost(states, U, targets)
        B, D = U.shape[0], U.shape[-1]
        if c.shape == (B, D):
            return c.sum(-1), c
        if c.shape == (B,):
            # A joint cost is reported on every DoF (cost.py convention).
            return c, c.unsqueeze(-1).expand(B, D)
        raise ValueError(f"cost must return shape {(B, D)} or {(B,)}, got {tuple(c.shape)}")

    def _controls(self, P: Tensor, theta: Tensor | None) -> Tensor:
        """``U (B, H, D)`` from the optimiser's variable ``P = cumsum(V)`` (module docstring)."""
        V = torch.diff(P, dim=1, prepend=torch.zeros_like(P[:, :1]))
        return reparametrize_controls(V, self.limits, theta)

    def _initial_guess(self, x: Tensor) -> Tensor:
        B, D = x.shape
        U0 = self.U
        if U0.numel() == 0 and U0.shape[0] in (0, B) and U0.shape[-1] in (0, D):
            return x.new_zeros(B, self.horizon, D)
        if U0.shape != (B, self.horizon, D):
            raise ValueError(
                f"x has shape {tuple(x.shape)} but the controller holds U of shape "
                f"{tuple(U0.shape)}; call reset(batch_size={B}, num_dofs={D})"
            )
        return U0.to(dtype=x.dtype, device=x.device)

    def _solve(
        self, x: Tensor, targets: Tensor, generator: torch.Generator | None, theta: Tensor | None
    ) -> ControlResult:
        if not x.is_floating_point():
            raise ValueError(f"x must be a floating-point tensor, got {x.dtype}")
        B, D = x.shape
        c = self.cfg
        # Inputs may come from inference mode or carry a graph: use plain detached copies.
        with torch.inference_mode(False), torch.enable_grad():
            x = x.detach().clone()
            targets = targets.detach().to(x.dtype).clone()
            theta = None if theta is None else theta.detach().to(x.dtype).clone()
            U0 = self._initial_guess(x).detach().clone()
            P0 = inverse_reparametrize_controls(U0, self.limits, theta).cumsum(dim=1)
            per_dof = c.per_dof and not self._joint_cost(x, U0, targets)
            if c.hold_start:
                P0 = self._better_start(P0, x, targets, theta, per_dof)
            # Rows of the batched optimiser: (episode, DoF) problems of H variables when the
            # DoFs are independent (SPEC §1), else episodes of H·D variables.
            rows = (B, D, self.horizon) if per_dof else (B, self.horizon, D)

            def fun(X: Tensor) -> tuple[Tensor, Tensor]:
                leaf = X.detach().view(rows).requires_grad_(True)
                f = self._call("objective", leaf, x, targets, theta, per_dof)
                (grad,) = torch.autograd.grad(f.sum(), leaf)
                return f.detach().reshape(-1), grad.reshape(X.shape)

            if per_dof:
                start = P0.transpose(1, 2).reshape(B * D, self.horizon)
            else:
                start = P0.reshape(B, self.horizon * D)
            if c.optimizer == "lbfgs":
                res = batched_lbfgs(fun, start, c.max_iterations, c.tolerance_grad,
                                    c.tolerance_change, c.history_size,
                                    c.max_step if c.max_step > 0 else None,
                                    functools.partial(self._call, "two_loop"))
            elif c.optimizer == "adam":
                res = batched_adam(fun, start, c.max_iterations, c.learning_rate,
                                   c.tolerance_grad)
            else:
                res = self._torch_lbfgs(fun, start)
        with torch.no_grad():
            P = res.x.view(rows)
            U = self._controls(P.transpose(1, 2) if per_dof else P, theta)
            U = project_controls(U, self.limits, theta)
            _, cost, states = self.evaluate(x, U, targets)
            self.U = torch.cat([U[:, 1:], U[:, -1:]], dim=1)
            iters, evals = res.iterations.view(B, -1), res.evaluations.view(B, -1)
            return ControlResult(
                u=U[:, 0].clone(),
                U=U,
                cost=cost.clone(),
                predicted=states,
                iterations=iters.amax(1),
                grad_norm=res.grad.reshape(B, -1).norm(dim=-1),
                extras={
                    "function_evaluations": evals.amax(1),
                    "iterations_per_row": iters,
                },
            )

    def _objective(
        self, leaf: Tensor, x: Tensor, targets: Tensor, theta: Tensor | None, per_dof: bool
    ) -> Tensor:
        """Row objectives: ``(B, D)`` per-DoF costs for ``leaf (B, D, H)`` (``per_dof``), else
        ``(B,)`` per-episode objectives for ``leaf (B, H, D)``; ``leaf`` holds ``P``."""
        P = leaf.transpose(1, 2) if per_dof else leaf  # (B, H, D)
        objective, cost, _ = self.evaluate(x, self._controls(P, theta), targets)
        return cost if per_dof else objective

    def _call(self, name: str, *args: Any) -> Tensor:
        """Run ``_objective`` or ``_two_loop``, compiled when ``cfg.compile`` (one graph per
        input shape; one-time fallback to eager with a warning if compilation fails)."""
        eager = self._objective if name == "objective" else _two_loop
        if not self.cfg.compile or self._compile_failed:
            return eager(*args)
        try:
            fn = self._compiled.get(name)
            if fn is None:
                fn = self._compiled[name] = torch.compile(eager, dynamic=False)
            return fn(*args)
        except Exception as err:  # noqa: BLE001 - any compiler failure falls back once
            self._compile_failed = True
            self._compiled.clear()
            warnings.warn(
                f"GradientMPC: torch.compile failed ({type(err).__name__}: {err}); "
                "falling back to eager",
                RuntimeWarning,
                stacklevel=2,
            )
            return eager(*args)

    @property
    def compiled(self) -> bool:
        """True while the compiled path is in use (False after a fallback or compile=False)."""
        return self.cfg.compile and not self._compile_failed

    @torch.no_grad()
    def _better_start(
        self, P0: Tensor, x: Tensor, targets: Tensor, theta: Tensor | None, per_dof: bool
    ) -> Tensor:
        """Per row, the warm start ``P0 (B, H, D)`` or the hold start (``u = 0``), whichever
        costs less. A warm start can sit in a spurious local minimum at the increment limit
        (module docstring, non-convexity) and would keep the solver there step after step;
        holding the motor is the natural fallback (one extra rollout)."""
        zero = inverse_reparametrize_controls(torch.zeros_like(P0), self.limits, theta)
        P_hold = zero.cumsum(dim=1)
        J_warm = self.evaluate(x, self._controls(P0, theta), targets)
        J_hold = self.evaluate(x, self._controls(P_hold, theta), targets)
        if per_dof:
            use = (J_hold[1] < J_warm[1]).unsqueeze(1)  # (B, 1, D)
        else:
            use = (J_hold[0] < J_warm[0]).view(-1, 1, 1)  # (B, 1, 1)
        return torch.where(use, P_hold, P0)

    def _joint_cost(self, x: Tensor, U: Tensor, targets: Tensor) -> bool:
        """Whether the cost returns one joint ``(B,)`` value (checked once, on the first call)."""
        if self._cost_is_joint is None:
            with torch.no_grad():
                c = self.cost(self.rollout(x, U), U, targets)
            self._cost_is_joint = c.ndim == 1
        return self._cost_is_joint

    def _torch_lbfgs(self, fun: Objective, start: Tensor) -> BatchedOptimResult:
        """``torch.optim.LBFGS`` (strong Wolfe) on the summed costs of the whole batch."""
        c = self.cfg
        P = start.detach().clone().requires_grad_(True)
        opt = torch.optim.LBFGS(
            [P],
            lr=1.0,
            max_iter=c.max_iterations,
            tolerance_grad=c.tolerance_grad,
            tolerance_change=c.tolerance_change,
            history_size=c.history_size,
            line_search_fn="strong_wolfe",
        )

        def closure() -> Tensor:
            value, grad = fun(P)
            P.grad = grad.contiguous()
            return value.sum()

        opt.step(closure)
        state = opt.state[P]
        B = start.shape[0]
        value, grad = fun(P)
        iters = torch.full((B,), int(state.get("n_iter", 0)), dtype=torch.long,
                           device=start.device)
        evals = torch.full((B,), int(state.get("func_evals", 0)), dtype=torch.long,
                           device=start.device)
        return BatchedOptimResult(P.detach(), value, grad, iters, evals)
