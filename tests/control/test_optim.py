"""Tests of the parallel-line-search L-BFGS of the gradient MPC (docs/method.md §6).

Reference optima: the closed-form least-squares solution on a linear plant (the MPC problem
without active limits is then an unconstrained quadratic in ``u``), and ``torch.linalg.solve``
on random strictly convex quadratics.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from i2ris_torch.config import MPCConfig
from i2ris_torch.control.cost import QuadraticCost
from i2ris_torch.control.mpc import GradientMPC
from i2ris_torch.control.optim import (
    batched_adam,
    batched_lbfgs,
    lbfgs_init,
    parallel_lbfgs,
    parallel_lbfgs_iterations,
    torch_lbfgs,
)
from tests.helpers import LinearModel, eager_cfg

F64 = torch.float64
Q, R, QH = 0.2, 0.6, 17.0


def _closed_form(g: float, x0: float, r: np.ndarray) -> np.ndarray:
    """argmin sum_k w_k (x0 + g (L u)_k - r_k)^2 + R |u|^2 with w = (Q, ..., Q, Q + Q_H)."""
    H = r.shape[0]
    L = np.tril(np.ones((H, H)))
    w = np.full(H, Q)
    w[-1] += QH
    A = g * L
    return np.linalg.solve(A.T @ (w[:, None] * A) + R * np.eye(H), A.T @ (w * (r - x0)))


def _quadratics(B: int = 3, n: int = 8, seed: int = 0, spread: float = 1.0):
    """Row objective ``X (B, T, n) -> (f (B, T), g (B, T, n))`` of B convex quadratics."""
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, n, n, generator=g, dtype=F64)
    scales = torch.logspace(0, spread, B, dtype=F64).view(B, 1, 1)
    Hm = (A @ A.transpose(1, 2) / n + torch.eye(n, dtype=F64)) * scales
    c = torch.randn(B, n, generator=g, dtype=F64)

    def fun(X):
        Hx = torch.einsum("bij,btj->bti", Hm, X)
        return 0.5 * (X * Hx).sum(-1) - (c.unsqueeze(1) * X).sum(-1), Hx - c.unsqueeze(1)

    return fun, torch.linalg.solve(Hm, c)


@pytest.mark.parametrize("theta", [False, True])
@pytest.mark.parametrize("per_dof", [True, False])
def test_parallel_path_reaches_the_closed_form(per_dof, theta):
    """Unconstrained quadratic (no limit active): the optimum to 1e-6 relative in float64.

    With ``theta`` far from the motor range the increment-only map is used (its flag stays
    off), which must give the same optimum."""
    H = 20
    plant = LinearModel()
    # Tolerances below the defaults: the optimiser's stopping tests, not the method, decide
    # how close it gets (the defaults stop at ~2e-6 relative in u, 1e-10 in cost).
    mpc = GradientMPC(plant, eager_cfg(horizon=H, per_dof=per_dof, tolerance_grad=1e-11,
                                       tolerance_change=0.0, max_iterations=300),
                      QuadraticCost(Q, R, QH)).double()
    assert mpc.cfg.parallel_line_search  # the default path
    x = torch.tensor([[1.0, -2.0], [4.0, 0.5]], dtype=F64)
    target = x + torch.tensor([[0.5, -0.3], [-1.0, 0.8]], dtype=F64)
    res = mpc(x, target, theta=torch.zeros_like(x) if theta else None)
    targets = mpc.expand_target(x, target)
    for b in range(2):
        for d in range(2):
            u_star = _closed_form(float(plant.gain[d]), float(x[b, d]), targets[b, :, d].numpy())
            err = np.abs(res.U[b, :, d].numpy() - u_star).max()
            assert err <= 1e-6 * np.abs(u_star).max(), (b, d, err)


def test_rows_are_independent():
    """A batched solve equals per-row solves: same points to rounding, same counts."""
    fun, x_star = _quadratics(B=4, spread=3.0)
    x0 = torch.zeros_like(x_star)
    res = parallel_lbfgs(fun, x0, max_iterations=200, tolerance_grad=1e-10,
                         tolerance_change=0.0)
    torch.testing.assert_close(res.x, x_star, rtol=1e-6, atol=1e-8)
    for b in range(4):
        def one(X, b=b):
            f, g = fun(X.expand(4, -1, -1))
            return f[b:b + 1], g[b:b + 1]

        r = parallel_lbfgs(one, x0[b:b + 1], max_iterations=200, tolerance_grad=1e-10,
                           tolerance_change=0.0)
        assert r.iterations.item() == res.iterations[b].item()
        torch.testing.assert_close(r.x, res.x[b:b + 1], rtol=0.0, atol=1e-13)


def test_values_only_trials_give_the_same_iterates():
    """``values`` (trial values forward only, the gradient at the accepted point) takes the
    same steps as value-and-gradient at every trial: the same iterates over the first
    iterations (to rounding: the gradient is evaluated at one point instead of eight), the
    closed-form minimiser at the end, and no call of ``fun`` with more than one point per
    row. The iteration counts are compared at a gradient tolerance above the rounding floor:
    at 1e-10 the rows stop where the gradient no longer falls (1e-8 to 1e-9, no Armijo point
    left), and when that happens is rounding (measured 14-20 vs 14-17 iterations on an AVX2
    machine, within one on an AVX-512 one)."""
    fun, x_star = _quadratics(B=4, spread=3.0)
    x0 = torch.zeros_like(x_star)
    widths: list[int] = []

    def grad_fun(X):
        widths.append(X.shape[1])
        return fun(X)

    def values(X):
        return fun(X)[0]

    f0, g0 = fun(x0.unsqueeze(1))
    a = b = lbfgs_init(x0, f0[:, 0], g0[:, 0], history_size=10, tolerance_grad=1e-10)
    for _ in range(6):
        a = parallel_lbfgs_iterations(fun, a, 1, 200, 1e-10, 0.0)
        b = parallel_lbfgs_iterations(grad_fun, b, 1, 200, 1e-10, 0.0, values=values)
        torch.testing.assert_close(b[0], a[0], rtol=0.0, atol=1e-12)
        assert torch.equal(b[8], a[8])
    both = parallel_lbfgs(fun, x0, max_iterations=200, tolerance_grad=1e-10,
                          tolerance_change=0.0)
    lean = parallel_lbfgs(grad_fun, x0, max_iterations=200, tolerance_grad=1e-10,
                          tolerance_change=0.0, values=values)
    torch.testing.assert_close(lean.x, x_star, rtol=1e-6, atol=1e-8)
    both = parallel_lbfgs(fun, x0, max_iterations=200, tolerance_grad=1e-7,
                          tolerance_change=0.0)
    lean = parallel_lbfgs(grad_fun, x0, max_iterations=200, tolerance_grad=1e-7,
                          tolerance_change=0.0, values=values)
    assert (lean.iterations - both.iterations).abs().max() <= 1
    assert (both.grad.abs().amax(-1) <= 1e-7).all()  # stopped by the tolerance itself
    assert set(widths) == {1}


def test_converged_rows_stop_changing_while_others_continue():
    fun, _ = _quadratics(B=3, spread=4.0, seed=2)
    x0 = torch.zeros(3, 8, dtype=F64)
    f0, g0 = fun(x0.unsqueeze(1))
    state = lbfgs_init(x0, f0[:, 0], g0[:, 0], history_size=10, tolerance_grad=1e-9)
    history = []
    while bool(state[7].any()):
        state = parallel_lbfgs_iterations(fun, state, 1, 500, 1e-9, 0.0)
        history.append((state[0].clone(), state[7].clone(), state[8].clone()))
    iters = state[8]
    assert len(set(iters.tolist())) > 1  # the rows converge at different iterations
    first = int(iters.min())
    done = int(iters.argmin())
    # After its last iteration the row's point, value and count never change again ...
    for X, active, it in history[first:]:
        assert not active[done]
        assert torch.equal(X[done], history[first - 1][0][done])
        assert it[done] == first
    # ... while another row still moves.
    other = int(iters.argmax())
    assert not torch.equal(history[first][0][other], history[-1][0][other])


def test_a_failed_line_search_keeps_the_count_of_small_changes():
    """The cost-change test counts accepted steps in a row: a failed line search between
    two accepted steps with a relative change below the tolerance neither counts nor resets.
    Resetting it let a float32 row at its rounding floor alternate between a failed L-BFGS
    step and an accepted steepest-descent step of zero change until the iteration limit."""
    n, f0 = 4, 1e6
    g = torch.full((1, n), 1e-2, dtype=F64)
    s = torch.full((1, n), 1e-3, dtype=F64)
    X, f = torch.zeros(1, n, dtype=F64), torch.full((1,), f0, dtype=F64)
    S = torch.zeros(1, 3, n, dtype=F64)
    S[:, -1] = s
    rho = torch.zeros(1, 3, dtype=F64)
    rho[:, -1] = 1.0 / (s * s).sum()
    one = torch.ones(1, dtype=torch.long)
    # One small accepted change so far, memory from it, row active.
    state = (X, f, g, S, S.clone(), rho, torch.ones(1, 1, dtype=F64),
             torch.ones(1, dtype=torch.bool), one * 5, one * 40, one.clone())
    phase = ["fail"]

    def fun(Xt):
        T = Xt.shape[1]
        if phase[0] == "fail":  # no finite trial: the line search fails
            values = torch.full((1, T), float("inf"), dtype=F64)
        else:  # every trial a relative decrease of 1e-9 (below tolerance_change = 1e-8)
            values = torch.full((1, T), f0 - 1e-3, dtype=F64)
        return values, g.unsqueeze(1).expand(1, T, n)

    state = parallel_lbfgs_iterations(fun, state, 1, 100, 1e-9, 1e-8)
    assert bool(state[7]) and int(state[10]) == 1  # retried from steepest descent, count kept
    phase[0] = "tiny"
    state = parallel_lbfgs_iterations(fun, state, 1, 100, 1e-9, 1e-8)
    assert int(state[10]) == 2 and not bool(state[7])  # second small change in a row: stop
    assert int(state[8]) == 7


def test_compiled_equals_eager():
    """The compiled graphs (start, blocks, finish), the default, give the eager numbers to
    rounding."""
    H = 6
    cfg = dict(horizon=H, iterations_per_call=2)
    x = torch.tensor([[1.0, -2.0]], dtype=F64)
    target = x + 0.5
    eager = GradientMPC(LinearModel(), eager_cfg(**cfg), QuadraticCost(Q, R, QH)).double()
    comp = GradientMPC(LinearModel(), MPCConfig(**cfg), QuadraticCost(Q, R, QH)).double()
    assert comp.cfg.compile  # the default path
    a, b = eager(x, target), comp(x, target)
    assert comp.compiled and not eager.compiled
    torch.testing.assert_close(b.U, a.U, rtol=0.0, atol=1e-12)
    torch.testing.assert_close(b.cost, a.cost, rtol=1e-12, atol=0.0)
    assert torch.equal(a.iterations, b.iterations)


def test_torch_lbfgs_keeps_the_healthy_rows_of_a_batch_with_a_nan_row():
    """One row's NaN objective made the summed loss NaN and sent the shared strong-Wolfe
    search, and with it every other row, to ~1e18; the bad row now stays at its start."""
    def fun(X):
        f, g = ((X - 1.0) ** 2).sum(-1), 2.0 * (X - 1.0)
        bad = torch.arange(X.shape[0]) == 0
        return torch.where(bad, torch.nan, f), torch.where(bad[:, None], torch.nan, g)

    res = torch_lbfgs(fun, torch.zeros(3, 4, dtype=torch.float64), 20)
    assert torch.equal(res.x[0], torch.zeros(4, dtype=torch.float64))
    torch.testing.assert_close(res.x[1:], torch.ones(2, 4, dtype=torch.float64))
    assert torch.isnan(res.value[0]) and (res.value[1:] < 1e-20).all()


def test_trust_region_caps_the_largest_entry_of_the_step():
    """docs/method.md §6: the first trial step is capped at t <= max_step / max|d|, so a
    steepest-descent step from far away moves its largest entry by exactly max_step (both
    line searches). Quadratic f = |x - c|^2 / 2 from 0: d = c, t0 = 1/|g|_1 = 1/15, cap
    0.5/10 = 0.05 < 2 t0, and f falls along d up to t = 1, so the capped trial is taken."""
    c = torch.tensor([[10.0, -4.0, 1.0]], dtype=F64)

    def rows(X):  # (B, T, n)
        return 0.5 * (X - c.unsqueeze(1)).square().sum(-1), X - c.unsqueeze(1)

    x0 = torch.zeros(1, 3, dtype=F64)
    f0, g0 = rows(x0.unsqueeze(1))
    state = lbfgs_init(x0, f0[:, 0], g0[:, 0], 5, 1e-7)
    X_par = parallel_lbfgs_iterations(rows, state, 1, 100, max_step=0.5)[0]
    X_seq = batched_lbfgs(lambda X: (0.5 * (X - c).square().sum(-1), X - c), x0,
                          max_iterations=1, max_step=0.5).x
    for X in (X_par, X_seq):
        torch.testing.assert_close(X, 0.05 * c, rtol=1e-12, atol=0)


def test_a_trial_that_raises_the_cost_is_never_accepted():
    """Armijo's sufficient decrease, f(X + t d) <= f + c t g^T d with g^T d < 0 (docs/method.md
    §6): at a rounding floor the values can rise along a direction the gradient calls
    descending, and such a point must be refused (both line searches), not accepted within
    c t |g^T d| above f. Here the reported gradient is -1 everywhere while the value rises by
    1e-6 per unit along d = +1."""
    x0 = torch.zeros(2, 4, dtype=F64)

    def rows(X):  # (B, T, n): value 1 + 1e-6 sum(X - x0), "gradient" -1
        return 1.0 + 1e-6 * X.sum(-1), -torch.ones_like(X)

    f0, g0 = rows(x0.unsqueeze(1))
    state = lbfgs_init(x0, f0[:, 0], g0[:, 0], 5, 1e-7)
    X, f, *_ = parallel_lbfgs_iterations(rows, state, 1, 100)
    assert torch.equal(X, x0) and torch.equal(f, f0[:, 0])
    res = batched_lbfgs(lambda X: (1.0 + 1e-6 * X.sum(-1), -torch.ones_like(X)), x0,
                        max_iterations=5)
    assert torch.equal(res.x, x0) and torch.equal(res.value, f0[:, 0])


def test_batched_adam_is_torch_adam_per_row():
    """docs/method.md §6: ``batched_adam`` is the ``torch.optim.Adam`` update (betas (0.9,
    0.999), eps 1e-8, bias correction) on every row. Gradients of order 1e-4 make the
    placement of eps matter (sqrt(v) + eps, not sqrt(v + eps))."""
    g = torch.Generator().manual_seed(2)
    B, n, steps, lr = 3, 5, 25, 0.01
    scale = torch.tensor([1e-4, 1e-3, 1.0], dtype=F64).view(B, 1)
    c = torch.randn(B, n, generator=g, dtype=F64)

    def fun(X):
        return 0.5 * (scale * (X - c).square()).sum(-1), scale * (X - c)

    x0 = torch.zeros(B, n, dtype=F64)
    res = batched_adam(fun, x0, steps, lr, tolerance_grad=0.0)
    assert (res.iterations == steps).all()
    for b in range(B):
        p = torch.zeros(n, dtype=F64, requires_grad=True)
        opt = torch.optim.Adam([p], lr=lr, betas=(0.9, 0.999), eps=1e-8)
        for _ in range(steps):
            opt.zero_grad()
            (0.5 * (scale[b] * (p - c[b]).square()).sum()).backward()
            opt.step()
        torch.testing.assert_close(res.x[b], p.detach(), rtol=1e-12, atol=1e-15)
