"""Tests of the batched MPPI policy (docs/method.md §5).

Toy dynamics: a scalar-per-DoF linear model (closed-form finite-horizon optimum) and a small
module of the RBF identifier's form ``x + (phi(x, u) w) u`` with fixed random centres and
per-episode weights. Everything runs eager except the one compiled-equals-eager test.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import warnings

import numpy as np
import pytest
import torch
from torch import nn

from i2ris_torch.config import ControlLimits, MPPIConfig
from i2ris_torch.control.cost import QuadraticCost
from i2ris_torch.control.counter_noise import counter_normal, draw_keys, mppi_noise
from i2ris_torch.control.mppi import MPPI, adaptive_temperature, softmin_weights
from i2ris_torch.control.stack_buffers import STACK_OPTION
from tests.helpers import LinearModel

H = 8
D = 2


class RBFForm(nn.Module):
    """``x + (phi(x, u) . w) u`` with fixed random centres; weights ``(B, D, N)`` per episode,
    broadcast over the sample dims (the identifier's form, docs/method.md §3). Its weights are
    parameters that require grad, so a kept autograd graph would show."""

    def __init__(self, batch: int, num_basis: int = 10, seed: int = 0) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.register_buffer("centers", torch.randn(D, num_basis, 2, generator=g))
        self.register_buffer("scale", torch.tensor([0.1, 20.0]))  # x ~ 10 deg, u ~ 0.05 rad
        self.w = nn.Parameter(20.0 + 4.0 * torch.randn(batch, D, num_basis, generator=g))

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        s = torch.stack([x * self.scale[0], u * self.scale[1]], dim=-1)  # (..., D, 2)
        phi = torch.exp(-(s.unsqueeze(-2) - self.centers).square().sum(-1))  # (..., D, N)
        w = self.w.view(self.w.shape[0], *([1] * (x.ndim - 2)), D, -1)
        return x + (phi * w).sum(-1) * u


def _cfg(**kw) -> MPPIConfig:
    base = dict(num_samples=64, horizon=H, noise_std=0.02, compile=False,
                sampling="gaussian", temperature=1.0)
    base.update(kw)
    return MPPIConfig(**base)


def _tol(dtype: torch.dtype) -> float:
    return 1e-5 if dtype == torch.float32 else 1e-12


def _inputs(B: int, device, dtype, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = (5.0 * torch.randn(B, D, generator=g)).to(device, dtype)
    target = (x + 2.0 * torch.randn(B, D, generator=g).to(device, dtype))
    return x, target


# ------------------------------------------------------------------------------------------
# Weights, temperature
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("sampling", ["random_walk", "gaussian"])
@pytest.mark.parametrize("adaptive", [False, True])
def test_result_shapes_and_weights_sum_to_one(device, dtype, sampling, adaptive):
    B, M = 3, 64
    ctrl = MPPI(RBFForm(B), _cfg(sampling=sampling, adaptive_temperature=adaptive),
                QuadraticCost()).to(device)
    x, target = _inputs(B, device, dtype)
    r = ctrl(x, target, generator=torch.Generator().manual_seed(1))
    assert r.u.shape == (B, D) and r.U.shape == (B, H, D) and r.predicted.shape == (B, H, D)
    assert r.cost.shape == (B, D) and r.ess.shape == (B, D) and r.temperature.shape == (B, D)
    assert r.sample_costs.shape == (B, M, D) and r.weights.shape == (B, M, D)
    assert r.extras["samples"].shape == (B, M, H, D)
    # Built without the dataclass's __init__ (ControlResult._from_fields): every field set,
    # the MPC's left None, still frozen.
    assert set(vars(r)) == {f.name for f in dataclasses.fields(r)}
    assert r.iterations is None and r.grad_norm is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.u = r.U  # type: ignore[misc]
    for t in (r.u, r.U, r.cost, r.predicted, r.weights, r.ess):
        assert t.dtype == dtype and t.device.type == device.type and torch.isfinite(t).all()
    assert (r.weights >= 0).all()
    torch.testing.assert_close(r.weights.sum(1), torch.ones(B, D, dtype=dtype, device=device),
                               rtol=0, atol=_tol(dtype) * 10)
    assert torch.equal(r.U[:, 0], r.u)
    assert ((r.ess >= 1 - 1e-4) & (r.ess <= M + 1e-3)).all()
    # ESS = 1 / sum rho^2 (docs/method.md §5).
    torch.testing.assert_close(r.ess, 1 / r.weights.square().sum(1))
    # U is the weighted mean of the samples, per DoF.
    mean = (r.weights.unsqueeze(2) * r.extras["samples"]).sum(1)
    torch.testing.assert_close(r.U, mean, rtol=1e-5, atol=1e-7)
    # predicted and cost are those of the returned sequence under the model.
    xk, states = x, []
    for k in range(H):
        xk = ctrl.dynamics(xk.unsqueeze(1), r.U[:, k:k + 1]).squeeze(1)
        states.append(xk)
    torch.testing.assert_close(r.predicted, torch.stack(states, 1), rtol=1e-5, atol=1e-5)
    cost = ctrl.cost(r.predicted, r.U, target.unsqueeze(1))
    torch.testing.assert_close(r.cost, cost, rtol=1e-5, atol=1e-5)


def test_per_dof_weights_are_independent():
    """Each DoF weights its own samples (docs/method.md §11): DoF 1's costs do not move DoF
    0's U."""
    B = 2
    x = torch.zeros(B, D, dtype=torch.float64)
    t0 = torch.tensor([[1.0, 2.0], [1.0, 2.0]], dtype=torch.float64)
    t1 = torch.tensor([[1.0, -7.0], [1.0, 5.0]], dtype=torch.float64)
    outs = []
    for t in (t0, t1):
        ctrl = MPPI(LinearModel(gain=(1.0, 0.5)), _cfg(temperature=0.1), QuadraticCost())
        outs.append(ctrl(x, t, generator=torch.Generator().manual_seed(3)))
    torch.testing.assert_close(outs[0].U[..., 0], outs[1].U[..., 0], rtol=0, atol=1e-15)
    assert not torch.allclose(outs[0].U[..., 1], outs[1].U[..., 1])


def test_joint_cost_is_broadcast_over_dofs():
    class JointCost(nn.Module):
        def forward(self, states, controls, targets):
            return (states - targets).square().sum((-1, -2)) + controls.square().sum((-1, -2))

    gain = torch.tensor([1.0, 0.5], dtype=torch.float64)
    ctrl = MPPI(LinearModel(gain=(1.0, 0.5)), _cfg(), JointCost())
    x, target = _inputs(2, "cpu", torch.float64)
    r = ctrl(x, target, generator=torch.Generator().manual_seed(0))
    # The joint cost of every sample, by hand, is reported on both DoFs.
    samples = r.extras["samples"]  # (B, M, H, D)
    states = x[:, None, None] + gain * samples.cumsum(2)
    joint = (states - target[:, None, None]).square().sum((-1, -2)) + samples.square().sum(
        (-1, -2))
    for d in range(D):
        torch.testing.assert_close(r.sample_costs[..., d], joint, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(r.weights[..., 0], r.weights[..., 1], rtol=0, atol=0)
    torch.testing.assert_close(r.cost[:, 0], r.cost[:, 1], rtol=0, atol=0)
    pred_joint = (r.predicted - target[:, None]).square().sum((-1, -2)) + r.U.square().sum(
        (-1, -2))
    torch.testing.assert_close(r.cost[:, 0], pred_joint, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("lam", [1e-6, 1e-2, 1.0, 1e3])
def test_softmin_finite_for_extreme_temperatures_and_costs(dtype, lam):
    g = torch.Generator().manual_seed(0)
    costs = torch.rand(4, 50, D, generator=g, dtype=torch.float64) * 1e8
    costs[0] = torch.rand(50, D, generator=g, dtype=torch.float64)  # small spread
    costs = costs.to(dtype)
    w, ess, valid = softmin_weights(costs, lam)
    assert torch.isfinite(w).all() and torch.isfinite(ess).all() and valid.all()
    assert (w >= 0).all()
    torch.testing.assert_close(w.sum(1), torch.ones(4, D, dtype=dtype), rtol=0,
                               atol=_tol(dtype) * 10)
    best = costs.argmin(1)
    if lam == 1e-6:  # best-of-M: one-hot at the argmin
        assert torch.equal(w.argmax(1), best)
        torch.testing.assert_close(ess, torch.ones_like(ess), rtol=0, atol=1e-4)
    if lam == 1e3:  # spread <= 1 in column 0: nearly uniform there
        assert (ess[0] > 49.9).all()


def test_temperature_to_zero_returns_lowest_cost_sample(dtype):
    B, M = 3, 128
    ctrl = MPPI(RBFForm(B), _cfg(num_samples=M, temperature=1e-6), QuadraticCost())
    x, target = _inputs(B, "cpu", dtype)
    r = ctrl(x, target, generator=torch.Generator().manual_seed(5))
    best = r.sample_costs.argmin(1)  # (B, D)
    samples = r.extras["samples"]
    for b in range(B):
        for d in range(D):
            torch.testing.assert_close(r.U[b, :, d], samples[b, best[b, d], :, d],
                                       rtol=0, atol=_tol(dtype))
    # ... and, as lambda grows, the mean of all samples.
    ctrl = MPPI(LinearModel(gain=(1.0, 0.5)), _cfg(num_samples=M, temperature=1e3),
                QuadraticCost())
    x0 = torch.zeros(B, D, dtype=dtype)
    r = ctrl(x0, x0 + 0.01, generator=torch.Generator().manual_seed(5))
    assert (r.ess > 0.999 * M).all()  # cost spread ~1e-2 << lambda
    torch.testing.assert_close(r.U, r.extras["samples"].mean(1), rtol=0, atol=1e-5)


def test_adaptive_temperature_holds_target_ess(dtype):
    g = torch.Generator().manual_seed(0)
    M = 512
    costs = (torch.rand(3, M, D, generator=g, dtype=torch.float64) ** 3 * 1e4).to(dtype)
    # Spread 100 on a large offset (float32 resolves 0.06 there: few ties at the minimum).
    costs[2, :, 1] = (torch.rand(M, generator=g, dtype=torch.float64) * 100 + 1e6).to(dtype)
    for frac in (0.02, 0.1, 0.5):
        w, ess, lam, valid = adaptive_temperature(costs, frac, iterations=20)
        assert valid.all() and (lam > 0).all() and torch.isfinite(lam).all()
        torch.testing.assert_close(w.sum(1), torch.ones(3, D, dtype=dtype), rtol=0, atol=1e-5)
        ratio = ess / (frac * M)
        assert (ratio >= 1 - 1e-3).all() and (ratio < 1.02).all(), ratio
        # The weights are the fixed-temperature softmin at the returned lambda.
        w2, _, _ = softmin_weights(costs, lam.unsqueeze(1))
        torch.testing.assert_close(w, w2, rtol=1e-3, atol=1e-6)


def test_nan_and_inf_sample_costs_get_zero_weight(dtype):
    class BadSamples(nn.Module):
        """Quadratic cost with NaN for sample 3 and inf for sample 5 (DoF 0 all NaN in
        episode 1)."""

        def forward(self, states, controls, targets):
            c = QuadraticCost()(states, controls, targets).clone()
            if c.shape[1] > 5:
                c[:, 3] = float("nan")
                c[:, 5] = float("inf")
                c[1, :, 0] = float("nan")
            return c

    B = 2
    ctrl = MPPI(LinearModel(gain=(1.0, 0.5)), _cfg(), BadSamples())
    x, target = _inputs(B, "cpu", dtype)
    ctrl.reset(B)
    ctrl.U = torch.full((B, H, D), 0.01, dtype=dtype)
    r = ctrl(x, target, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(r.U).all() and torch.isfinite(r.u).all()
    assert (r.weights[:, 3] == 0).all() and (r.weights[:, 5] == 0).all()
    torch.testing.assert_close(r.weights[0].sum(0), torch.ones(D, dtype=dtype))
    # Every sample of (episode 1, DoF 0) non-finite: previous nominal kept, reported.
    assert r.extras["all_invalid"].tolist() == [[False, False], [True, False]]
    assert (r.weights[1, :, 0] == 0).all() and r.ess[1, 0] == 0
    torch.testing.assert_close(r.U[1, :, 0], torch.full((H,), 0.01, dtype=dtype))
    assert torch.isfinite(ctrl.U).all()


def test_adaptive_temperature_with_finite_costs_further_apart_than_the_dtype():
    """Two finite costs 4e38 apart overflow J - min J to inf in float32; as the spread that
    made every weight NaN (inf / inf), the control NaN and ``all_invalid`` False."""
    costs = torch.tensor([[[-2e38], [0.0], [1.0], [2e38]]])  # (B=1, M=4, D=1)
    weights, ess, temp, valid = adaptive_temperature(costs, 0.5, 30)
    assert torch.isfinite(weights).all() and torch.isfinite(temp).all() and valid.all()
    torch.testing.assert_close(weights.sum(1), torch.ones(1, 1))
    assert weights[0, 3, 0] == 0  # out of range of the best: no weight, as a non-finite cost


class RangeLimited(nn.Module):
    """A user's model that is finite only for ``|u| <= 0.1`` rad (a fit that refuses to
    extrapolate), NaN outside."""

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        y = x + 20.0 * u
        return torch.where(u.abs() <= 0.1, y, torch.full_like(y, float("nan")))


@pytest.mark.parametrize("feedforward", ["mixture", "sample", "nominal"])
def test_feedforward_through_a_model_that_is_not_finite_never_gives_nan(feedforward):
    """A far previewed target sends the feed-forward Newton step where the model is NaN: that
    NaN reached the samples (a zero weight times NaN is NaN in the mean) and, as the centre of
    ``nominal``, the kept fallback, so the control and every later warm start were NaN."""
    cfg = MPPIConfig(num_samples=64, horizon=3, sampling="gaussian", noise_std=0.01,
                     compile=False, feedforward=feedforward)
    ctrl = MPPI(RangeLimited(), cfg, QuadraticCost())
    ctrl.reset(1)
    target = torch.full((1, 3, 2), 30.0)
    r = ctrl(torch.zeros(1, 2), target, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(r.u).all() and torch.isfinite(ctrl.U).all()
    if feedforward == "nominal":  # every sample around the inverse is NaN: warm start kept
        assert r.extras["all_invalid"].all() and (r.U == 0).all()
    else:
        assert not r.extras["all_invalid"].any()


class Float64Cost(nn.Module):
    """A user's cost with float64 weights under a float32 controller."""

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("w", torch.tensor([1.0, 1.0], dtype=torch.float64))

    def forward(self, states: torch.Tensor, controls: torch.Tensor,
                targets: torch.Tensor) -> torch.Tensor:
        return ((states - targets).square() * self.w).sum(-2)


def test_a_cost_of_another_dtype_keeps_the_controllers_dtype():
    """Its float64 costs promoted the weights and the mean U, and the predicted rollout
    then blamed the (float32) model for returning float64."""
    ctrl = MPPI(LinearModel(), MPPIConfig(num_samples=8, horizon=3, compile=False),
                Float64Cost())
    r = ctrl(torch.zeros(1, 2), torch.tensor([[5.0, -3.0]]),
             generator=torch.Generator().manual_seed(0))
    assert r.u.dtype == r.U.dtype == r.cost.dtype == r.sample_costs.dtype == torch.float32
    assert ctrl.U.dtype == torch.float32


# ------------------------------------------------------------------------------------------
# Sampling, limits, warm start, targets
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("sampling", ["random_walk", "gaussian"])
@pytest.mark.parametrize("include_nominal", [False, True])
def test_sampling_modes_follow_spec(sampling, include_nominal):
    B, M, sigma = 2, 16, 0.01
    cfg = _cfg(num_samples=M, sampling=sampling, noise_std=sigma,
               include_nominal=include_nominal)
    ctrl = MPPI(LinearModel(gain=(1.0, 0.5)), cfg, QuadraticCost())
    ctrl.reset(B)
    U0 = 0.02 * torch.randn(B, H, D, generator=torch.Generator().manual_seed(9),
                            dtype=torch.float64)
    u_prev = torch.tensor([[0.05, -0.03], [0.0, 0.1]], dtype=torch.float64)
    ctrl.U, ctrl.u_prev = U0.clone(), u_prev.clone()
    x, target = _inputs(B, "cpu", torch.float64)
    r = ctrl(x, target, generator=torch.Generator().manual_seed(4))
    eps = mppi_noise((B, M, H, D), torch.Generator().manual_seed(4), x)
    if sampling == "random_walk":  # u_0 = u_prev + s eps_0, u_k = u_{k-1} + s eps_k
        expected = u_prev[:, None, None] + sigma * eps.cumsum(2)
    else:  # u = U + s eps around the warm-started nominal
        expected = U0[:, None] + sigma * eps
    if include_nominal:
        expected[:, 0] = U0
    expected = expected.clamp(-ctrl.limits.max_increment, ctrl.limits.max_increment)
    torch.testing.assert_close(r.extras["samples"], expected, rtol=0, atol=1e-15)


def test_warm_start_shifts_left_and_repeats_last():
    ctrl = MPPI(LinearModel(gain=(1.0, 0.5)), _cfg(), QuadraticCost())
    x, target = _inputs(2, "cpu", torch.float64)
    r = ctrl(x, target, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(ctrl.U[:, :-1], r.U[:, 1:], rtol=0, atol=0)
    torch.testing.assert_close(ctrl.U[:, -1], r.U[:, -1], rtol=0, atol=0)
    torch.testing.assert_close(ctrl.u_prev, r.u, rtol=0, atol=0)
    ctrl.reset(2)
    assert (ctrl.U == 0).all() and (ctrl.u_prev == 0).all()


def test_preview_of_constant_target_equals_held_target():
    ctrl_a = MPPI(RBFForm(2), _cfg(), QuadraticCost())
    ctrl_b = MPPI(RBFForm(2), _cfg(), QuadraticCost())
    x, target = _inputs(2, "cpu", torch.float64)
    ra = ctrl_a(x, target, generator=torch.Generator().manual_seed(2))
    rb = ctrl_b(x, target.unsqueeze(1).expand(-1, H, -1).clone(),
                generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(ra.U, rb.U, rtol=0, atol=0)
    preview = target.unsqueeze(1) + torch.linspace(0, 3, H, dtype=torch.float64)[None, :, None]
    rc = ctrl_b(x, preview, generator=torch.Generator().manual_seed(2))
    # A preview is tracked step by step: sample costs against x_d[k], by hand.
    samples = rc.extras["samples"]
    xk, states = x.unsqueeze(1).expand(-1, samples.shape[1], -1), []
    for k in range(H):
        xk = ctrl_b.dynamics(xk, samples[:, :, k])
        states.append(xk)
    expected = QuadraticCost()(torch.stack(states, 2), samples, preview[:, None])
    torch.testing.assert_close(rc.sample_costs, expected, rtol=1e-12, atol=1e-12)
    held = QuadraticCost()(torch.stack(states, 2), samples, target[:, None, None])
    assert not torch.allclose(rc.sample_costs, held)


@pytest.mark.parametrize("sampling", ["random_walk", "gaussian"])
def test_bounds_kept_with_theta(device, dtype, sampling):
    limits = ControlLimits(max_increment=0.05, motor_min=-1.0, motor_max=1.0)
    B, M = 3, 256
    cfg = _cfg(num_samples=M, sampling=sampling, noise_std=0.5)
    ctrl = MPPI(LinearModel(), cfg, QuadraticCost(), limits=limits).to(device)
    theta = torch.tensor([[0.98, -0.99], [1.0, -1.0], [0.0, 0.5]], dtype=dtype, device=device)
    x = torch.zeros(B, D, dtype=dtype, device=device)
    far = torch.tensor([[80.0, -80.0], [80.0, -80.0], [-80.0, 80.0]], dtype=dtype,
                       device=device)
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    for _ in range(3):
        r = ctrl(x, far, generator=torch.Generator().manual_seed(0), theta=theta)
        for seq, view in ((r.extras["samples"], theta[:, None, None]), (r.U, theta[:, None])):
            assert (seq.abs() <= limits.max_increment + tol).all()
            angle = view + seq.cumsum(-2)
            assert (angle <= limits.motor_max + tol).all()
            assert (angle >= limits.motor_min - tol).all()
        assert (ctrl.U.abs() <= limits.max_increment + tol).all()
        theta = (theta + r.u).clamp(limits.motor_min, limits.motor_max)
    # Without theta only the increment limit applies.
    r = ctrl(x, far, generator=torch.Generator().manual_seed(0))
    assert (r.extras["samples"].abs() <= limits.max_increment + tol).all()


# ------------------------------------------------------------------------------------------
# Optimality: scalar linear plant against the closed-form finite-horizon optimum
# ------------------------------------------------------------------------------------------


def _finite_horizon_optimum(b: float, q: float, r: float, qh: float, x0: float, xd: float,
                            horizon: int) -> np.ndarray:
    """Exact minimiser (float64) of sum_k q (x_{k+1}-xd)^2 + r u_k^2 + qh (x_H-xd)^2 with
    x_{k+1} = x_k + b u_k: a linear least-squares problem in u (= the LQR solution)."""
    L = np.tril(np.ones((horizon, horizon)))
    A = np.vstack([math.sqrt(q) * b * L, math.sqrt(r) * np.eye(horizon),
                   math.sqrt(qh) * b * np.ones((1, horizon))])
    y = np.concatenate([math.sqrt(q) * (xd - x0) * np.ones(horizon), np.zeros(horizon),
                        [math.sqrt(qh) * (xd - x0)]])
    return np.linalg.lstsq(A, y, rcond=None)[0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_first_action_matches_lqr_optimum(seed):
    """M = 4096, Gaussian sampling around zero, adaptive temperature (ESS 0.5 % of M).

    Horizon 2: the self-normalised estimate targets the mean of N(0, s^2) exp(-J/lambda),
    whose bias (lambda / 2 s^2 against the Hessian) and importance-sampling variance (the
    ESS shrinks geometrically with the horizon) both stay inside 5 % there. Measured over
    seeds 0-9: largest error 3.4 % (mean -0.5 %); at H = 3 single seeds reach 5-8 %, so
    H = 2 is where a one-step 5 % claim holds for M = 4096.
    """
    horizon, b, q, r, qh = 2, [1.0, 2.0], 1.0, 1.0, 1.0
    x0, xd = [0.0, 0.0], [1.0, -1.0]
    cfg = MPPIConfig(num_samples=4096, horizon=horizon, noise_std=1.0, sampling="gaussian",
                     adaptive_temperature=True, target_ess_fraction=0.005, compile=False)
    ctrl = MPPI(LinearModel(gain=b), cfg, QuadraticCost(q, r, qh),
                limits=ControlLimits(max_increment=10.0))
    res = ctrl(torch.tensor([x0], dtype=torch.float64), torch.tensor([xd], dtype=torch.float64),
               generator=torch.Generator().manual_seed(seed))
    for d in range(D):
        u_star = _finite_horizon_optimum(b[d], q, r, qh, x0[d], xd[d], horizon)
        rel = abs(res.u[0, d].item() / u_star[0] - 1.0)
        assert rel < 0.05, (d, res.u[0, d].item(), u_star[0], rel)


@pytest.mark.parametrize("source", ["counter", "torch"])
def test_matches_pytorch_mppi_on_the_same_noise(source):
    """Independent implementation (pytorch_mppi): same linear plant, cost, temperature and
    noise (the counter-based noise of the default ``noise_source``, or ``torch.randn``'s);
    zero nominal, so its perturbation-cost term vanishes and the two updates agree."""
    mppi_lib = pytest.importorskip("pytorch_mppi")
    M, sigma, lam, b, xd = 256, 0.3, 0.5, 0.7, 1.5
    q, r, qh = 0.2, 0.6, 17.0
    gen = torch.Generator().manual_seed(11)
    if source == "counter":
        eps = counter_normal(draw_keys(gen, 1, torch.device("cpu")), (M, H, 1), torch.float64)
    else:
        eps = torch.randn((1, M, H, 1), generator=gen, dtype=torch.float64)
    ours = MPPI(LinearModel(gain=(b,)), MPPIConfig(num_samples=M, horizon=H, noise_std=sigma,
                                             temperature=lam, sampling="gaussian",
                                             compile=False, noise_source=source),
                QuadraticCost(q, r, qh))
    res = ours(torch.zeros(1, 1, dtype=torch.float64),
               torch.full((1, 1), xd, dtype=torch.float64),
               generator=torch.Generator().manual_seed(11))

    lib = mppi_lib.MPPI(
        lambda s, a: s + b * a,
        lambda s, a: q * (s - xd).square().sum(-1) + r * a.square().sum(-1),
        nx=1, noise_sigma=torch.tensor([[sigma**2]], dtype=torch.float64), num_samples=M,
        horizon=H, lambda_=lam, u_min=torch.tensor([-0.2], dtype=torch.float64),
        u_max=torch.tensor([0.2], dtype=torch.float64),
        U_init=torch.zeros(H, 1, dtype=torch.float64),
        terminal_state_cost=lambda s, a: qh * (s[..., -1, :] - xd).square().sum(-1),
    )
    lib._sample_noise = lambda shape: sigma * eps[0]
    action = lib.command(torch.zeros(1, dtype=torch.float64))
    torch.testing.assert_close(res.sample_costs[0, :, 0], lib.cost_total, rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(res.weights[0, :, 0], lib.omega, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(res.u[0], action, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(res.U[0], lib.U, rtol=1e-9, atol=1e-12)


# ------------------------------------------------------------------------------------------
# Batching, reproducibility, devices, compile
# ------------------------------------------------------------------------------------------


def test_batched_equals_per_episode_runs(dtype):
    """With one generator per episode, B episodes in one batch reproduce B separate runs
    (warm start included, both sampling modes' state: U and u_prev)."""
    B, steps = 3, 4
    dyn = RBFForm(B).to(dtype)
    x, target = _inputs(B, "cpu", dtype)
    batched = MPPI(dyn, _cfg(sampling="random_walk", temperature=0.5), QuadraticCost())
    gens = [torch.Generator().manual_seed(100 + b) for b in range(B)]
    singles = []
    for b in range(B):
        one = RBFForm(1).to(dtype)
        with torch.no_grad():
            one.w.copy_(dyn.w[b:b + 1])
        singles.append((MPPI(one, _cfg(sampling="random_walk", temperature=0.5),
                             QuadraticCost()), torch.Generator().manual_seed(100 + b)))
    xs = x.clone()
    for _ in range(steps):
        rb = batched(xs, target, generator=gens)
        for b, (ctrl, g) in enumerate(singles):
            r1 = ctrl(xs[b:b + 1], target[b:b + 1], generator=g)
            torch.testing.assert_close(rb.U[b:b + 1], r1.U, rtol=1e-6, atol=_tol(dtype))
            torch.testing.assert_close(rb.weights[b:b + 1], r1.weights, rtol=1e-5,
                                       atol=_tol(dtype))
        with torch.no_grad():
            xs = dyn(xs, rb.u)


def test_seeded_runs_identical_and_episodes_independent():
    def run(seed):
        ctrl = MPPI(RBFForm(2), _cfg(), QuadraticCost())
        x = torch.zeros(2, D, dtype=torch.float64)
        t = torch.ones(2, D, dtype=torch.float64)
        g = torch.Generator().manual_seed(seed)
        return [ctrl(x, t, generator=g).U for _ in range(3)]

    a, b, c = run(7), run(7), run(8)
    for ua, ub, uc in zip(a, b, c, strict=True):
        assert torch.equal(ua, ub)
        assert not torch.equal(ua, uc)
    # One generator for the batch: two identical episodes still draw different noise.
    ctrl = MPPI(LinearModel(gain=(1.0, 1.0)), _cfg(), QuadraticCost())
    r = ctrl(torch.zeros(2, D), torch.ones(2, D), generator=torch.Generator().manual_seed(0))
    assert not torch.allclose(r.extras["samples"][0], r.extras["samples"][1])


def test_generator_on_other_device_and_dtype_follow_inputs(device):
    ctrl = MPPI(LinearModel(gain=(1.0, 0.5)).to(device), _cfg(), QuadraticCost()).to(device)
    x = torch.zeros(2, D, device=device, dtype=torch.float64)
    r = ctrl(x, x + 1, generator=torch.Generator().manual_seed(0))  # CPU generator
    assert r.u.device.type == device.type and r.u.dtype == torch.float64
    assert ctrl.U.dtype == torch.float64 and ctrl.U.device.type == device.type
    # The noise is the CPU generator's, copied over: Gaussian samples around U = 0.
    eps = mppi_noise((2, 64, H, D), torch.Generator().manual_seed(0), x)
    expected = (0.02 * eps).clamp(-ctrl.limits.max_increment, ctrl.limits.max_increment)
    torch.testing.assert_close(r.extras["samples"], expected, rtol=0, atol=0)


@pytest.mark.parametrize(("layout", "source"),
                         [("never", "counter"), ("always", "counter"), ("never", "torch")])
def test_compiled_equals_eager(layout, source):
    """The one compiled test (compile is slow): same noise, same numbers (docs/method.md §5),
    in the row-major layout and in the samples-innermost one (samples, states and costs with
    ``M`` contiguous). ``torch.randn``'s noise is the same input to both steps; the counter
    noise is computed by each (inductor's vector ``log``/``cos`` in the graph, aten's
    eagerly), within 1e-7 of each other here, and the model's cost amplifies that to
    ~3e-5 relative: its costs are compared to 1e-4 there."""
    cfg = dict(num_samples=32, horizon=4, sampling="random_walk", adaptive_temperature=True,
               noise_std=0.02, samples_innermost=layout, noise_source=source)
    x, target = _inputs(2, "cpu", torch.float32)
    theta = torch.tensor([[0.1, 3.45], [-3.45, 0.0]])
    compiled = MPPI(RBFForm(2), MPPIConfig(compile=True, **cfg), QuadraticCost())
    eager = MPPI(RBFForm(2), MPPIConfig(compile=False, **cfg), QuadraticCost())
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    with warnings.catch_warnings(record=True):  # a fallback warning means "skip" below
        warnings.simplefilter("always")
        rc_first = compiled(x, target, generator=g1, theta=theta)
        kept = {n: getattr(rc_first, n).clone()
                for n in ("U", "predicted", "sample_costs", "weights")}
        eager(x, target, generator=g2, theta=theta)
        rc = compiled(x, target, generator=g1, theta=theta)
        re = eager(x, target, generator=g2, theta=theta)
    if not compiled.compiled:
        pytest.skip("torch.compile is not available on this machine (fell back to eager)")
    for name in ("u", "U", "cost", "predicted", "sample_costs", "weights", "ess",
                 "temperature"):
        a, b = getattr(rc, name), getattr(re, name)
        rtol = 1e-4 if source == "counter" and name in ("cost", "sample_costs") else 1e-5
        torch.testing.assert_close(a, b, rtol=rtol, atol=1e-5, msg=name)
    torch.testing.assert_close(rc.extras["samples"], re.extras["samples"], rtol=0, atol=1e-7)
    torch.testing.assert_close(compiled.U, eager.U, rtol=1e-5, atol=1e-6)
    if layout == "always":
        assert rc.weights.stride(1) == 1 and rc.sample_costs.stride(1) == 1
    else:
        # A small step compiles with pooled buffers first (memory planning, docs/method.md
        # §5): the same kernels, so the same numbers bit for bit as without the pool.
        from i2ris_torch.control.compiled import CompiledFunction
        from i2ris_torch.control.mppi import mppi_step

        # And it first tries stack buffers (docs/method.md §5): the outputs stay the caller's
        # (the first call's result is unchanged by the second) and the numbers are those of
        # the step compiled with neither, bit for bit.
        assert compiled._step.memory_planning and compiled._step.stack_buffers
        assert compiled._step._compiled["cpu"][0] == 0
        for name in ("U", "predicted", "sample_costs", "weights"):
            assert torch.equal(getattr(rc_first, name), kept[name]), name
        plain = MPPI(RBFForm(2), MPPIConfig(compile=True, **cfg), QuadraticCost())
        own = plain._step
        plain._step = plain._step_threads = CompiledFunction(
            mppi_step, "MPPI", settings=own.settings, mode=own.mode, fast_tanh=own.fast_tanh,
            inline_matvec=own.inline_matvec, memory_planning=False, stack_buffers=False,
            tail_vectorisation=own.tail_vectorisation)
        g3 = torch.Generator().manual_seed(0)
        for _ in range(2):
            ro = plain(x, target, generator=g3, theta=theta)
        assert plain.compiled
        for name in ("U", "predicted", "sample_costs", "weights"):
            assert torch.equal(getattr(ro, name), getattr(rc, name)), name


def test_memory_planning_is_for_small_steps():
    from i2ris_torch.control.mppi import MEMORY_PLANNING_MAX, uses_memory_planning

    assert uses_memory_planning(_cfg(num_samples=20, horizon=20))
    assert uses_memory_planning(_cfg(num_samples=MEMORY_PLANNING_MAX // 8, horizon=8))
    assert not uses_memory_planning(_cfg(num_samples=MEMORY_PLANNING_MAX // 8 + 1, horizon=8))
    assert not uses_memory_planning(_cfg(num_samples=4096, horizon=20))
    small = MPPI(RBFForm(1), _cfg(num_samples=20, horizon=20))._step
    assert small.memory_planning and small.stack_buffers
    large = MPPI(RBFForm(1), _cfg(num_samples=1024, horizon=10))._step
    assert not large.memory_planning and not large.stack_buffers


def test_tail_vectorisation_follows_the_layout():
    """Masked loop tails are off where the step runs row-major (the DoFs innermost) and on
    where it runs samples-innermost (docs/method.md §5, tail vectorisation); the step for
    several threads is row-major."""
    row_major = MPPI(RBFForm(1), _cfg(num_samples=64, horizon=10, samples_innermost="never"))
    assert not row_major._step.tail_vectorisation
    inner = MPPI(RBFForm(1), _cfg(num_samples=64, horizon=10, samples_innermost="always"))
    assert inner._step.tail_vectorisation and inner._step_threads is inner._step

    class Flagged(RBFForm):
        samples_innermost = True

    auto = MPPI(Flagged(1), _cfg(num_samples=64, horizon=10, samples_innermost="auto"))
    assert auto._step.tail_vectorisation
    assert auto._step_threads is not auto._step and not auto._step_threads.tail_vectorisation


# ------------------------------------------------------------------------------------------
# Memory, autograd, validation, state
# ------------------------------------------------------------------------------------------


def _live_tensors() -> int:
    gc.collect()
    with warnings.catch_warnings():  # isinstance() touches deprecated module proxies
        warnings.simplefilter("ignore")
        return sum(1 for o in gc.get_objects() if isinstance(o, torch.Tensor))


def test_no_growth_and_no_graph_over_1000_calls():
    B = 2
    dyn = RBFForm(B)
    assert dyn.w.requires_grad
    ctrl = MPPI(dyn, _cfg(num_samples=8, horizon=4, adaptive_temperature=True),
                QuadraticCost())
    x, target = _inputs(B, "cpu", torch.float32)
    x.requires_grad_(True)
    g = torch.Generator().manual_seed(0)
    for _ in range(10):
        r = ctrl(x, target, generator=g)
    del r
    before = _live_tensors()
    for _ in range(1000):
        r = ctrl(x, target, generator=g)
        assert not r.u.requires_grad and r.u.grad_fn is None
    assert not ctrl.U.requires_grad and not ctrl.u_prev.requires_grad
    del r
    after = _live_tensors()
    assert after <= before, (before, after)
    # The step turns grad mode off only for itself and restores it, also when it raises.
    assert torch.is_grad_enabled()
    with torch.no_grad():
        ctrl(x, target, generator=g)
        assert not torch.is_grad_enabled()
    assert torch.is_grad_enabled()
    with pytest.raises(ValueError, match="x contains NaN"):
        ctrl(torch.full_like(x, float("nan")), target, generator=g)
    assert torch.is_grad_enabled()


def test_validation_errors_and_no_update_on_bad_input():
    ctrl = MPPI(LinearModel(gain=(1.0, 0.5)), _cfg(), QuadraticCost())
    x = torch.zeros(2, D)
    ctrl(x, x + 1, generator=torch.Generator().manual_seed(0))
    U_before = ctrl.U.clone()
    with pytest.raises(ValueError, match="x must have shape"):
        ctrl(torch.zeros(2), torch.zeros(2))
    with pytest.raises(ValueError, match="target must have shape"):
        ctrl(x, torch.zeros(3, D))
    with pytest.raises(ValueError, match="preview target"):
        ctrl(x, torch.zeros(2, H + 1, D))
    with pytest.raises(ValueError, match="theta must have shape"):
        ctrl(x, x, theta=torch.zeros(3, D))
    bad = x.clone()
    bad[0, 1] = float("nan")
    with pytest.raises(ValueError, match="x contains NaN"):
        ctrl(bad, x)
    with pytest.raises(ValueError, match="target contains NaN"):
        ctrl(x, bad)
    with pytest.raises(ValueError, match="2 generators"):
        ctrl(x, x, generator=[torch.Generator()])
    with pytest.raises(ValueError, match=r"call reset\(batch_size=3"):
        ctrl(torch.zeros(3, D), torch.zeros(3, D))
    assert torch.equal(ctrl.U, U_before)
    with pytest.raises(ValueError, match="batch_size"):
        ctrl.reset(0)


def test_state_dict_round_trip_and_dtype_move():
    a = MPPI(LinearModel(gain=(1.0, 0.5)), _cfg(), QuadraticCost())
    x = torch.zeros(2, D)
    a(x, x + 1, generator=torch.Generator().manual_seed(0))
    b = MPPI(LinearModel(gain=(1.0, 0.5)), _cfg(), QuadraticCost())
    # A fresh controller (empty buffers) and one reset to another batch size load it alike:
    # before, both were size-mismatch errors unless reset(2) came first.
    MPPI(LinearModel(gain=(1.0, 0.5)), _cfg(), QuadraticCost()).load_state_dict(a.state_dict())
    b.reset(5)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.U, b.U) and torch.equal(a.u_prev, b.u_prev)
    assert torch.equal(a.sigma, b.sigma)
    other = MPPI(LinearModel(gain=(1.0, 0.5)), _cfg(horizon=H + 1), QuadraticCost())
    with pytest.raises(RuntimeError, match="size mismatch for U"):
        other.load_state_dict(a.state_dict())  # another horizon is not a batch size
    # The loaded warm start is used: same state, same noise -> the same step.
    ra = a(x, x + 1, generator=torch.Generator().manual_seed(1))
    rb = b(x, x + 1, generator=torch.Generator().manual_seed(1))
    assert torch.equal(ra.U, rb.U) and torch.equal(a.U, b.U)
    U32 = b.U.clone()
    b.double()
    assert b.U.dtype == torch.float64 and torch.equal(b.U, U32.double())
    r = b(x.double(), x.double() + 1, generator=torch.Generator().manual_seed(0))
    assert r.u.dtype == torch.float64
    # Gaussian sampling around the converted warm start: sample = U + sigma eps, clipped.
    eps = mppi_noise((2, 64, H, D), torch.Generator().manual_seed(0), x.double())
    expected = (U32.double()[:, None] + 0.02 * eps).clamp(-0.2, 0.2)
    torch.testing.assert_close(r.extras["samples"], expected, rtol=0, atol=1e-15)


def test_runs_with_the_shipped_identifier():
    rbf = pytest.importorskip("i2ris_torch.models.rbf")
    try:
        ident = rbf.RBFIdentifier.pretrained()
    except FileNotFoundError:
        pytest.skip("identifier asset not built")
    ident.reset(3)
    ctrl = MPPI(ident, MPPIConfig(compile=False))  # paper preset
    x = torch.zeros(3, D)
    theta = torch.zeros(3, D)
    for _ in range(3):
        r = ctrl(x, x + 2.0, generator=torch.Generator().manual_seed(0), theta=theta)
        assert torch.isfinite(r.U).all() and torch.isfinite(r.cost).all()
        assert (r.u.abs() <= ctrl.limits.max_increment).all()
        with torch.no_grad():
            x = ident(x, r.u)
        theta = theta + r.u


def test_samples_innermost_layout_gives_the_same_step():
    """``samples_innermost`` (docs/method.md §5) changes only where the samples live in
    memory: with the shipped identifier in float64, ``always`` and ``never`` give the same
    step to rounding from the same noise, ``auto`` picks the layout from the module's hint
    and ``M``, and the identifier's samples-innermost path is what the rollout runs."""
    rbf = pytest.importorskip("i2ris_torch.models.rbf")
    from i2ris_torch.control.mppi import SAMPLES_INNERMOST_MIN, uses_samples_innermost

    ident = rbf.RBFIdentifier.pretrained().double()
    ident.reset(2)
    ident.weights.add_(0.3 * torch.randn(ident.weights.shape, generator=torch.Generator()
                                         .manual_seed(4), dtype=torch.float64))
    M = SAMPLES_INNERMOST_MIN
    assert uses_samples_innermost(_cfg(num_samples=M, samples_innermost="auto"), ident, 1)
    assert not uses_samples_innermost(_cfg(num_samples=M, samples_innermost="auto"), ident, 2)
    assert not uses_samples_innermost(_cfg(num_samples=M - 1, samples_innermost="auto"), ident)
    assert not uses_samples_innermost(_cfg(num_samples=M, samples_innermost="auto"), RBFForm(2))
    assert uses_samples_innermost(_cfg(num_samples=8, samples_innermost="always"), RBFForm(2))
    assert not uses_samples_innermost(_cfg(num_samples=M, samples_innermost="never"), ident)
    x, target = _inputs(2, "cpu", torch.float64)
    theta = torch.tensor([[0.1, 3.45], [-3.45, 0.0]], dtype=torch.float64)
    results = {}
    for layout in ("never", "always"):
        ctrl = MPPI(ident, _cfg(num_samples=M, samples_innermost=layout, sampling="random_walk",
                                adaptive_temperature=True)).double()
        g = torch.Generator().manual_seed(0)
        results[layout] = [ctrl(x, target, generator=g, theta=theta) for _ in range(3)]
    for a, b in zip(results["never"], results["always"], strict=True):
        for name in ("u", "U", "cost", "predicted", "sample_costs", "weights", "ess"):
            torch.testing.assert_close(getattr(b, name), getattr(a, name), rtol=1e-10,
                                       atol=1e-12, msg=name)
        assert a.extras["samples"].is_contiguous()
        assert b.extras["samples"].stride(1) == 1  # M contiguous
        # The states and costs after the rollout keep the samples innermost too.
        assert a.sample_costs.is_contiguous() and a.weights.is_contiguous()
        assert b.sample_costs.stride(1) == 1 and b.weights.stride(1) == 1
    called = []
    original = ident.model._f_hat_samples_innermost
    ident.model._f_hat_samples_innermost = lambda *a: called.append(1) or original(*a)
    threads = torch.get_num_threads()
    ctrl = MPPI(ident, _cfg(num_samples=M)).double()
    try:
        torch.set_num_threads(1)
        ctrl(x, target, generator=torch.Generator())
        assert len(called) == H  # every rollout step of the samples; not the result's rollout
        torch.set_num_threads(2)  # `auto` keeps the row-major step on several threads
        ctrl(x, target, generator=torch.Generator())
        assert len(called) == H
    finally:
        torch.set_num_threads(threads)
        del ident.model._f_hat_samples_innermost


def test_rollout_stacks_the_states_samples_innermost_on_request():
    """``rollout(..., samples_innermost=True)`` gives the same states as the row-major
    stack, held as ``(B, H, D, M)`` memory; a ``(B, H, D)`` sequence is unaffected."""
    from i2ris_torch.control.base import rollout

    model = LinearModel(gain=(1.0, 0.5))
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 2, generator=g, dtype=torch.float64)
    U = 0.1 * torch.randn(2, 5, 4, 2, generator=g, dtype=torch.float64)
    rows = rollout(model, x, U)
    inner = rollout(model, x, U, samples_innermost=True)
    assert torch.equal(inner, rows) and rows.is_contiguous()
    assert inner.stride() == (40, 1, 10, 5)  # (B, H, D, M) memory
    one = rollout(model, x, U[:, 0], samples_innermost=True)
    assert torch.equal(one, rows[:, 0]) and one.is_contiguous()


def test_compile_failure_falls_back_to_eager_once(monkeypatch):
    """A failing compiler: every setting is tried, then one RuntimeWarning and eager steps
    with the same numbers; a user error still propagates."""
    calls = []

    def broken_compile(fn, **kwargs):
        calls.append(kwargs)

        def run(*args, **kw):
            raise RuntimeError("no C++ compiler")

        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    x, target = _inputs(2, "cpu", torch.float64)
    ctrl = MPPI(LinearModel(gain=(1.0, 0.5)), _cfg(compile=True), QuadraticCost())
    ref = MPPI(LinearModel(gain=(1.0, 0.5)), _cfg(compile=False), QuadraticCost())
    with pytest.warns(RuntimeWarning, match="torch.compile failed"):
        r = ctrl(x, target, generator=torch.Generator().manual_seed(0))
    # C++-wrapper inductor with stack buffers ahead of time (a small step; pooled where they
    # do not fit), then with pooled buffers ahead of time and as plain torch.compile, then
    # without the pool, then plain inductor, each with the decomposed tanh (fast_tanh,
    # default on)
    assert not ctrl.compiled and len(calls) == 5
    assert [c["options"].get("memory_planning", False) for c in calls] == [True, True, True,
                                                                            False, False]
    assert [c["options"].get(STACK_OPTION, False) for c in calls] == [True, False, False,
                                                                       False, False]
    assert all(c["options"]["cpp.use_decompose_tanh"] for c in calls)
    # and inductor's one-row matrix-product pass (the rollout of the returned sequence)
    assert all("decompose_mm_pass" in c["options"]["post_grad_fusion_options"] for c in calls)
    calls.clear()
    with pytest.warns(RuntimeWarning, match="torch.compile failed"):
        MPPI(LinearModel(gain=(1.0, 0.5)), _cfg(compile=True, fast_tanh=False),
             QuadraticCost())(x, target, generator=torch.Generator().manual_seed(0))
    assert len(calls) == 5 and not any("cpp.use_decompose_tanh" in c.get("options", {})
                                       for c in calls)
    torch.testing.assert_close(r.U, ref(x, target, generator=torch.Generator().manual_seed(0)).U)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ctrl(x, target, generator=torch.Generator().manual_seed(0))  # no second warning

    class BadDynamics(nn.Module):
        def forward(self, x, u):
            raise ValueError("user model failed")

    ctrl = MPPI(BadDynamics(), _cfg(compile=True), QuadraticCost())
    with pytest.raises(ValueError, match="user model failed"):
        ctrl(x, target)
    assert ctrl.compiled


@pytest.mark.parametrize("iterations", [1, 2, 3, 6, 12])
def test_adaptive_temperature_is_the_upper_end_of_the_last_bracket(iterations):
    """docs/method.md §5: the bisection returns the upper end of its last bracket, so at any
    iteration count ESS >= target, and ln(lambda) lies at most one bracket width,
    ln(1e9) / 2**iterations, above the exact root (found by brentq in float64 on
    ESS(lambda) = f M)."""
    from scipy.optimize import brentq

    g = torch.Generator().manual_seed(3)
    M, frac = 200, 0.1
    costs = torch.rand(2, M, D, generator=g, dtype=torch.float64) ** 2 * 50.0
    _, ess, lam, valid = adaptive_temperature(costs, frac, iterations)
    assert valid.all()
    target = frac * M
    width = math.log(1e9) / 2**iterations
    for b in range(2):
        for d in range(D):
            delta = (costs[b, :, d] - costs[b, :, d].min()).numpy()

            def excess(log_lam: float, delta: np.ndarray = delta) -> float:
                e = np.exp(-delta / math.exp(log_lam))
                return e.sum() ** 2 / (e * e).sum() - target

            root = brentq(excess, math.log(1e-6 * delta.max()), math.log(1e3 * delta.max()),
                          xtol=1e-14)
            got = math.log(lam[b, d].item())
            assert root - 1e-9 <= got <= root + width + 1e-9, (b, d, root, got, width)
            assert ess[b, d] >= target * (1.0 - 1e-9)


def test_adaptive_temperature_targets_the_finite_samples_only():
    """The target is ``f · M_finite`` (docs/method.md §5): non-finite samples get weight 0,
    so they must not count towards the ESS asked for."""
    g = torch.Generator().manual_seed(8)
    M, frac = 120, 0.5
    costs = torch.rand(1, M, D, generator=g, dtype=torch.float64) * 10.0
    costs[0, 40:, 0] = float("inf")  # 40 finite samples: target 20
    costs[0, 90:, 1] = float("nan")  # 90 finite samples: target 45
    w, ess, lam, valid = adaptive_temperature(costs, frac, iterations=20)
    assert valid.all()
    assert (w[0, 40:, 0] == 0).all() and (w[0, 90:, 1] == 0).all()
    ratio = ess[0] / torch.tensor([20.0, 45.0], dtype=torch.float64)
    assert (ratio >= 1 - 1e-3).all() and (ratio < 1.02).all(), ratio
