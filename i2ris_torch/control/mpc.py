"""Gradient-based MPC baseline: the paper's "conventional MPC" (``docs/method.md`` §6).

Key symbols::

    B  episodes in a batch     H  horizon     D  degrees of freedom     n = H·D

Each control step minimises the same cost as MPPI (``docs/method.md`` §5) over the whole
control sequence ``U (B, H, D)`` by backpropagating through the differentiable dynamics model
(the adaptive RBF identifier, a frozen copy of it, or any module with ``model(x, u) ->
x_next``), with L-BFGS (the default) or Adam (:mod:`.optim`), warm-started from the shifted
previous solution. Actuator limits are kept by the sine reparametrisation of :mod:`.optim`;
the result still passes through :func:`~.base.project_controls` as a final guard (a no-op up
to rounding).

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
``D`` DoFs when the cost is per DoF (``docs/method.md`` §1; ``MPCConfig.per_dof``): every
such problem is one row of the batched optimiser, so a batched solve reproduces
per-episode solves and ``iterations`` is per episode (the largest over its DoFs). Splitting
the DoFs cut the iterations of a 50-step closed loop from 48 to 33 on average.
``optimizer="torch_lbfgs"`` (``torch.optim.LBFGS`` on the summed costs) is the reference.

**Parallel line search** (``MPCConfig.parallel_line_search``, the default for ``lbfgs``).
At B = 1, H = 20 one iteration moves a few hundred numbers, so its time is per-op and
per-call overhead (``docs/method.md`` §11): the sequential solver spent ~1.5 ms per iteration
compiled, most of it in Python, autograd and host reads between tiny graphs. The parallel
path (:func:`.optim.parallel_lbfgs_iterations`) evaluates all trial steps of the line search
as the sample dim of one rollout, with the gradient from ``torch.func.grad_and_value`` in the
same graph, and keeps stopped rows under masks; a solve is one start graph (warm/hold start
and first gradient), one graph per ``iterations_per_call`` iterations with one host read
each, and one finish graph.

**Motor range** (``theta`` given; ``docs/method.md`` §6). Every solve first minimises the
relaxation without the motor range (``u = a·sin(v)``, the increment limit only). A local
minimum of the relaxation whose running angles stay inside the range is a local minimum of
the constrained problem (its feasible set is a subset), and is kept. Only the problems
whose relaxed solution leaves the range (or whose value is not finite) are solved again
with the exact map (the bounds of step ``j`` follow the running angle) twice, from the warm
or hold start and from the relaxed solution clipped onto the range as the plant clips it, and
keep the cheaper end point: neither start is better on every problem of this non-convex cost.
Started inside ``max_increment`` of the range, the exact map alone crawled where the optimum
leaves it:
``d theta_{j+1} / d theta_j = (1 - sin v_j) / 2`` there, so an early variable barely moves the
later angles and the cumulative-sum preconditioner no longer fits (660x the optimal cost after
100 iterations on a linear plant, measured before this order of passes).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..config import ControlLimits, MPCConfig
from ..types import ControlResult, require_tensor
from .base import (
    ControllerBase,
    GeneratorLike,
    Solution,
    check_cost_value,
    project_controls,
    running_sum,
    shift_warm_start,
)
from .compiled import CompiledFunction, canonical_strides
from .cost import QuadraticCost
from .optim import (
    BatchedOptimResult,
    LBFGSState,
    Objective,
    batched_adam,
    batched_lbfgs,
    inverse_reparametrize_controls,
    lbfgs_direction,
    parallel_lbfgs,
    parallel_lbfgs_iterations,
    reparametrize_controls,
    torch_lbfgs,
)

__all__ = ["GradientMPC"]


def _cheaper(a: BatchedOptimResult, b: BatchedOptimResult) -> BatchedOptimResult:
    """Per row the end point of ``a`` or ``b``, whichever has the lower finite value (``a``
    on ties), with the iterations and evaluations of both."""
    use_b = torch.isfinite(b.value) & ~(a.value <= b.value)  # a NaN value of a loses
    rows = use_b.unsqueeze(-1)
    return BatchedOptimResult(
        torch.where(rows, b.x, a.x), torch.where(use_b, b.value, a.value),
        torch.where(rows, b.grad, a.grad), a.iterations + b.iterations,
        a.evaluations + b.evaluations)


def _merge(first: BatchedOptimResult, second: BatchedOptimResult, start: Tensor,
           keep: Tensor) -> BatchedOptimResult:
    """The passes of a solve with ``theta`` (module docstring, motor range) as one result:
    rows in ``keep (R,)`` are the relaxation's solution, at ``start (R, n)`` in the exact map,
    with the relaxation's gradient and counts; the others the exact map's ``second``, with
    the iterations and evaluations of every pass."""
    rows = keep.unsqueeze(-1)
    zero = torch.zeros_like(second.iterations)
    return BatchedOptimResult(
        torch.where(rows, start, second.x),
        torch.where(keep, first.value, second.value),
        torch.where(rows, first.grad, second.grad),
        first.iterations + torch.where(keep, zero, second.iterations),
        first.evaluations + torch.where(keep, zero, second.evaluations),
    )


def _exact_rows(keep: Tensor | None, per_row: Tensor) -> Tensor:
    """``extras["exact_map_rows"]`` in the shape of ``per_row`` (``(B, D)`` or ``(B, 1)``):
    the rows not in ``keep (R,)``, which the exact map solved again; none without ``theta``
    (``keep`` None)."""
    if keep is None:
        return torch.zeros(per_row.shape, dtype=torch.bool, device=per_row.device)
    return (~keep).view(per_row.shape)


def _increments(P: Tensor, dim: int) -> Tensor:
    """``V = diff(P)`` along ``dim`` with ``V_0 = P_0`` (the inverse of ``cumsum``), written
    as ``P - where(k > 0, roll(P, 1), 0)``: the same values and gradients as ``diff(P,
    prepend=0)``, bit for bit, without its index-conditional load.

    Compiled on CPU, the backward of ``diff(P, prepend=0)`` (``k >= 1 ? .. : 0``) becomes a
    masked load in a tail loop over the ``D`` DoFs that reads a whole vector, past the end
    of its buffer (``docs/method.md`` §11, trap 15). The lanes past the data are never
    stored, but they pass through the vector ``cos`` and can move the valid lanes by an ulp,
    so a solve depended on the bytes next to its buffers: in ``realistic.yaml``'s first MPC
    step the last episode of the batch of 85 got 5 distinct ``u`` in 5 fresh processes with
    ``diff``, and one ``u`` in 11 with this form. Every graph of the solver uses it.
    """
    H = P.shape[dim]
    later = (torch.arange(H, device=P.device) > 0).view(H, *([1] * (P.ndim - dim - 1)))
    return P - torch.where(later, torch.roll(P, 1, dims=dim), torch.zeros((), dtype=P.dtype,
                                                                          device=P.device))


class GradientMPC(ControllerBase):
    """Gradient-based MPC over the control sequence ``U (B, H, D)`` (``docs/method.md`` §6).

    Args:
        dynamics: differentiable model ``dynamics(x, u) -> x_next`` for ``(B, D)`` inputs, e.g.
            the adaptive ``RBFIdentifier`` or a frozen copy of it (non-adaptive MPC).
        cfg: optimiser, iteration and tolerance settings.
        cost: ``cost(states, controls, targets) -> (B, D)`` per DoF or ``(B,)`` joint
            (``(B, H, D)`` inputs); default the paper's :class:`QuadraticCost`.
        limits: actuator limits (default :class:`~i2ris_torch.config.ControlLimits`; the
            run's ``RunConfig.limits``).

    Buffers:
        U: ``(B, H, D)`` initial guess of the next call: the previous solution shifted left
            one step with its last increment repeated (zeros after :meth:`reset`; empty
            before, and then sized by the first call).

    ``forward(x, target, generator=None, theta=None)`` returns a
    :class:`~i2ris_torch.types.ControlResult` with ``iterations (B,)`` (the largest over the
    episode's rows, each row's count summed over the passes of a solve with ``theta``),
    ``grad_norm (B,)`` (Euclidean norm of the gradient with respect to the optimiser's
    variable ``P``, which is 0 at the optimum even where a limit is active; with ``theta``, of
    each row in the map its result came from), ``extras["function_evaluations"] (B,)``,
    ``extras["iterations_per_row"]`` and ``extras["exact_map_rows"]``, both ``(B, D)`` per
    (episode, DoF) row or ``(B, 1)`` for a joint cost: each row's iterations and whether its
    relaxed solution left the motor range (or was not finite), so that it was solved again
    with the exact map (always False without ``theta``). The model is never changed:
    gradients are taken with ``torch.autograd.grad`` with respect to the decision variable
    only, so no ``.grad`` is written to the model's parameters and no graph outlives a call.
    Works under an outer ``torch.no_grad()`` or ``torch.inference_mode()``; returned tensors
    are detached.
    Where the model or the cost is NaN or inf at every point a solver tries, that problem
    keeps its start sequence (the shifted warm start, or hold) and its ``cost`` is NaN:
    nothing raises mid-run and no NaN control is returned, like MPPI's ``all_invalid``
    fallback; check ``torch.isfinite(result.cost)`` where a model may diverge. Where the
    cost is finite but its gradient is not (a model with an infinite derivative at the
    start, e.g. ``sqrt(|u|)`` at ``u = 0``), no solver step is defined: the problem also
    keeps its start, with a NaN ``grad_norm``, the flag to check there (and 0 iterations,
    except with ``torch_lbfgs``, which counts one iteration number for the whole batch).
    With ``cfg.compile`` the start, iteration-block and finish graphs of the parallel line
    search (or, with ``parallel_line_search=False``, the objective-and-gradient evaluation
    and the L-BFGS direction) run through :class:`~.compiled.CompiledFunction` (plain
    ``torch.compile`` settings).
    """

    def __init__(
        self,
        dynamics: nn.Module,
        cfg: MPCConfig | None = None,
        cost: nn.Module | None = None,
        *,
        limits: ControlLimits | None = None,
    ) -> None:
        cfg = MPCConfig() if cfg is None else cfg
        if not isinstance(cfg, MPCConfig):
            raise ValueError(f"cfg must be an MPCConfig, got {type(cfg).__name__}")
        limits = ControlLimits() if limits is None else limits
        super().__init__(dynamics, QuadraticCost() if cost is None else cost, cfg.horizon, limits)
        self.cfg = cfg
        self._cost_is_joint: bool | None = None
        self._differentiable_id: int | None = None  # id() of the dynamics last checked
        # One on/off state and one compile mode for all graphs (they fall back to eager
        # together, with one warning).
        # Stack buffers (docs/method.md §5): the B = 1 solve took 0.45x the time; a batch's
        # iteration block is too large for the stack and keeps heap buffers (not pooled: the
        # pool made the B = 1 solve 1.14x slower).
        self._objective_fn = CompiledFunction(self._objective, "GradientMPC", enabled=cfg.compile,
                                              mode=cfg.compile_mode, fast_tanh=cfg.fast_tanh,
                                              stack_buffers=True)
        one = self._objective_fn
        self._direction_fn = CompiledFunction(lbfgs_direction, "GradientMPC", share_with=one)
        # The parallel-line-search path (docs/method.md §6): start, blocks of iterations and
        # finish, each one graph.
        self._start_fn = CompiledFunction(self._parallel_start, "GradientMPC", share_with=one)
        self._block_fn = CompiledFunction(self._parallel_block, "GradientMPC", share_with=one)
        self._finish_fn = CompiledFunction(self._parallel_finish, "GradientMPC", share_with=one)

    @property
    def compiled(self) -> bool:
        """True while the compiled path is in use (False after a fallback or compile=False)."""
        return self._objective_fn.compiled  # shared with the direction's

    def warm_start(self, U: Tensor) -> None:
        """Set the initial guess of the next call.

        Args:
            U: ``(B, H, D)`` increments [rad]; kept inside the limits at the next call.
        """
        require_tensor("U", U)
        if U.ndim != 3 or U.shape[1] != self.horizon:
            raise ValueError(f"U must have shape (B, H={self.horizon}, D), got {tuple(U.shape)}")
        if not torch.isfinite(U).all():
            raise ValueError("U contains NaN or inf")
        self.U = U.detach().clone()

    def extra_repr(self) -> str:
        """Horizon, optimiser and its stopping settings."""
        c = self.cfg
        return (
            f"horizon={c.horizon}, optimizer={c.optimizer!r}, max_iterations={c.max_iterations}, "
            f"tolerance_grad={c.tolerance_grad}, tolerance_change={c.tolerance_change}"
        )

    def _controls(self, P: Tensor, theta: Tensor | None, exact: bool = True) -> Tensor:
        """``U (B, H, D)`` from the optimiser's variable ``P = cumsum(V)`` (module docstring):
        the exact motor-range map at ``theta``, or the relaxation (``exact`` False or no
        ``theta``)."""
        return reparametrize_controls(_increments(P, 1), self.limits,
                                      theta if exact else None)

    def _solve(
        self, x: Tensor, target: Tensor, generator: GeneratorLike, theta: Tensor | None
    ) -> Solution:
        """Minimise every episode's (or every episode and DoF's) cost; ``generator`` unused."""
        self._check_differentiable(x)
        if self.cfg.optimizer == "lbfgs" and self.cfg.parallel_line_search:
            return self._solve_parallel(x, target, theta)
        B, D = x.shape
        # Inputs may come from inference mode or carry a graph: use plain detached copies.
        with torch.inference_mode(False), torch.enable_grad():
            x = x.detach().clone()
            targets = self.expand_target(x, target.detach().to(x.dtype)).clone()
            theta = None if theta is None else theta.detach().to(x.dtype).clone()
            U0 = self._nominal(x).detach().clone()
            per_dof = self.cfg.per_dof and not self._joint_cost(x, U0, targets)
            # The relaxation first, then the exact map where its solution leaves the motor
            # range (module docstring, motor range).
            X0 = self._better_start(U0, x, targets, theta, per_dof, False)
            res = self._optimise(self._row_objective(x, targets, theta, per_dof, False), X0)
            relaxed = True
            keep = None
            if theta is not None:
                keep = self._feasible(res.x, theta, per_dof) & torch.isfinite(res.value)
                if not bool(keep.all()):
                    fun = self._row_objective(x, targets, theta, per_dof, True)
                    Xa = self._better_start(U0, x, targets, theta, per_dof)
                    Xb = self._better_start(U0, x, targets, theta, per_dof, True, res.x, keep)
                    res2 = _cheaper(self._optimise(fun, Xa, frozen=keep),
                                    self._optimise(fun, Xb, frozen=keep))
                    res = _merge(res, res2, Xb, keep)
                    relaxed = False
        with torch.no_grad():
            P = self._from_rows(res.x.unsqueeze(1), B, D, per_dof)[:, 0]
            U = project_controls(self._controls(P, theta, not relaxed), self.limits, theta)
            _, cost, states = self.evaluate(x, U, targets)
            iters, evals = res.iterations.view(B, -1), res.evaluations.view(B, -1)
            result = ControlResult(
                u=U[:, 0].clone(),
                U=U,
                cost=cost.clone(),
                predicted=states,
                iterations=iters.amax(1),
                grad_norm=res.grad.reshape(B, -1).norm(dim=-1),
                extras={
                    "function_evaluations": evals.amax(1),
                    "iterations_per_row": iters,
                    "exact_map_rows": _exact_rows(keep, iters),
                },
            )
            return result, {"U": shift_warm_start(U)}, None

    def _check_differentiable(self, x: Tensor) -> None:
        """Raise a ``TypeError`` if the dynamics' states do not depend on ``u`` through
        autograd (a model under ``no_grad``, one that detaches or leaves torch): every
        gradient would be 0 and the solver would return its start as the optimum. One
        probe per dynamics object (a one-step call on ``(B, 1, D)`` and its gradient)."""
        dyn = self.dynamics
        if self._differentiable_id == id(dyn):
            return
        with torch.inference_mode(False), torch.enable_grad():
            u = torch.zeros(x.shape[0], 1, x.shape[1], dtype=x.dtype, device=x.device,
                            requires_grad=True)
            out = dyn(x.detach().clone().unsqueeze(1), u)
            grad = None
            if isinstance(out, Tensor) and out.requires_grad:
                (grad,) = torch.autograd.grad(out.sum(), u, allow_unused=True)
        if grad is None:
            raise TypeError(
                f"GradientMPC: dynamics(x, u) of {type(dyn).__name__} returned states that do "
                "not depend on u through autograd (a forward under torch.no_grad, .detach() "
                "or numpy); the gradient MPC needs a differentiable model, MPPI does not")
        self._differentiable_id = id(dyn)

    def _row_objective(
        self, x: Tensor, targets: Tensor, theta: Tensor | None, per_dof: bool, exact: bool
    ) -> Objective:
        """``X (R, n) -> (f (R,), grad (R, n))`` of the rows, on the exact map or the
        relaxation (:meth:`_controls`)."""
        B, D = x.shape
        shape = (B, D, self.horizon) if per_dof else (B, self.horizon, D)

        def fun(X: Tensor) -> tuple[Tensor, Tensor]:
            leaf = X.detach().view(shape).requires_grad_(True)
            f = self._objective_fn(leaf, x, targets, theta, per_dof, exact)
            (grad,) = torch.autograd.grad(f.sum(), leaf)
            return f.detach().reshape(-1), grad.reshape(X.shape)

        return fun

    # ----------------------------------------------------------------------------------
    # Parallel line search: the whole solve in three kinds of graph (docs/method.md §6, §11)
    # ----------------------------------------------------------------------------------

    def _solve_parallel(self, x: Tensor, target: Tensor, theta: Tensor | None) -> Solution:
        """L-BFGS with the parallel line search of :func:`.optim.parallel_lbfgs_iterations`.

        One start graph (warm/hold start, first value and gradient), ``~iterations /
        iterations_per_call`` block graphs with one host read each, one finish graph
        (controls, projection, cost, prediction, warm start, per-episode statistics); with
        ``theta``, two more starts and their blocks for the problems whose relaxed solution
        left the motor range (module docstring).
        """
        c = self.cfg
        # torch.func.grad differentiates whatever the outer grad mode (it is a function
        # transform), and under no_grad nothing else records a graph, e.g. through a model
        # with learnable parameters; inference-mode inputs are copied out of that mode.
        with torch.inference_mode(False), torch.no_grad():
            x = canonical_strides(x.detach().clone())
            targets = self.expand_target(x, target.detach().to(x.dtype)).contiguous()
            if theta is not None:
                theta = canonical_strides(theta.detach().to(x.dtype).clone())
            U0 = canonical_strides(self._nominal(x).detach().clone())
            per_dof = c.per_dof and not self._joint_cost(x, U0, targets)

            def solve(start: tuple[Tensor, ...], exact: bool,
                      frozen: Tensor | None = None) -> tuple[BatchedOptimResult, Tensor | None]:
                """L-BFGS on the exact map or the relaxation from ``start = (X, f, g)``; on the
                relaxation with ``theta``, also the rows whose last iterate keeps the motor
                range."""
                flags: list[Tensor] = []

                def block(state: LBFGSState) -> LBFGSState:
                    # Outputs of a graph come back with arbitrary strides on size-1 dims; a
                    # graph compiled with dynamic=False would recompile for them.
                    st = tuple(canonical_strides(t) for t in state)
                    *new, inside = self._block_fn(*st, x, targets, theta, per_dof, exact)
                    flags.append(inside)
                    return tuple(new)

                def trials(Xt: Tensor) -> tuple[Tensor, Tensor]:
                    return self._trial_value_and_grad(Xt, x, targets, theta, per_dof, exact)

                X, f, g = start
                res = parallel_lbfgs(trials, X, c.max_iterations, c.tolerance_grad,
                                     c.tolerance_change, c.history_size,
                                     c.max_step if c.max_step > 0 else None, start=(f, g),
                                     block=block, iterations_per_call=c.iterations_per_call,
                                     frozen=frozen)
                if theta is None or exact:
                    return res, None
                # The last block's flags are its last iterate's, which is the result.
                return res, flags[-1] if flags else self._feasible(res.x, theta, per_dof)

            res, keep = solve(self._start_fn(U0, x, targets, None, per_dof), False)
            relaxed = theta is not None
            if keep is not None:
                keep = keep & torch.isfinite(res.value)
                if not bool(keep.all()):
                    held = solve(self._start_fn(U0, x, targets, theta, per_dof), True, keep)[0]
                    start = self._start_fn(U0, x, targets, theta, per_dof, True, res.x, keep)
                    clipped = solve(start, True, keep)[0]
                    res = _merge(res, _cheaper(held, clipped), start[0], keep)
                    relaxed = False
            out = self._finish_fn(canonical_strides(res.x), canonical_strides(res.grad),
                                  res.iterations, res.evaluations, x, targets, theta, per_dof,
                                  relaxed)
        U, cost, states, warm, iters, evals, grad_norm, per_row = out
        result = ControlResult(
            u=U[:, 0],
            U=U,
            cost=cost,
            predicted=states,
            iterations=iters,
            grad_norm=grad_norm,
            extras={"function_evaluations": evals, "iterations_per_row": per_row,
                    "exact_map_rows": _exact_rows(keep, per_row)},
        )
        return result, {"U": warm}, None

    def _to_rows(self, P: Tensor, per_dof: bool) -> Tensor:
        """``P (B, T, H, D)`` as the optimiser's rows ``(B·D, T, H)`` or ``(B, T, H·D)``."""
        B, T, H, D = P.shape
        if per_dof:
            return P.permute(0, 3, 1, 2).reshape(B * D, T, H)
        return P.reshape(B, T, H * D)

    def _from_rows(self, Xt: Tensor, B: int, D: int, per_dof: bool) -> Tensor:
        """Rows ``(R, T, n)`` back to ``P (B, T, H, D)`` (the inverse of :meth:`_to_rows`)."""
        T, H = Xt.shape[1], self.horizon
        if per_dof:
            return Xt.reshape(B, D, T, H).permute(0, 2, 3, 1)
        return Xt.reshape(B, T, H, D)

    def _feasible(self, X: Tensor, theta: Tensor, per_dof: bool) -> Tensor:
        """``(R,)`` bool: whether row ``X (R, n)`` of the relaxation (``u = a·sin v``) keeps
        every running angle ``theta + cumsum(u)`` inside the motor range."""
        lim = self.limits
        B, D = theta.shape
        U = self._controls(self._from_rows(X.unsqueeze(1), B, D, per_dof)[:, 0], theta, False)
        angle = theta.clamp(lim.motor_min, lim.motor_max).unsqueeze(1) + running_sum(U, 1)
        inside = ((angle >= lim.motor_min) & (angle <= lim.motor_max)).all(1)  # (B, D)
        return inside.reshape(-1) if per_dof else inside.all(-1)

    def _trial_controls(self, P: Tensor, theta: Tensor | None, exact: bool = True) -> Tensor:
        """Increments ``U (B, T, H, D)`` of ``T`` trial points ``P (B, T, H, D)`` (the map as
        in :meth:`_controls`)."""
        B, T, H, D = P.shape
        V = _increments(P, 2)
        if theta is None or not exact:
            return reparametrize_controls(V, self.limits, None)
        # The motor-range map runs along H per sequence: fold the trials into the batch.
        flat = reparametrize_controls(V.reshape(B * T, H, D), self.limits,
                                      theta.repeat_interleave(T, dim=0))
        return flat.view(B, T, H, D)

    def _row_values(
        self, Xt: Tensor, x: Tensor, targets: Tensor, theta: Tensor | None, per_dof: bool,
        exact: bool = True,
    ) -> Tensor:
        """Objective ``(R, T)`` of every row at ``T`` trial points ``Xt (R, T, n)``."""
        B, D = x.shape
        P = self._from_rows(Xt, B, D, per_dof)
        U = self._trial_controls(P, theta, exact)
        # The trials are the sample dim M of the rollout (B, M, H, D): one rollout for all.
        objective, cost, _ = self.evaluate(x, U, targets.unsqueeze(1))
        if per_dof:
            return cost.permute(0, 2, 1).reshape(B * D, -1)
        return objective

    def _trial_value_and_grad(
        self, Xt: Tensor, x: Tensor, targets: Tensor, theta: Tensor | None, per_dof: bool,
        exact: bool = True,
    ) -> tuple[Tensor, Tensor]:
        """Values ``(R, T)`` and gradients ``(R, T, n)`` at trial points ``Xt (R, T, n)``.

        ``torch.func.grad_and_value`` differentiates with respect to ``Xt`` only (no
        ``.grad`` reaches the model) and traces into the same graph as the rest of the
        iteration (eagerly, ``torch.autograd.grad`` with respect to ``Xt`` only); rows and
        trials are independent, so the gradient of the sum is every trial's own gradient.
        """
        if not torch.compiler.is_compiling():
            # Eager: the autograd engine costs about half of torch.func's per-op wrapping.
            with torch.enable_grad():
                leaf = Xt.detach().requires_grad_(True)
                f = self._row_values(leaf, x, targets, theta, per_dof, exact)
                (grad,) = torch.autograd.grad(f.sum(), leaf)
            return f.detach(), grad

        def total(X: Tensor) -> tuple[Tensor, Tensor]:
            f = self._row_values(X, x, targets, theta, per_dof, exact)
            return f.sum(), f

        grad, (_, f) = torch.func.grad_and_value(total, has_aux=True)(Xt)
        return f, grad

    def _start_points(
        self, U0: Tensor, theta: Tensor | None, per_dof: bool, exact: bool = True,
        relaxed: Tensor | None = None, keep: Tensor | None = None,
    ) -> Tensor:
        """Candidate starts as rows ``(R, C, n)`` in the map of :meth:`_controls`: the warm start
        ``U0 (B, H, D)`` and the hold start ``u = 0`` (with ``hold_start``); or, with
        ``relaxed`` (rows ``(R, n)`` of the relaxation's solution) and ``keep``, only that
        solution clipped onto the motor range. Rows in ``keep (R,)`` are feasible as they are
        and are mapped without the warm-start margin, so that the exact map gives back their
        increments."""
        lim = self.limits
        if relaxed is not None and theta is not None and keep is not None:
            B, D = theta.shape
            P = self._from_rows(relaxed.unsqueeze(1), B, D, per_dof)[:, 0]
            U = project_controls(self._controls(P, theta, False), lim,
                                 theta.clamp(lim.motor_min, lim.motor_max))
            as_is = keep.view(B, 1, D) if per_dof else keep.view(B, 1, 1)
            V = [torch.where(as_is, inverse_reparametrize_controls(U, lim, theta, 0.0),
                             inverse_reparametrize_controls(U, lim, theta))]
        else:
            at = theta if exact else None
            V = [inverse_reparametrize_controls(U0, lim, at)]
            if self.cfg.hold_start:
                V.append(inverse_reparametrize_controls(torch.zeros_like(U0), lim, at))
        return self._to_rows(running_sum(torch.stack(V, 1), 2), per_dof)

    @staticmethod
    def _choice(f: Tensor) -> Tensor:
        """``(R, 1)`` index of each row's start among candidate values ``f (R, C)``: the
        cheapest finite one, the first on ties (so the hold start only where strictly
        cheaper than the warm start)."""
        return torch.where(torch.isfinite(f), f, torch.full_like(f, float("inf"))).argmin(
            -1, keepdim=True)

    def _parallel_start(
        self, U0: Tensor, x: Tensor, targets: Tensor, theta: Tensor | None, per_dof: bool,
        exact: bool = True, relaxed: Tensor | None = None, keep: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Rows ``X (R, n)`` of the start with their values ``(R,)`` and gradients ``(R, n)``.

        The candidates of :meth:`_start_points` are evaluated as trial points of one call;
        each row keeps the one :meth:`_choice` picks.
        """
        Xt = self._start_points(U0, theta, per_dof, exact, relaxed, keep)
        f, g = self._trial_value_and_grad(Xt, x, targets, theta, per_dof, exact)
        if Xt.shape[1] == 1:
            return Xt[:, 0], f[:, 0], g[:, 0]
        best = self._choice(f)
        pick = best.unsqueeze(-1).expand(-1, 1, Xt.shape[-1])
        return (Xt.gather(1, pick).squeeze(1), f.gather(1, best).squeeze(1),
                g.gather(1, pick).squeeze(1))

    def _parallel_block(
        self, X: Tensor, f: Tensor, g: Tensor, S: Tensor, Y: Tensor, rho: Tensor, h0: Tensor,
        active: Tensor, iters: Tensor, evals: Tensor, small: Tensor, x: Tensor,
        targets: Tensor, theta: Tensor | None, per_dof: bool, exact: bool,
    ) -> tuple[Tensor, ...]:
        """``cfg.iterations_per_call`` iterations of :func:`.optim.parallel_lbfgs_iterations`
        on the state ``(X, ..., small)`` (:data:`.optim.LBFGSState`) on the exact map or the
        relaxation (:meth:`_controls`), followed by an ``(R,)`` bool: on the relaxation with
        ``theta``, :meth:`_feasible` of the new ``X``; all True otherwise."""
        c = self.cfg

        def trials(Xt: Tensor) -> tuple[Tensor, Tensor]:
            return self._trial_value_and_grad(Xt, x, targets, theta, per_dof, exact)

        def values(Xt: Tensor) -> Tensor:
            # Forward only (the solve runs under no_grad; docs/method.md §6).
            return self._row_values(Xt, x, targets, theta, per_dof, exact)

        state = parallel_lbfgs_iterations(
            trials, (X, f, g, S, Y, rho, h0, active, iters, evals, small), c.iterations_per_call,
            c.max_iterations, c.tolerance_grad, c.tolerance_change,
            c.max_step if c.max_step > 0 else None,
            values=values if self._values_only() else None,
        )
        if theta is not None and not exact:
            inside = self._feasible(state[0], theta, per_dof)
        else:
            inside = torch.ones(X.shape[0], dtype=torch.bool, device=X.device)
        return (*state, inside)

    def _values_only(self) -> bool:
        """Whether the line search evaluates its trials forward only (``cfg.trial_gradients``;
        ``auto`` is ``accepted`` at every batch size: less arithmetic bounds a batch, and for
        one episode it took 0.69x the time of ``all`` once every graph formed its increments
        by rolling, which also made it bit-reproducible there; docs/method.md §6, §11 trap 15).
        """
        return self.cfg.trial_gradients in ("auto", "accepted")

    def _parallel_finish(
        self, X: Tensor, grad: Tensor, iters: Tensor, evals: Tensor, x: Tensor, targets: Tensor,
        theta: Tensor | None, per_dof: bool, relaxed: bool,
    ) -> tuple[Tensor, ...]:
        """From the final rows ``X (R, n)`` (of the relaxation where ``relaxed``, else in the
        map of ``theta``): ``U (B, H, D)``, per-DoF cost ``(B, D)``, states ``(B, H, D)``, the
        shifted warm start, per-episode iterations and evaluations ``(B,)``, ``grad_norm (B,)``
        and per-row iterations ``(B, R/B)``."""
        B, D = x.shape
        P = self._from_rows(X.unsqueeze(1), B, D, per_dof)[:, 0]
        U = project_controls(self._controls(P, theta, not relaxed), self.limits, theta)
        _, cost, states = self.evaluate(x, U, targets)
        per_row = iters.view(B, -1)
        return (U, cost, states, shift_warm_start(U), per_row.amax(1), evals.view(B, -1).amax(1),
                grad.reshape(B, -1).norm(dim=-1), per_row)

    def _optimise(
        self, fun: Objective, start: Tensor, frozen: Tensor | None = None
    ) -> BatchedOptimResult:
        """Run the configured optimiser on the rows ``start (rows, n)``; rows in ``frozen``
        stay at their start (the reference ``torch_lbfgs`` moves them; :func:`_merge` puts
        them back)."""
        c = self.cfg
        if c.optimizer == "lbfgs":
            return batched_lbfgs(fun, start, c.max_iterations, c.tolerance_grad,
                                 c.tolerance_change, c.history_size,
                                 c.max_step if c.max_step > 0 else None, self._direction_fn,
                                 frozen=frozen)
        if c.optimizer == "adam":
            return batched_adam(fun, start, c.max_iterations, c.learning_rate, c.tolerance_grad,
                                frozen=frozen)
        return torch_lbfgs(fun, start, c.max_iterations, c.tolerance_grad, c.tolerance_change,
                           c.history_size)

    def _objective(
        self, leaf: Tensor, x: Tensor, targets: Tensor, theta: Tensor | None, per_dof: bool,
        exact: bool = True,
    ) -> Tensor:
        """Row objectives: ``(B, D)`` per-DoF costs for ``leaf (B, D, H)`` (``per_dof``), else
        ``(B,)`` per-episode objectives for ``leaf (B, H, D)``; ``leaf`` holds ``P``."""
        P = leaf.transpose(1, 2) if per_dof else leaf  # (B, H, D)
        objective, cost, _ = self.evaluate(x, self._controls(P, theta, exact), targets)
        return cost if per_dof else objective

    @torch.no_grad()
    def _better_start(
        self, U0: Tensor, x: Tensor, targets: Tensor, theta: Tensor | None, per_dof: bool,
        exact: bool = True, relaxed: Tensor | None = None, keep: Tensor | None = None,
    ) -> Tensor:
        """Start rows ``(R, n)`` of the sequential solvers: per row the candidate of
        :meth:`_start_points` that :meth:`_choice` picks. A warm start can sit in a spurious
        local minimum at the increment limit (module docstring, non-convexity) and would keep
        the solver there step after step; holding the motor is the natural fallback (the
        candidates in one rollout)."""
        Xt = self._start_points(U0, theta, per_dof, exact, relaxed, keep)
        best = self._choice(self._row_values(Xt, x, targets, theta, per_dof, exact))
        return Xt.gather(1, best.unsqueeze(-1).expand(-1, 1, Xt.shape[-1])).squeeze(1)

    def _joint_cost(self, x: Tensor, U: Tensor, targets: Tensor) -> bool:
        """Whether the cost returns one joint ``(B,)`` value (checked once, on the first call)."""
        if self._cost_is_joint is None:
            with torch.no_grad():
                c = self.cost(self.rollout(x, U), U, targets)
            check_cost_value(c)
            self._cost_is_joint = c.ndim == 1
        return self._cost_is_joint
