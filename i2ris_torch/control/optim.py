"""Batched optimisers and the control reparametrisation of the gradient MPC.

Key symbols: ``B`` rows (independent problems), ``n`` variables per row, ``H`` horizon,
``D`` DoFs.

**Limits by reparametrisation** (``docs/method.md`` §6). Actuator limits (``docs/method.md``
§1) are kept by a smooth change of variables rather than by projection: L-BFGS and Adam are
unconstrained methods, clipping inside their iterations breaks the line search and the
curvature pairs, and clipping only at the end returns the projection of the unconstrained
optimum, which is not the constrained optimum. Instead (the sine transform MINUIT uses for
doubly bounded parameters)::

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
linear (the paper's increments are a few percent of ``a``).

**Batching.** :func:`batched_lbfgs` is a vectorised L-BFGS in which every row owns its
memory, its backtracking (Armijo) line search, its curvature test and its stopping test, so
a batched solve reproduces per-row solves (measured: equal costs to 1e-15 relative, equal
iteration counts). :func:`torch_lbfgs` runs ``torch.optim.LBFGS`` (strong-Wolfe line search)
on the sum of all rows: the gradient of the sum is every row's own gradient, but the step
length, the curvature pairs and the stopping test are shared, so the problems slow each
other down (measured on 4 episodes: 38–73 iterations alone, 142 together) and the result
agrees with per-row solves only to the solver tolerance (measured: 3e-6 relative); its
absolute curvature threshold (``y^T s > 1e-10``) also stalls it on the small costs of the
MPC problem. It is kept as the reference implementation. :func:`batched_adam` is vectorised
per row as well.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from ..config import ControlLimits

__all__ = [
    "BatchedOptimResult",
    "LBFGSState",
    "Objective",
    "PARALLEL_STEPS",
    "TrialObjective",
    "TrialValues",
    "batched_adam",
    "batched_lbfgs",
    "inverse_reparametrize_controls",
    "lbfgs_direction",
    "lbfgs_init",
    "parallel_lbfgs",
    "parallel_lbfgs_iterations",
    "reparametrize_controls",
    "torch_lbfgs",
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
#: ``X (B, T, n) -> (f (B, T), grad (B, T, n))``: ``T`` trial points per row at once.
TrialObjective = Callable[[Tensor], tuple[Tensor, Tensor]]
#: Values only of a :data:`TrialObjective`: ``X (B, T, n) -> f (B, T)``.
TrialValues = Callable[[Tensor], Tensor]
#: Row state of :func:`parallel_lbfgs_iterations`: ``(X (B, n), f (B,), g (B, n),
#: S (B, m, n), Y (B, m, n), rho (B, m), h0 (B, 1), active (B,) bool, iterations (B,),
#: evaluations (B,), small (B,))`` with ``small`` the count of consecutive iterations with a
#: relative cost change below the tolerance. A plain tuple of tensors, so that it passes in
#: and out of one compiled graph.
LBFGSState = tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor, Tensor,
                   Tensor, Tensor]
#: Trial steps of the parallel line search, as fractions of the first step: evaluated
#: together (one batched evaluation), the cheapest that satisfies Armijo is taken. 2 lets a
#: badly scaled first (steepest-descent) step grow; the tail reaches the 1e-3 t that the
#: sequential search reaches after ~4 interpolations (docs/method.md §6).
PARALLEL_STEPS = (2.0, 1.0, 0.5, 0.25, 0.1, 0.03, 0.01, 1e-3)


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
    """Feasible increments from unconstrained variables (the sine map, module docstring).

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
    # The plant clips the motor angle (docs/method.md §1): a theta outside the range acts
    # as the limit.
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


def lbfgs_direction(g: Tensor, S: Tensor, Y: Tensor, rho: Tensor, h0: Tensor) -> Tensor:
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
    frozen: Tensor | None = None,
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
        frozen: ``(B,)`` bool, rows that stay at their start (no iteration), or ``None``.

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
    two_loop = lbfgs_direction if direction is None else direction
    active = torch.isfinite(f) & (g.abs().amax(-1) > tolerance_grad)
    if frozen is not None:
        active = active & ~frozen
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


def lbfgs_init(
    x0: Tensor, f0: Tensor, g0: Tensor, history_size: int, tolerance_grad: float
) -> LBFGSState:
    """Initial :data:`LBFGSState` of ``B`` rows at ``x0 (B, n)`` with ``f0 (B,)``, ``g0 (B, n)``.

    A row starts active when its value is finite and its largest gradient entry is above
    ``tolerance_grad``; its memory is empty (``rho = 0``).
    """
    B, n = x0.shape
    S = x0.new_zeros(B, history_size, n)
    active = torch.isfinite(f0) & (g0.abs().amax(-1) > tolerance_grad)
    zeros = torch.zeros(B, dtype=torch.long, device=x0.device)
    return (x0, f0, g0, S, torch.zeros_like(S), x0.new_zeros(B, history_size),
            x0.new_ones(B, 1), active, zeros, zeros + 1, zeros.clone())  # no aliases: a
    # compiled graph guards on input aliasing and would recompile when they change


def parallel_lbfgs_iterations(
    fun: TrialObjective,
    state: LBFGSState,
    iterations: int,
    max_iterations: int,
    tolerance_grad: float = 1e-7,
    tolerance_change: float = 1e-9,
    max_step: float | None = None,
    steps: tuple[float, ...] = PARALLEL_STEPS,
    values: TrialValues | None = None,
) -> LBFGSState:
    """``iterations`` L-BFGS iterations of every active row, with a parallel line search.

    The same method as :func:`batched_lbfgs` (per-row memory, scale-free curvature test,
    steepest-descent restart, Armijo condition, trust region, stopping tests), with two
    changes that remove every host synchronisation, so that a block of iterations is one
    compiled graph (``docs/method.md`` §6 and §11: at these sizes the time is per-op and
    per-call overhead, not arithmetic):

    * the line search evaluates the value and gradient at all trial steps ``t0·steps``
      (``t0`` as in :func:`batched_lbfgs`, each capped by the trust region) in one batched
      call of ``fun`` and takes the cheapest Armijo point; sequential backtracking needed a
      call, and a host read, per trial;
    * a row that stops (converged, failed or out of iterations) keeps its state under a
      mask and is still evaluated, so that shapes never change. A row whose line search
      finds no Armijo point forgets its memory and retries from steepest descent; with no
      memory left it stops.

    Only the accepted point's gradient enters the update. With ``values`` (values only,
    no gradient) the trials are evaluated forward only and the gradient once, at the
    accepted point: the same iterates with about half the arithmetic (forward + backward
    at T = 8 points was what bounded a batch of 25 episodes, ``docs/method.md`` §6); without
    it, ``fun`` gives value and gradient at every trial in one call.

    Args:
        fun: ``X (B, T, n) -> (f (B, T), grad (B, T, n))``, rows independent.
        state: :data:`LBFGSState` from :func:`lbfgs_init` or an earlier call.
        iterations: iterations to run (unrolled in a compiled graph).
        max_iterations: iteration limit per row over all calls.
        tolerance_grad, tolerance_change, max_step: as in :func:`batched_lbfgs`.
        steps: trial fractions of the first step.
        values: ``X (B, T, n) -> f (B, T)``, the values of ``fun``, or ``None``.

    Returns:
        the new :data:`LBFGSState`; ``evaluations`` counts trial points.
    """
    X, f, g, S, Y, rho, h0, active, iters, evals, small = state
    tiny = torch.finfo(X.dtype).tiny
    eps = torch.finfo(X.dtype).eps
    ftol = max(tolerance_change, eps)
    fractions = torch.tensor(steps, dtype=X.dtype, device=X.device)  # (T,)
    T = fractions.shape[0]
    for _ in range(iterations):
        d = lbfgs_direction(g, S, Y, rho, h0)
        gtd = (g * d).sum(-1)
        restart = ~(gtd < 0)  # not a descent direction (or NaN): steepest descent
        rho = torch.where(restart.unsqueeze(-1), torch.zeros_like(rho), rho)
        h0 = torch.where(restart.unsqueeze(-1), torch.ones_like(h0), h0)
        d = torch.where(restart.unsqueeze(-1), -g, d)
        gtd = (g * d).sum(-1)
        has_memory = rho[:, -1] > 0
        first = (1.0 / g.abs().sum(-1).clamp_min(tiny)).clamp(max=1.0)
        t0 = torch.where(has_memory, torch.ones_like(first), first)  # (B,)
        t = t0.unsqueeze(-1) * fractions  # (B, T)
        if max_step is not None:
            cap = max_step / d.abs().amax(-1).clamp_min(tiny)
            t = torch.minimum(t, cap.unsqueeze(-1))
        Xt = X.unsqueeze(1) + t.unsqueeze(-1) * d.unsqueeze(1)  # (B, T, n)
        if values is None:
            ft, gt = fun(Xt)
        else:
            ft = values(Xt)
        ok = torch.isfinite(ft) & (ft <= f.unsqueeze(-1) + _ARMIJO * t * gtd.unsqueeze(-1))
        score = torch.where(ok, ft, torch.full_like(ft, float("inf")))
        best = score.argmin(-1, keepdim=True)  # (B, 1)
        accepted = active & ok.any(-1)
        pick = best.unsqueeze(-1).expand(-1, 1, X.shape[1])
        Xn = torch.where(accepted.unsqueeze(-1), Xt.gather(1, pick).squeeze(1), X)
        fn = torch.where(accepted, ft.gather(1, best).squeeze(1), f)
        if values is None:
            g_best = gt.gather(1, pick).squeeze(1)
        else:
            g_best = fun(Xn.unsqueeze(1))[1].squeeze(1)
        gn = torch.where(accepted.unsqueeze(-1), g_best, g)
        evals = evals + T * active.long()

        s, y = Xn - X, gn - g
        ys = (s * y).sum(-1)
        store = (accepted & (ys > eps * s.norm(dim=-1) * y.norm(dim=-1))).unsqueeze(-1)
        S = torch.where(store.unsqueeze(-1), torch.cat([S[:, 1:], s.unsqueeze(1)], 1), S)
        Y = torch.where(store.unsqueeze(-1), torch.cat([Y[:, 1:], y.unsqueeze(1)], 1), Y)
        safe_ys = torch.where(store.squeeze(-1), ys, torch.ones_like(ys))
        rho = torch.where(store, torch.cat([rho[:, 1:], (1.0 / safe_ys).unsqueeze(1)], 1), rho)
        yy = (y * y).sum(-1).clamp_min(tiny)
        h0 = torch.where(store, (ys / yy).unsqueeze(-1), h0)
        # A failed line search: forget the memory and retry from steepest descent once.
        failed = active & ~accepted
        rho = torch.where(failed.unsqueeze(-1), torch.zeros_like(rho), rho)
        h0 = torch.where(failed.unsqueeze(-1), torch.ones_like(h0), h0)

        iters = iters + active.long()
        # The cost-change test must hold twice in a row: the cheapest trial of one iteration
        # can be a short step, and one such step stopped rows early (measured: 7e-9 relative
        # above the optimum with 40 variables, where the gradient was still 5e-6). "In a
        # row" counts accepted steps only: a failed search between them changes nothing,
        # and resetting the count there let a row at its rounding floor alternate between
        # a failed L-BFGS step and an accepted steepest-descent step of zero cost change
        # until the iteration limit (measured: 100 iterations where 20 had converged).
        small = torch.where(accepted, torch.where((f - fn).abs() <= ftol * f.abs(), small + 1,
                                                  torch.zeros_like(small)), small)
        converged = (
            (gn.abs().amax(-1) <= tolerance_grad)
            | (small >= 2)
            | (s.abs().amax(-1) <= tolerance_change)
        )
        active = (
            ((accepted & ~converged) | (failed & has_memory))
            & (iters < max_iterations)
        )
        X, f, g = Xn, fn, gn
    return X, f, g, S, Y, rho, h0, active, iters, evals, small


def parallel_lbfgs(
    fun: TrialObjective,
    x0: Tensor,
    max_iterations: int,
    tolerance_grad: float = 1e-7,
    tolerance_change: float = 1e-9,
    history_size: int = 10,
    max_step: float | None = None,
    *,
    start: tuple[Tensor, Tensor] | None = None,
    block: Callable[[LBFGSState], LBFGSState] | None = None,
    iterations_per_call: int = 1,
    values: TrialValues | None = None,
    frozen: Tensor | None = None,
) -> BatchedOptimResult:
    """Minimise ``B`` independent problems by L-BFGS with a parallel line search.

    Drives :func:`parallel_lbfgs_iterations` in blocks of ``iterations_per_call``, with one
    host read (whether any row is still active) per block.

    Args:
        fun: ``X (B, T, n) -> (f (B, T), grad (B, T, n))``, rows independent.
        x0: ``(B, n)`` starting points.
        max_iterations, tolerance_grad, tolerance_change, history_size, max_step: as in
            :func:`batched_lbfgs`.
        start: ``(f (B,), grad (B, n))`` at ``x0`` when the caller has them, else ``None``.
        block: replacement for one block with the signature ``state -> state`` (e.g. a
            compiled graph of :func:`parallel_lbfgs_iterations`), or ``None``.
        iterations_per_call: iterations per block.
        values: values-only trials, see :func:`parallel_lbfgs_iterations` (unused with
            ``block``, which evaluates its own trials).
        frozen: ``(B,)`` bool, rows that start stopped (they keep ``x0``), or ``None``.

    Returns:
        :class:`BatchedOptimResult`.
    """
    X = x0.detach()
    if start is None:
        f0, g0 = fun(X.unsqueeze(1))
        start = (f0.squeeze(1), g0.squeeze(1))
    state = lbfgs_init(X, start[0], start[1], history_size, tolerance_grad)
    if frozen is not None:
        state = (*state[:7], state[7] & ~frozen, *state[8:])

    def run(st: LBFGSState) -> LBFGSState:
        return parallel_lbfgs_iterations(fun, st, iterations_per_call, max_iterations,
                                         tolerance_grad, tolerance_change, max_step,
                                         values=values)

    step = run if block is None else block
    while bool(state[7].any()):
        state = step(state)
    X, f, g, *_, iters, evals, _ = state
    return BatchedOptimResult(X, f, g, iters, evals)


def batched_adam(
    fun: Objective,
    x0: Tensor,
    max_iterations: int,
    learning_rate: float,
    tolerance_grad: float = 1e-7,
    betas: tuple[float, float] = (0.9, 0.999),
    eps: float = 1e-8,
    frozen: Tensor | None = None,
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
        frozen: ``(B,)`` bool, rows that stay at their start, or ``None``.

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
    active = torch.isfinite(f) if frozen is None else torch.isfinite(f) & ~frozen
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


def torch_lbfgs(
    fun: Objective,
    x0: Tensor,
    max_iterations: int,
    tolerance_grad: float = 1e-7,
    tolerance_change: float = 1e-9,
    history_size: int = 10,
) -> BatchedOptimResult:
    """``torch.optim.LBFGS`` (strong-Wolfe line search) on the sum of all rows' objectives.

    The reference implementation: the gradient of the sum is every row's own gradient, but
    the step length, the curvature pairs and the stopping test are shared by all rows, so
    ``iterations`` and ``evaluations`` are the same for every row.

    Args:
        fun: ``X (B, n) -> (f (B,), grad (B, n))``, rows independent.
        x0: ``(B, n)`` starting points.
        max_iterations, tolerance_grad, tolerance_change, history_size: passed to
            ``torch.optim.LBFGS``.

    Returns:
        :class:`BatchedOptimResult`.
    """
    P = x0.detach().clone().requires_grad_(True)
    opt = torch.optim.LBFGS(
        [P],
        lr=1.0,
        max_iter=max_iterations,
        tolerance_grad=tolerance_grad,
        tolerance_change=tolerance_change,
        history_size=history_size,
        line_search_fn="strong_wolfe",
    )

    def closure() -> Tensor:
        value, grad = fun(P)
        # A row with a non-finite objective would make the summed loss non-finite and send
        # the shared line search, and so every other row, off to 1e18: it counts as flat
        # (value and gradient 0) and never moves. Finite rows are unchanged.
        ok = torch.isfinite(value)
        P.grad = torch.where(ok[:, None] & torch.isfinite(grad), grad, 0.0).contiguous()
        return torch.where(ok, value, 0.0).sum()

    opt.step(closure)
    state = opt.state[P]
    B = x0.shape[0]
    X = P.detach()
    value, grad = fun(X)
    # Rows whose end point is not finite keep their start, as the batched solvers never
    # accept a non-finite point.
    bad = ~(torch.isfinite(value) & torch.isfinite(X).all(-1))
    if bad.any():
        X = torch.where(bad[:, None], x0.detach(), X)
        value, grad = fun(X)
    iters = torch.full((B,), int(state.get("n_iter", 0)), dtype=torch.long, device=x0.device)
    evals = torch.full((B,), int(state.get("func_evals", 0)), dtype=torch.long,
                       device=x0.device)
    return BatchedOptimResult(X, value, grad, iters, evals)
