"""Tests of the gradient-based MPC baseline (docs/method.md §6).

Reference optima: the closed-form least-squares solution and the LQR Riccati recursion on a
linear plant, SciPy's L-BFGS-B (box bounds) and SLSQP (motor-range constraints) with exact
torch gradients on the RBF identifier problem of the paper (Q = 0.2, R = 0.6, Q_H = 17, H = 20).
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import scipy.optimize as so
import torch
from torch import nn

from i2ris_torch.config import ControlLimits, MPCConfig
from i2ris_torch.control.base import project_controls
from i2ris_torch.control.cost import QuadraticCost
from i2ris_torch.control.mpc import GradientMPC
from i2ris_torch.control.optim import (
    batched_adam,
    batched_lbfgs,
    inverse_reparametrize_controls,
    reparametrize_controls,
    torch_lbfgs,
)
from i2ris_torch.control.stack_buffers import STACK_OPTION, StackBuffersMarker
from tests.helpers import LinearModel, eager_cfg

H = 20
Q, R, QH = 0.2, 0.6, 17.0
F64 = torch.float64


def paper_cost() -> QuadraticCost:
    return QuadraticCost(Q, R, QH)


@pytest.fixture(scope="module")
def identifier():
    from i2ris_torch.models.rbf import RBFIdentifier

    try:
        return RBFIdentifier.pretrained().double()
    except FileNotFoundError:
        pytest.skip("identifier asset missing")


def _closed_form(g: float, x0: float, r: np.ndarray) -> np.ndarray:
    """argmin sum_k w_k (x0 + g (L u)_k - r_k)^2 + R |u|^2 with w = (Q, ..., Q, Q + Q_H)."""
    L = np.tril(np.ones((H, H)))
    w = np.full(H, Q)
    w[-1] += QH
    A = g * L
    return np.linalg.solve(A.T @ (w[:, None] * A) + R * np.eye(H), A.T @ (w * (r - x0)))


def _riccati(g: float) -> tuple[float, float]:
    """LQR for x+ = x + g u, stage Q x_{k+1}^2 + R u_k^2, terminal Q_H x_H^2: (K_0, P_0)."""
    P = Q + QH  # weight on x_H
    K = 0.0
    for k in range(H - 1, -1, -1):
        K = g * P / (R + g * g * P)
        P_next = P * R / (R + g * g * P)  # cost-to-go of x_k without its own stage weight
        P = P_next + (Q if k > 0 else 0.0)
    return K, P


def _scipy_reference(mpc, x, targets, U0, theta=None, constrained=False):
    """SciPy optimum of one episode (B = 1) with exact torch gradients, float64."""
    a = mpc.limits.max_increment

    def fun(flat):
        U = torch.tensor(flat.reshape(1, H, -1), dtype=F64, requires_grad=True)
        J = mpc.evaluate(x, U, targets)[0].sum()
        (g,) = torch.autograd.grad(J, U)
        return J.item(), g.numpy().ravel()

    n = U0.numel()
    if not constrained:
        res = so.minimize(fun, U0.numpy().ravel(), jac=True, method="L-BFGS-B",
                          bounds=[(-a, a)] * n,
                          options=dict(ftol=1e-15, gtol=1e-11, maxiter=20000, maxfun=50000))
    else:
        D = U0.shape[-1]
        # motor_min <= theta + cumsum(u) <= motor_max as linear inequalities per DoF.
        L = np.kron(np.tril(np.ones((H, H))), np.eye(D))
        th = np.tile(theta.numpy().ravel(), H)
        lim = mpc.limits
        cons = [{"type": "ineq", "fun": lambda u: lim.motor_max - th - L @ u, "jac": lambda u: -L},
                {"type": "ineq", "fun": lambda u: th + L @ u - lim.motor_min, "jac": lambda u: L}]
        res = so.minimize(fun, U0.numpy().ravel(), jac=True, method="SLSQP",
                          bounds=[(-a, a)] * n, constraints=cons,
                          options=dict(ftol=1e-14, maxiter=2000))
    U = torch.tensor(res.x.reshape(1, H, -1), dtype=F64)
    if constrained:
        # SLSQP meets its inequalities only to its own tolerance: SciPy 1.17's answer ran
        # 4.6e-5 rad past motor_max and so cost 2.6e-4 less than any feasible sequence. The
        # reference is its answer clipped onto the limits, step by step.
        angle = theta.unsqueeze(1) + U.cumsum(1)
        assert angle.max() <= mpc.limits.motor_max + 1e-3
        assert angle.min() >= mpc.limits.motor_min - 1e-3
        U = project_controls(U, mpc.limits, theta)
    return U, mpc.evaluate(x, U, targets)[0].item()


# --------------------------------------------------------------------------------------------
# Closed forms on a linear plant
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("preview", [False, True])
def test_linear_quadratic_equals_closed_form(preview):
    plant = LinearModel()
    mpc = GradientMPC(plant, eager_cfg(horizon=H), paper_cost()).double()
    x = torch.tensor([[1.0, -2.0], [4.0, 0.5]], dtype=F64)
    if preview:
        k = torch.arange(1, H + 1, dtype=F64)
        target = x.unsqueeze(1) + torch.stack([0.3 * torch.sin(0.2 * k), -0.2 * k / H], -1)
    else:
        target = x + torch.tensor([[0.5, -0.3], [-1.0, 0.8]], dtype=F64)
    res = mpc(x, target)
    targets = mpc.expand_target(x, target)
    for b in range(2):
        for d in range(2):
            g = float(plant.gain[d].detach())
            u_star = _closed_form(g, float(x[b, d]), targets[b, :, d].numpy())
            assert np.abs(res.U[b, :, d].numpy() - u_star).max() <= 1e-5 * max(
                1.0, np.abs(u_star).max()
            )
    # Cost of the closed-form sequences under the same cost function.
    U_star = torch.stack([
        torch.stack([torch.tensor(_closed_form(float(plant.gain[d].detach()), float(x[b, d]),
                                               targets[b, :, d].numpy())) for d in range(2)], -1)
        for b in range(2)
    ])
    J_star = mpc.evaluate(x, U_star, targets)[1]
    torch.testing.assert_close(res.cost, J_star, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("cfg", [dict(per_dof=False), dict(optimizer="torch_lbfgs",
                                                           max_iterations=500),
                                 dict(parallel_line_search=False),
                                 dict(parallel_line_search=False, per_dof=False)])
def test_other_solver_paths_reach_the_closed_form(cfg):
    plant = LinearModel()
    mpc = GradientMPC(plant, eager_cfg(horizon=H, **cfg), paper_cost()).double()
    x = torch.tensor([[1.0, -2.0], [4.0, 0.5]], dtype=F64)
    target = x + torch.tensor([[0.5, -0.3], [-1.0, 0.8]], dtype=F64)
    res = mpc(x, target)
    targets = mpc.expand_target(x, target)
    for b in range(2):
        for d in range(2):
            u_star = _closed_form(float(plant.gain[d].detach()), float(x[b, d]),
                                  targets[b, :, d].numpy())
            assert np.abs(res.U[b, :, d].numpy() - u_star).max() <= 1e-5


def test_regulation_equals_lqr_riccati():
    plant = LinearModel()
    mpc = GradientMPC(plant, eager_cfg(horizon=H), paper_cost()).double()
    x = torch.tensor([[2.0, -3.0]], dtype=F64)
    res = mpc(x, torch.zeros_like(x))
    for d in range(2):
        K, P = _riccati(float(plant.gain[d].detach()))
        assert abs(res.u[0, d].item() - (-K * x[0, d].item())) <= 1e-6
        assert res.cost[0, d].item() == pytest.approx(P * x[0, d].item() ** 2, rel=1e-9)


# --------------------------------------------------------------------------------------------
# The RBF identifier problem: independent optimum from SciPy
# --------------------------------------------------------------------------------------------


def _rbf_problem(identifier, B=3, seed=0):
    ident = copy.deepcopy(identifier)
    ident.reset(B)
    g = torch.Generator().manual_seed(seed)
    x = 8.0 * torch.randn(B, 2, generator=g, dtype=F64)
    target = x + 0.8 * torch.randn(B, 2, generator=g, dtype=F64)
    return ident, x, target


@pytest.mark.parametrize("parallel", [True, False])
@pytest.mark.parametrize("start", ["zeros", "random", "shifted"])
def test_rbf_lbfgs_matches_scipy_lbfgsb(identifier, start, parallel):
    ident, x, target = _rbf_problem(identifier, B=1, seed=len(start))
    B = x.shape[0]
    mpc = GradientMPC(ident, eager_cfg(horizon=H, parallel_line_search=parallel),
                      paper_cost()).double()
    targets = mpc.expand_target(x, target)
    g = torch.Generator().manual_seed(5)
    if start == "zeros":
        U0 = torch.zeros(B, H, 2, dtype=F64)
    elif start == "random":
        U0 = 0.03 * torch.randn(B, H, 2, generator=g, dtype=F64)
    else:
        # The previous step's solution toward another target, shifted (what warm start sees).
        mpc.reset(B)
        mpc(x, target + 0.5)
        U0 = mpc.U.clone()
    mpc.warm_start(U0)
    res = mpc(x, target)
    for b in range(B):
        _, J_ref = _scipy_reference(
            GradientMPC(_episode(ident, b), eager_cfg(horizon=H), paper_cost()).double(),
            x[b : b + 1], targets[b : b + 1], U0[b : b + 1],
        )
        J = res.cost[b].sum().item()
        assert abs(J - J_ref) <= 1e-4 * J_ref, (b, J, J_ref)
    assert (res.iterations <= eager_cfg().max_iterations).all()


def test_rbf_adam_reaches_the_optimum(identifier):
    ident, x, target = _rbf_problem(identifier, B=1, seed=1)
    lb = GradientMPC(ident, eager_cfg(horizon=H), paper_cost()).double()
    ad = GradientMPC(ident, eager_cfg(horizon=H, optimizer="adam", max_iterations=1500,
                                      learning_rate=0.01), paper_cost()).double()
    J_lb = lb(x, target).cost.sum(-1)
    J_ad = ad(x, target).cost.sum(-1)
    torch.testing.assert_close(J_ad, J_lb, rtol=1e-4, atol=0.0)


def _episode(ident, b):
    """A B = 1 copy of a batched identifier holding episode b's weights."""
    one = copy.deepcopy(ident)
    one.weights = ident.weights[b : b + 1].clone()
    one.covariance = ident.covariance[b : b + 1].clone()
    return one


@pytest.mark.parametrize("optimizer", ["lbfgs", "lbfgs_accepted_gradients",
                                       "lbfgs_all_trial_gradients", "lbfgs_sequential", "adam"])
def test_batched_equals_per_episode(identifier, optimizer):
    """Every episode of a batch is solved as if alone: same iterations and solution. Where the
    gradient is taken at the accepted trial only (``accepted``, which the default ``auto``
    takes at every batch size), that evaluation has one trial point per row, and
    ATen's reductions then accumulate in an order that depends on the batch size: float64
    rounding differences (measured up to 2e-11 in U, 2e-14 relative in the cost, identical
    iteration counts); every other variant is bit-for-bit to 1e-12."""
    ident, x, target = _rbf_problem(identifier, B=4, seed=2)
    g = torch.Generator().manual_seed(3)
    # Give every episode its own weights (as after some adaptive updates).
    ident.weights = ident.weights * (1.0 + 0.2 * torch.randn(ident.weights.shape, generator=g,
                                                             dtype=F64))
    sequential = optimizer == "lbfgs_sequential"
    trial_gradients = {"lbfgs_accepted_gradients": "accepted",
                       "lbfgs_all_trial_gradients": "all"}.get(optimizer, "auto")
    cfg = eager_cfg(horizon=H, optimizer="adam" if optimizer == "adam" else "lbfgs",
                    max_iterations=60, parallel_line_search=not sequential,
                    trial_gradients=trial_gradients)
    u_tol = 1e-9 if optimizer in ("lbfgs", "lbfgs_accepted_gradients") else 1e-12
    batched = GradientMPC(ident, cfg, paper_cost()).double()(x, target)
    for b in range(4):
        one = GradientMPC(_episode(ident, b), cfg, paper_cost()).double()
        r = one(x[b : b + 1], target[b : b + 1])
        torch.testing.assert_close(batched.U[b : b + 1], r.U, rtol=0.0, atol=u_tol)
        assert batched.iterations[b] == r.iterations[0]
        torch.testing.assert_close(batched.cost[b : b + 1], r.cost, rtol=1e-12, atol=0.0)


@pytest.mark.parametrize("problem", ["rbf_B1", "rbf_B4", "motor_range_B1"])
@pytest.mark.parametrize("mode, forward_only", [("auto", True), ("accepted", True),
                                                ("all", False)])
def test_trial_gradients_mode_reaches_the_line_search(identifier, monkeypatch, problem, mode,
                                                      forward_only):
    """``auto`` evaluates the trials forward only at every batch size, one episode included,
    and in the exact motor-range pass as well (docs/method.md §6); ``all`` takes the
    gradient at every trial. The modes give the same solution up to rounding."""
    import i2ris_torch.control.mpc as mpc_module

    seen: list[bool] = []
    real = mpc_module.parallel_lbfgs_iterations

    def spy(*args, values=None, **kwargs):
        seen.append(values is not None)
        return real(*args, values=values, **kwargs)

    theta = None
    if problem.startswith("rbf"):
        model, x, target = _rbf_problem(identifier, B=int(problem[-1]), seed=4)
    else:
        # One row's target beyond motor_max: its relaxed solution leaves the range and it is
        # solved again on the exact map (as in the test of that pass below).
        model = LinearModel()
        x = torch.tensor([[40.0, 0.0]], dtype=F64)
        theta = torch.tensor([[3.3, -3.45]], dtype=F64)
        target = torch.tensor([[50.0, 3.0]], dtype=F64)

    def solve(trial_gradients: str):
        cfg = eager_cfg(horizon=H, max_iterations=60, trial_gradients=trial_gradients)
        return GradientMPC(model, cfg, paper_cost()).double()(x, target, theta=theta)

    monkeypatch.setattr(mpc_module, "parallel_lbfgs_iterations", spy)
    res = solve(mode)
    assert seen and all(v == forward_only for v in seen)
    if theta is not None:
        # The exact pass ran: the row at the range ends on motor_max.
        angle = theta.unsqueeze(1) + res.U.cumsum(1)
        assert angle[0, :, 0].max() == pytest.approx(ControlLimits().motor_max, abs=1e-6)
    monkeypatch.setattr(mpc_module, "parallel_lbfgs_iterations", real)
    ref = solve("all")
    torch.testing.assert_close(res.cost, ref.cost, rtol=1e-9, atol=0.0)


def test_hold_start_escapes_a_spurious_minimum_at_the_limit(identifier):
    """Beyond |u| ~ 0.12 rad the identifier's u·f_hat(u) decreases, so u = +max_increment is a
    KKT point even when the tip is 8° above its target; a warm start there keeps L-BFGS there.
    """
    ident = copy.deepcopy(identifier)
    ident.reset(1)
    x = torch.tensor([[18.0, 0.0]], dtype=F64)
    target = torch.tensor([[10.0, 0.5]], dtype=F64)
    stuck = torch.zeros(1, H, 2, dtype=F64)
    stuck[..., 0] = 0.2
    costs = {}
    for hold in (False, True):
        mpc = GradientMPC(ident, eager_cfg(horizon=H, hold_start=hold), paper_cost()).double()
        mpc.warm_start(stuck)
        costs[hold] = mpc(x, target).cost[0, 0].item()
    cold = GradientMPC(ident, eager_cfg(horizon=H), paper_cost()).double()(x, target)
    assert costs[False] > 100 * costs[True]
    assert costs[True] == pytest.approx(cold.cost[0, 0].item(), rel=1e-6)


# --------------------------------------------------------------------------------------------
# Limits
# --------------------------------------------------------------------------------------------


def test_increment_limit_holds_and_matches_lbfgsb():
    plant = LinearModel()
    # Active limits converge slowly in P (module docstring): ~800 iterations to 1e-7 here.
    mpc = GradientMPC(plant, eager_cfg(horizon=H, max_iterations=1000), paper_cost()).double()
    a = mpc.limits.max_increment
    x = torch.tensor([[0.0, 0.0]], dtype=F64)
    target = torch.tensor([[30.0, -25.0]], dtype=F64)  # needs ~1.5 rad: several steps at |u| = a
    res = mpc(x, target)
    assert res.U.abs().max() <= a
    assert (res.U.abs() > 0.99 * a).any()  # the limit is active
    _, J_ref = _scipy_reference(mpc, x, mpc.expand_target(x, target),
                                torch.zeros(1, H, 2, dtype=F64))
    J = res.cost.sum().item()
    assert J >= J_ref * (1 - 1e-9)
    assert (J - J_ref) / J_ref <= 1e-4, (J, J_ref)


def test_motor_range_holds_and_matches_slsqp():
    plant = LinearModel()
    limits = ControlLimits(max_increment=0.2, motor_min=-3.5, motor_max=3.5)
    mpc = GradientMPC(plant, eager_cfg(horizon=H), paper_cost(), limits=limits).double()
    x = torch.tensor([[40.0, -40.0]], dtype=F64)
    theta = torch.tensor([[3.3, -3.4]], dtype=F64)
    target = torch.tensor([[50.0, -48.0]], dtype=F64)  # beyond the motor range
    res = mpc(x, target, theta=theta)
    angle = theta.unsqueeze(1) + res.U.cumsum(1)
    assert angle.max() <= limits.motor_max and angle.min() >= limits.motor_min
    assert res.U.abs().max() <= limits.max_increment
    U_ref, J_ref = _scipy_reference(mpc, x, mpc.expand_target(x, target),
                                    torch.zeros(1, H, 2, dtype=F64), theta, constrained=True)
    J = res.cost.sum().item()
    assert abs(J - J_ref) <= 1e-4 * J_ref, (J, J_ref)


def test_reparametrisation_round_trip_and_feasibility():
    limits = ControlLimits()
    g = torch.Generator().manual_seed(0)
    V = 3.0 * torch.randn(5, H, 2, generator=g, dtype=F64)  # also beyond ±π/2 (periodic)
    theta = torch.tensor([[3.4, -3.45], [0.0, 1.0], [-3.5, 3.5], [2.0, -2.0], [3.3, 3.3]],
                         dtype=F64)
    U = reparametrize_controls(V, limits, theta)
    angle = theta.unsqueeze(1) + U.cumsum(1)
    assert U.abs().max() <= limits.max_increment
    assert angle.max() <= limits.motor_max + 1e-12 and angle.min() >= limits.motor_min - 1e-12
    W = 1.5 * torch.tanh(V)  # the inverse is taken on |v| <= π/2
    inner = reparametrize_controls(W, limits, theta)
    back = inverse_reparametrize_controls(inner, limits, theta, margin=0.0)
    torch.testing.assert_close(back, W, rtol=1e-9, atol=1e-9)


# --------------------------------------------------------------------------------------------
# Contract: determinism, no_grad, side effects, dtype/device, warm start, validation
# --------------------------------------------------------------------------------------------


def test_deterministic(identifier):
    ident, x, target = _rbf_problem(identifier, B=2, seed=4)
    a = GradientMPC(ident, eager_cfg(horizon=H), paper_cost()).double()(x, target)
    b = GradientMPC(ident, eager_cfg(horizon=H), paper_cost()).double()(x, target)
    assert torch.equal(a.U, b.U) and torch.equal(a.cost, b.cost)
    assert torch.equal(a.iterations, b.iterations)


@pytest.mark.parametrize("mode", ["no_grad", "inference_mode"])
def test_works_without_grad_and_leaves_model_untouched(mode):
    # A learnable gain on purpose: the controller must never write .grad to the model.
    plant = LinearModel(learnable=True)
    mpc = GradientMPC(plant, eager_cfg(horizon=H), paper_cost()).double()
    x = torch.tensor([[1.0, -2.0]], dtype=F64)
    target = x + 0.5
    ref = GradientMPC(LinearModel(), eager_cfg(horizon=H), paper_cost()).double()(x, target)
    ctx = torch.no_grad() if mode == "no_grad" else torch.inference_mode()
    with ctx:
        res = mpc(x, target)
    torch.testing.assert_close(res.U, ref.U, rtol=0.0, atol=1e-14)
    assert plant.gain.grad is None
    for t in (res.u, res.U, res.cost, res.predicted, res.grad_norm):
        assert not t.requires_grad and t.grad_fn is None
    # The warm start written under the context is usable outside it.
    assert torch.isfinite(mpc(x, target).cost).all()
    assert plant.gain.grad is None


def test_identifier_state_unchanged(identifier):
    ident, x, target = _rbf_problem(identifier, B=2)
    before = {k: v.clone() for k, v in ident.state_dict().items()}
    GradientMPC(ident, eager_cfg(horizon=H), paper_cost()).double()(x, target)
    for k, v in ident.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_dtype_and_device(identifier, device, dtype):
    ident64, x64, target64 = _rbf_problem(identifier, B=2, seed=6)
    J64 = GradientMPC(ident64, eager_cfg(horizon=H), paper_cost()).double()(x64, target64).cost
    ident = copy.deepcopy(ident64).to(device=device, dtype=dtype)
    mpc = GradientMPC(ident, eager_cfg(horizon=H), paper_cost()).to(device=device, dtype=dtype)
    res = mpc(x64.to(device, dtype), target64.to(device, dtype))
    for t in (res.u, res.U, res.cost, res.predicted):
        assert t.dtype == dtype and t.device.type == device.type
    # The reported prediction and cost are those of the returned sequence, in its dtype.
    J_own, cost_own, states_own = mpc.evaluate(x64.to(device, dtype), res.U,
                                               mpc.expand_target(x64, target64).to(device, dtype))
    torch.testing.assert_close(res.predicted, states_own, rtol=0, atol=0)
    torch.testing.assert_close(res.cost, cost_own, rtol=0, atol=0)
    assert torch.equal(res.u, res.U[:, 0])
    assert ((res.iterations >= 1) & (res.iterations <= eager_cfg().max_iterations)).all()
    # Cost of the float32 solution evaluated in float64, against the float64 optimum.
    J = mpc.double().evaluate(x64.to(device), res.U.double(), mpc.expand_target(
        x64, target64).to(device))[1].cpu()
    rtol = 1e-9 if dtype == torch.float64 else 1e-3
    torch.testing.assert_close(J, J64, rtol=rtol, atol=1e-7)


def test_warm_start_is_the_shifted_solution():
    mpc = GradientMPC(LinearModel(), eager_cfg(horizon=H), paper_cost()).double()
    mpc.reset(1)
    x = torch.tensor([[1.0, -2.0]], dtype=F64)
    res = mpc(x, x + 0.5)
    torch.testing.assert_close(mpc.U, torch.cat([res.U[:, 1:], res.U[:, -1:]], 1), rtol=0,
                               atol=0)
    assert torch.equal(res.u, res.U[:, 0])
    # Re-solving the problem the model predicts for the next step starts near its optimum.
    again = mpc(res.predicted[:, 0], x + 0.5)
    assert again.iterations.item() < res.iterations.item()


def test_joint_cost_is_broadcast_over_dofs():
    class JointCost(nn.Module):
        def forward(self, states, controls, targets):
            return paper_cost()(states, controls, targets).sum(-1)  # (B,)

    x = torch.tensor([[1.0, -2.0]], dtype=F64)
    per_dof = GradientMPC(LinearModel(), eager_cfg(horizon=H), paper_cost()).double()(x, x + 0.5)
    joint = GradientMPC(LinearModel(), eager_cfg(horizon=H), JointCost()).double()(x, x + 0.5)
    torch.testing.assert_close(joint.cost[:, 0], joint.cost[:, 1], rtol=0.0, atol=0.0)
    torch.testing.assert_close(joint.cost[:, 0], per_dof.cost.sum(-1), rtol=1e-9, atol=0.0)


class NoGradLinear(nn.Module):
    """A model whose forward leaves autograd (here under ``no_grad``)."""

    @torch.no_grad()
    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x + 20.0 * u


@pytest.mark.parametrize("parallel", [True, False])
def test_a_model_that_is_not_differentiable_is_refused(parallel):
    """Every gradient was 0, so the solver returned its start (u = 0) as the optimum, with
    no word of why."""
    mpc = GradientMPC(NoGradLinear(), eager_cfg(horizon=3, parallel_line_search=parallel))
    with pytest.raises(TypeError, match="NoGradLinear.*do not depend on u through autograd"):
        mpc(torch.zeros(1, 2), torch.tensor([[5.0, -3.0]]))


def test_validation_errors():
    mpc = GradientMPC(LinearModel(), eager_cfg(horizon=H), paper_cost()).double()
    x = torch.zeros(2, 2, dtype=F64)
    with pytest.raises(ValueError, match="x must have shape"):
        mpc(torch.zeros(2, dtype=F64), torch.zeros(2, dtype=F64))
    with pytest.raises(ValueError, match="target"):
        mpc(x, torch.zeros(2, 3, dtype=F64))
    mpc.reset(3)
    with pytest.raises(ValueError, match="reset"):
        mpc(x, x)
    with pytest.raises(ValueError, match="MPCConfig"):
        GradientMPC(LinearModel(), {"horizon": H})
    with pytest.raises(ValueError, match="U must have shape"):
        mpc.warm_start(torch.zeros(2, H + 1, 2))


def test_batched_lbfgs_on_independent_quadratics():
    """Rows with very different conditioning each reach their own minimiser."""
    g = torch.Generator().manual_seed(0)
    B, n = 3, 8
    A = torch.randn(B, n, n, generator=g, dtype=F64)
    scales = torch.tensor([1.0, 1e2, 1e4], dtype=F64)
    Hm = A @ A.transpose(1, 2) / n + torch.diag_embed(
        torch.logspace(0, 1, n, dtype=F64).expand(B, n)) * scales.view(B, 1, 1)
    c = torch.randn(B, n, generator=g, dtype=F64)

    def fun(X):
        Hx = (Hm @ X.unsqueeze(-1)).squeeze(-1)
        return 0.5 * (X * Hx).sum(-1) - (c * X).sum(-1), Hx - c

    res = batched_lbfgs(fun, torch.zeros(B, n, dtype=F64), max_iterations=200,
                        tolerance_grad=1e-10, tolerance_change=0.0)
    x_star = torch.linalg.solve(Hm, c)
    torch.testing.assert_close(res.x, x_star, rtol=1e-7, atol=1e-9)
    assert math.isfinite(res.value.sum().item()) and (res.iterations > 0).all()


def _quadratics(B=3, n=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(B, n, n, generator=g, dtype=F64)
    Hm = A @ A.transpose(1, 2) / n + torch.eye(n, dtype=F64)
    c = torch.randn(B, n, generator=g, dtype=F64)

    def fun(X):
        Hx = (Hm @ X.unsqueeze(-1)).squeeze(-1)
        return 0.5 * (X * Hx).sum(-1) - (c * X).sum(-1), Hx - c

    return fun, torch.linalg.solve(Hm, c)


def test_batched_adam_rows_are_independent_and_converge():
    fun, x_star = _quadratics()
    res = batched_adam(fun, torch.zeros_like(x_star), max_iterations=3000, learning_rate=0.05,
                       tolerance_grad=1e-9)
    torch.testing.assert_close(res.x, x_star, rtol=1e-6, atol=1e-7)
    for b in range(3):
        def one(X, b=b):
            f, g = fun(X.expand(3, -1))
            return f[b:b + 1], g[b:b + 1]

        r = batched_adam(one, torch.zeros_like(x_star[b:b + 1]), max_iterations=3000,
                         learning_rate=0.05, tolerance_grad=1e-9)
        assert r.iterations.item() == res.iterations[b].item()
        torch.testing.assert_close(r.x, res.x[b:b + 1], rtol=0.0, atol=1e-14)


def test_torch_lbfgs_reaches_the_minimiser_with_shared_counts():
    """The reference optimiser (one problem for the whole batch) stops near, not at, the
    minimiser of these quadratics (measured: |x - x*| = 2.3e-8 after 27 iterations)."""
    fun, x_star = _quadratics(seed=1)
    res = torch_lbfgs(fun, torch.zeros_like(x_star), max_iterations=200, tolerance_grad=1e-12,
                      tolerance_change=0.0)
    torch.testing.assert_close(res.x, x_star, rtol=1e-6, atol=1e-7)
    assert res.grad.abs().max() < 1e-7
    assert (res.iterations == res.iterations[0]).all() and res.iterations[0] > 0


def test_compile_failure_falls_back_to_eager_once(monkeypatch):
    """A failing compiler: one RuntimeWarning for the objective and the L-BFGS direction
    together, then eager solves with the same numbers."""
    calls = []

    def broken_compile(fn, **kwargs):
        calls.append(kwargs)

        def run(*args, **kw):
            raise RuntimeError("no C++ compiler")

        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    x = torch.tensor([[1.0, -2.0]], dtype=F64)
    ref = GradientMPC(LinearModel(), eager_cfg(horizon=H), paper_cost()).double()(x, x + 0.5)
    mpc = GradientMPC(LinearModel(), MPCConfig(horizon=H, compile=True), paper_cost()).double()
    assert mpc.compiled
    with pytest.warns(RuntimeWarning, match="torch.compile failed") as record:
        res = mpc(x, x + 0.5)
    # compile_mode auto on CPU: inductor's C++ wrapper ahead of time with stack buffers
    # (docs/method.md §5), then without them, then as plain torch.compile, then plain
    # inductor, then eager; fast_tanh (default on) in every one.
    assert len(record) == 1 and not mpc.compiled
    tanh = {"cpp.use_decompose_tanh": True}
    stack = {STACK_OPTION: True, "post_grad_custom_pre_pass": (StackBuffersMarker(),)}
    assert [_without_guard_filter(c) for c in calls] == [
        {"cpp_wrapper": True, **tanh, **stack}] + [{"cpp_wrapper": True, **tanh}] * 2 + [tanh]
    assert [c.get("fullgraph", False) for c in calls] == [True, True, False, False]
    assert torch.equal(res.U, ref.U) and torch.equal(res.cost, ref.cost)
    # fast_tanh off: the same settings without it, for every graph of the solver.
    calls.clear()
    exact = GradientMPC(LinearModel(), MPCConfig(horizon=H, fast_tanh=False), paper_cost())
    assert not exact._block_fn.fast_tanh and mpc._block_fn.fast_tanh
    with pytest.warns(RuntimeWarning, match="torch.compile failed"):
        exact.double()(x, x + 0.5)
    assert [_without_guard_filter(c) for c in calls] == [{"cpp_wrapper": True, **stack}] + [
        {"cpp_wrapper": True}] * 2 + [None]


def _without_guard_filter(call: dict) -> dict | None:
    """A recorded ``torch.compile`` call's ``options`` without the kept-trace guard filter
    (docs/method.md §5, pins), which the ahead-of-time candidates, and only they, pass."""
    options = call.get("options")
    if options is None:
        return None
    assert ("guard_filter_fn" in options) == call.get("fullgraph", False)
    return {k: v for k, v in options.items() if k != "guard_filter_fn"}


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("shape,dim", [((3, 10, 2), 1), ((3, 4, 20, 2), 2), ((2, 1, 1, 2), 2)])
def test_rolled_increments_equal_diff_bit_for_bit(shape, dim, dtype):
    """The MPC's increments ``P - where(k > 0, roll(P, 1), 0)`` (``control/mpc.py``; written
    so to avoid a compiled over-read, docs/method.md §11 trap 15) are ``diff(P, prepend=0)``:
    the same values and gradients, bit for bit, and ``cumsum`` gives ``P`` back."""
    from i2ris_torch.control.mpc import _increments

    g = torch.Generator().manual_seed(1)
    P = torch.randn(*shape, generator=g, dtype=F64).to(dtype).requires_grad_(True)
    W = torch.randn(*shape, generator=g, dtype=F64).to(dtype)
    rolled = _increments(P, dim)
    plain = torch.diff(P, dim=dim, prepend=torch.zeros_like(P.narrow(dim, 0, 1)))
    assert torch.equal(rolled, plain)
    torch.testing.assert_close(rolled.cumsum(dim), P, rtol=0, atol=1e-5 if dtype != F64 else 1e-12)
    (g_rolled,) = torch.autograd.grad((torch.sin(rolled) * W).sum(), P)
    (g_plain,) = torch.autograd.grad((torch.sin(plain) * W).sum(), P)
    assert torch.equal(g_rolled, g_plain)


class _NaNModel(nn.Module):
    """A model that is NaN for every input (a diverged identifier, a user's bug)."""

    def forward(self, x, u):
        return x + u * float("nan")


@pytest.mark.parametrize("optimizer", ["lbfgs", "torch_lbfgs", "adam"])
@pytest.mark.parametrize("parallel", [True, False])
def test_a_model_that_is_nan_everywhere_keeps_the_start_and_reports_a_nan_cost(optimizer,
                                                                               parallel):
    """No NaN reaches the plant: every solver keeps the start sequence where no trial point
    is finite (before, ``torch_lbfgs`` stepped into NaN controls)."""
    mpc = GradientMPC(_NaNModel(), eager_cfg(horizon=5, max_iterations=5, optimizer=optimizer,
                                             parallel_line_search=parallel, hold_start=False))
    mpc.reset(2)
    mpc.U.fill_(0.001)
    res = mpc(torch.zeros(2, 2), torch.ones(2, 2))
    assert torch.equal(res.u, torch.full((2, 2), 0.001))
    assert torch.isnan(res.cost).all()
    assert torch.isfinite(mpc.U).all()


class _SqrtModel(nn.Module):
    """Finite everywhere, with an infinite derivative at ``u = 0``."""

    def forward(self, x, u):
        return x + 5.0 * u.abs().sqrt()


@pytest.mark.parametrize("optimizer", ["lbfgs", "torch_lbfgs", "adam"])
def test_a_gradient_that_is_not_finite_at_the_start_keeps_it_and_flags_grad_norm(optimizer):
    """The documented contract: no step is defined, so the start is kept (finite controls,
    finite cost), 0 iterations, and grad_norm is NaN: the flag."""
    mpc = GradientMPC(_SqrtModel(), eager_cfg(horizon=5, max_iterations=5, optimizer=optimizer))
    res = mpc(torch.zeros(2, 2), torch.ones(2, 2))
    assert torch.equal(res.u, torch.zeros(2, 2))
    assert torch.isfinite(res.cost).all() and torch.isfinite(mpc.U).all()
    assert torch.equal(res.iterations, torch.zeros(2, dtype=res.iterations.dtype))
    assert torch.isnan(res.grad_norm).all()


def test_a_saved_mpc_loads_into_a_fresh_controller():
    """The warm start takes the saved batch size (before: a size-mismatch error unless
    reset(B) came first), and the loaded controller continues as the saved one."""
    a = GradientMPC(LinearModel(), eager_cfg(horizon=5, max_iterations=20))
    x, target = torch.zeros(3, 2, dtype=F64), torch.ones(3, 2, dtype=F64)
    a(x, target)
    # double(): load_state_dict copies into the module's dtype, as any nn.Module does.
    b = GradientMPC(LinearModel(), eager_cfg(horizon=5, max_iterations=20)).double()
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.U, b.U)
    assert torch.equal(a(x, target).U, b(x, target).U)


@pytest.mark.parametrize("parallel", [True, False])
def test_a_warm_start_on_the_limit_is_pulled_inside_and_leaves_it(parallel):
    """docs/method.md §6: the warm start is mapped to v with a 1e-3 margin inside an active
    limit, since exactly on it (v = π/2) the gradient in v vanishes and the solver could not
    move. Without the hold start, a warm start with every increment at +a on a linear plant
    whose optimum is interior must leave the limit: its cost falls by orders of magnitude
    (slowly from there: active limits converge slowly in P, so no closed-form match here)."""
    mpc = GradientMPC(LinearModel(), eager_cfg(horizon=H, hold_start=False,
                                               parallel_line_search=parallel),
                      paper_cost()).double()
    a = mpc.limits.max_increment
    on_limit = torch.full((1, H, 2), a, dtype=F64)
    v = inverse_reparametrize_controls(on_limit, mpc.limits, None)
    torch.testing.assert_close(torch.sin(v), torch.full_like(v, 1.0 - 1e-3), rtol=0, atol=1e-15)
    x = torch.zeros(1, 2, dtype=F64)
    target = torch.tensor([[1.0, -0.5]], dtype=F64)
    J_warm = mpc.evaluate(x, on_limit, mpc.expand_target(x, target))[1]
    mpc.warm_start(on_limit)
    res = mpc(x, target)
    assert (res.cost < 1e-3 * J_warm).all(), (res.cost, J_warm)
    assert (res.iterations > 1).all()


@pytest.mark.parametrize("parallel", [True, False])
def test_grad_norm_is_the_euclidean_norm_of_the_gradient_in_p(parallel):
    """``grad_norm`` is ||grad_P J|| over the episode's rows (docs/method.md §6), checked on
    an unconverged solve (2 iterations) against autograd through the map written out here:
    v = diff(P), u = a sin(v), x_k = x_0 + g sum_{j<=k} u_j."""
    h = 6
    plant = LinearModel()
    mpc = GradientMPC(plant, eager_cfg(horizon=h, max_iterations=2,
                                       parallel_line_search=parallel),
                      paper_cost()).double()
    a = mpc.limits.max_increment
    x = torch.tensor([[1.0, -2.0]], dtype=F64)
    target = torch.tensor([[4.0, 1.0]], dtype=F64)
    res = mpc(x, target)
    assert (res.U.abs() < a).all()
    P = torch.asin(res.U / a).cumsum(1).requires_grad_(True)  # (1, h, D)
    V = torch.diff(P, dim=1, prepend=torch.zeros_like(P[:, :1]))
    states = x.unsqueeze(1) + plant.gain * (a * torch.sin(V)).cumsum(1)
    err = states - target.unsqueeze(1)
    J = (Q * err.square().sum(1) + R * (a * torch.sin(V)).square().sum(1)
         + QH * err[:, -1].square())  # (1, D), per-DoF rows
    (grad,) = torch.autograd.grad(J.sum(), P)
    assert grad.abs().max() > 1e-3  # not converged: the norm is a real check
    torch.testing.assert_close(res.grad_norm, grad.reshape(1, -1).norm(dim=-1), rtol=1e-6,
                               atol=0)


def test_the_relaxed_solution_is_kept_per_row_and_only_inside_the_motor_range():
    """docs/method.md §6: a row of the relaxation (``u = a sin v``) is kept when every running
    angle is inside the motor range, the limit itself included, and each (episode, DoF) row
    is judged alone; a joint row needs all its DoFs inside."""
    mpc = GradientMPC(LinearModel(), eager_cfg(horizon=4), paper_cost()).double()
    lim = mpc.limits
    theta = torch.tensor([[lim.motor_max - 0.125, lim.motor_min + 0.125]], dtype=F64)
    for step, inside in ((0.125, True), (0.125 + 1e-9, False), (-0.1, True)):
        U = torch.zeros(1, 4, 2, dtype=F64)
        U[0, 2] = torch.tensor([step, -step], dtype=F64)  # exact in binary: 3.375 + 0.125
        P = inverse_reparametrize_controls(U, lim, None, margin=0.0).cumsum(1)
        assert torch.equal(mpc._controls(P, None), U)
        rows = mpc._to_rows(P.unsqueeze(1), per_dof=True)[:, 0]
        assert mpc._feasible(rows, theta, per_dof=True).tolist() == [inside, inside]
        U[0, 2, 1] = 0.0  # only DoF 0 moves
        P = inverse_reparametrize_controls(U, lim, None, margin=0.0).cumsum(1)
        rows = mpc._to_rows(P.unsqueeze(1), per_dof=True)[:, 0]
        assert mpc._feasible(rows, theta, per_dof=True).tolist() == [inside, True]
        joint = mpc._to_rows(P.unsqueeze(1), per_dof=False)[:, 0]
        assert mpc._feasible(joint, theta, per_dof=False).tolist() == [inside]


@pytest.mark.parametrize("parallel", [True, False])
def test_a_start_near_the_motor_range_reaches_the_interior_optimum(parallel):
    """0.05 rad below motor_max (and above motor_min), with targets that move both motors
    away from the limits: the optimum is interior (its running angles stay inside the range),
    so it is the closed form of the linear plant, which the default solver must reach. With
    the exact map alone (before the relaxation ran first) the parallel solve stopped at its
    100 iterations at 660x the optimal cost (8.84 vs 0.0134); from 0.2 rad away it took 29."""
    plant = LinearModel()
    mpc = GradientMPC(plant, eager_cfg(horizon=H, parallel_line_search=parallel),
                      paper_cost()).double()
    theta = torch.tensor([[3.45, -3.45]], dtype=F64)
    x = torch.zeros(1, 2, dtype=F64)
    target = torch.tensor([[-3.0, 3.0]], dtype=F64)
    U_star = torch.stack([torch.tensor(_closed_form(float(plant.gain[d]), 0.0,
                                                    np.full(H, target[0, d].item())))
                          for d in range(2)], -1).unsqueeze(0)
    angle = theta.unsqueeze(1) + U_star.cumsum(1)
    assert (angle.abs() < mpc.limits.motor_max).all() and (U_star.abs() < 0.2).all()
    J_star = mpc.evaluate(x, U_star, mpc.expand_target(x, target))[1]
    res = mpc(x, target, theta=theta)
    torch.testing.assert_close(res.cost, J_star, rtol=1e-6, atol=1e-12)
    assert res.extras["iterations_per_row"].max() < mpc.cfg.max_iterations


@pytest.mark.parametrize("parallel", [True, False])
def test_one_row_at_the_motor_range_and_one_inside_each_reach_their_optimum(parallel):
    """Per-(episode, DoF) rows: DoF 0's target lies beyond motor_max (its relaxed solution
    leaves the range, so it is solved again with the exact map, against SLSQP), DoF 1's
    optimum is interior (kept from the relaxation, the closed form). The exact pass must
    neither move the kept row nor lose the iterations of the first pass."""
    plant = LinearModel()
    mpc = GradientMPC(plant, eager_cfg(horizon=H, parallel_line_search=parallel),
                      paper_cost()).double()
    x = torch.tensor([[40.0, 0.0]], dtype=F64)
    theta = torch.tensor([[3.3, -3.45]], dtype=F64)
    target = torch.tensor([[50.0, 3.0]], dtype=F64)
    res = mpc(x, target, theta=theta)
    angle = theta.unsqueeze(1) + res.U.cumsum(1)
    assert angle.max() <= mpc.limits.motor_max and angle.min() >= mpc.limits.motor_min
    assert angle[0, :, 0].max() == pytest.approx(mpc.limits.motor_max, abs=1e-9)
    targets = mpc.expand_target(x, target)
    u_star = torch.tensor(_closed_form(float(plant.gain[1]), 0.0, targets[0, :, 1].numpy()))
    torch.testing.assert_close(res.U[0, :, 1], u_star, rtol=0, atol=1e-6)
    # SLSQP from u = 0 stopped at 758.16 / 0.3205 where this solve reaches 756.02 / 0.0165
    # (SciPy 1.17); started from this solve's answer it must find nothing cheaper.
    U_ref, _ = _scipy_reference(mpc, x, targets, res.U.clone(), theta, constrained=True)
    J_ref = mpc.evaluate(x, U_ref, targets)[1]
    assert res.cost[0, 0] <= J_ref[0, 0] * (1 + 1e-6), (res.cost, J_ref)
    # The first pass is the solve without theta: the same starts and map (its increments
    # written with diff instead of the rolled form: the same values, gradients to an ulp).
    relaxed = GradientMPC(plant, eager_cfg(horizon=H, parallel_line_search=parallel),
                          paper_cost()).double()(x, target)
    first = relaxed.extras["iterations_per_row"][0]
    per_row = res.extras["iterations_per_row"][0]
    assert per_row[0] > first[0] > 0 and per_row[1] == first[1] > 0
    # Which rows the exact map solved again: DoF 0 only; none without theta.
    assert res.extras["exact_map_rows"].tolist() == [[True, False]]
    assert relaxed.extras["exact_map_rows"].tolist() == [[False, False]]
    torch.testing.assert_close(res.U[0, :, 1], relaxed.U[0, :, 1], rtol=0, atol=1e-12)


def test_the_cheaper_of_two_exact_solves_is_taken_per_row_with_both_counts():
    """``_cheaper`` (docs/method.md §6, motor range): per row the lower finite value, the
    first result on ties and where the second is NaN, the iterations of both."""
    from i2ris_torch.control.mpc import _cheaper
    from i2ris_torch.control.optim import BatchedOptimResult

    def result(values, scale):
        v = torch.tensor(values, dtype=F64)
        return BatchedOptimResult(scale * torch.ones(4, 3, dtype=F64), v,
                                  -scale * torch.ones(4, 3, dtype=F64),
                                  torch.tensor([1, 2, 3, 4]), torch.tensor([10, 20, 30, 40]))

    nan = float("nan")
    a, b = result([1.0, 2.0, nan, 5.0], 1.0), result([0.5, 2.0, 3.0, nan], 2.0)
    out = _cheaper(a, b)
    assert out.x[:, 0].tolist() == [2.0, 1.0, 2.0, 1.0]
    assert out.grad[:, 0].tolist() == [-2.0, -1.0, -2.0, -1.0]
    assert out.value.tolist() == [0.5, 2.0, 3.0, 5.0]
    assert out.iterations.tolist() == [2, 4, 6, 8] and out.evaluations.tolist() == [20, 40, 60, 80]


def test_a_row_that_leaves_the_motor_range_ends_no_worse_than_the_exact_map_from_its_start():
    """The shipped identifier, near motor_max on both DoFs; yaw's relaxed solution runs past
    the range. The exact map from that solution clipped onto the range ended at 1318.6 where
    the exact map from the warm or hold start ends at 98.8 (a review probe of 2026-12-24):
    the solve must end no worse than that exact-map solve, which it runs as one of its two."""
    from i2ris_torch.control.optim import parallel_lbfgs
    from i2ris_torch.models.rbf import RBFIdentifier

    ident = RBFIdentifier.pretrained().double()
    ident.reset(1)
    mpc = GradientMPC(ident, eager_cfg(horizon=H), paper_cost()).double()
    x = torch.tensor([[4.932884443663795, 11.474797298464885]], dtype=F64)
    target = torch.tensor([[2.68810580647758, 23.75771978967513]], dtype=F64)
    theta = torch.tensor([[3.440968240051371, 3.366320835456505]], dtype=F64)
    targets = mpc.expand_target(x, target)
    relaxed = GradientMPC(ident, eager_cfg(horizon=H), paper_cost()).double()(x, target)
    angle = theta.unsqueeze(1) + relaxed.U.cumsum(1)
    assert (angle.amax(1) > mpc.limits.motor_max).tolist() == [[False, True]]
    c = mpc.cfg
    with torch.no_grad():
        X, f, g = mpc._start_fn(mpc._nominal(x), x, targets, theta, True)
        alone = parallel_lbfgs(lambda Xt: mpc._trial_value_and_grad(Xt, x, targets, theta, True),
                               X, c.max_iterations, c.tolerance_grad, c.tolerance_change,
                               c.history_size, c.max_step, start=(f, g))
    res = mpc(x, target, theta=theta)
    assert res.cost[0, 1] <= alone.value[1] * (1 + 1e-9), (res.cost, alone.value)
    assert res.cost[0, 1] < 200.0  # measured 97.07 (and 98.78 for the exact map alone)
    after = theta.unsqueeze(1) + res.U.cumsum(1)
    assert after.max() <= mpc.limits.motor_max and res.U.abs().max() <= mpc.limits.max_increment
