"""Tests of MPPI's adaptive-search switches (docs/method.md §5): what each one computes.

Switches: per-DoF sampling std adapted from the weighted samples (``noise_adaptation``),
feed-forward through the model's inverse (``feedforward``), several MPPI iterations per step
(``iterations``) and AR(1) noise along the horizon (``noise_smoothing``). Every default must
reproduce the plain step bit for bit. Eager except the compiled tests at the end.
"""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from torch import Tensor, nn

from i2ris_torch.config import ControlLimits, MPPIConfig
from i2ris_torch.control.base import per_dof_cost, project_controls, rollout, shift_warm_start
from i2ris_torch.control.cost import QuadraticCost
from i2ris_torch.control.counter_noise import mppi_noise
from i2ris_torch.control.mppi import (
    MPPI,
    adaptive_temperature,
    ar1_noise,
    feedforward_controls,
    mppi_step,
)
from tests.helpers import LinearModel

H = 6
D = 2
GAIN = (20.0, 18.0)


class CubicModel(nn.Module):
    """``x + g u + c u^3``: monotone and nonlinear in ``u`` (Newton needs several steps)."""

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        """``(..., D), (..., D) -> (..., D)``."""
        return x + 20.0 * u + 400.0 * u**3 + 0.01 * x * u


def _cfg(**kw) -> MPPIConfig:
    base = dict(num_samples=64, horizon=H, noise_std=0.02, compile=False, sampling="gaussian",
                adaptive_temperature=True, include_nominal=True)
    base.update(kw)
    return MPPIConfig(**base)


def _preview(B: int, k: int = 0, speed: float = 0.8) -> Tensor:
    """``(B, H, D)`` ramp targets, different per episode and DoF."""
    j = torch.arange(1, H + 1, dtype=torch.float32)[None, :, None] + k
    scale = torch.tensor([1.0, -0.7])[None, None, :] * (1.0 + 0.3 * torch.arange(B))[:, None,
                                                                                       None]
    return speed * j * scale


def _closed_loop(cfg: MPPIConfig, model: nn.Module, steps: int = 6, B: int = 3,
                 seed: int = 0) -> list:
    ctrl = MPPI(model, cfg, QuadraticCost())
    ctrl.reset(B)
    g = torch.Generator().manual_seed(seed)
    x = torch.zeros(B, D)
    theta = torch.zeros(B, D)
    out = []
    for k in range(steps):
        r = ctrl(x, _preview(B, k), generator=g, theta=theta)
        out.append(r)
        x = model(x, r.u)
        theta = theta + r.u
    return out


def _reference_step(dynamics, cost, x, targets, eps, U, theta, *, limits, noise_std,
                    target_ess_fraction, iterations):
    """The plain step as it was before the search switches (Gaussian, nominal, adaptive)."""
    samples = U[:, None] + noise_std * eps
    samples = torch.cat([U[:, None], samples[:, 1:]], dim=1)
    samples = project_controls(samples, limits, theta)
    states = rollout(dynamics, x, samples)
    sc = per_dof_cost(cost(states, samples, targets[:, None]), states.shape[:2]
                      + states.shape[3:])
    weights, ess, temp, valid = adaptive_temperature(sc, target_ess_fraction, iterations)
    U_new = (weights.unsqueeze(2) * samples).sum(dim=1)
    U_new = project_controls(torch.where(valid.unsqueeze(1), U_new, U), limits, theta)
    return {"U": U_new, "U_next": shift_warm_start(U_new), "samples": samples,
            "weights": weights, "ess": ess, "temperature": temp}


# ------------------------------------------------------------------------------------------
# Defaults are today's step, bit for bit
# ------------------------------------------------------------------------------------------


def test_defaults_equal_the_plain_step_bit_for_bit():
    limits = ControlLimits()
    B, M = 3, 64
    g = torch.Generator().manual_seed(3)
    x = torch.randn(B, D, generator=g)
    targets = x[:, None] + torch.randn(B, H, D, generator=g)
    eps = torch.randn(B, M, H, D, generator=g)
    U = 0.05 * torch.randn(B, H, D, generator=g)
    theta = torch.tensor([[0.0, 3.45], [-3.45, 0.1], [1.0, -1.0]])
    model, cost = LinearModel(GAIN), QuadraticCost()
    ref = _reference_step(model, cost, x, targets, eps, U, theta, limits=limits,
                          noise_std=0.02, target_ess_fraction=0.1, iterations=12)
    out = mppi_step(model, cost, x, targets, eps, U, torch.zeros(B, D), theta, limits=limits,
                    sampling="gaussian", noise_std=0.02, include_nominal=True, temperature=1.0,
                    adaptive=True, target_ess_fraction=0.1, iterations=12)
    for k, v in ref.items():
        assert torch.equal(out[k], v), k
    assert torch.equal(out["sigma"], torch.full((B, D), 0.02))


@pytest.mark.parametrize("sampling", ["gaussian", "random_walk"])
def test_neutral_switches_equal_defaults_bit_for_bit(sampling):
    neutral = dict(noise_adaptation=0.0, feedforward="off", iterations=1, noise_smoothing=0.0,
                   noise_std_min=0.001, noise_std_max=0.5, noise_adaptation_center="old")
    a = _closed_loop(_cfg(sampling=sampling), LinearModel(GAIN))
    b = _closed_loop(_cfg(sampling=sampling, **neutral), LinearModel(GAIN))
    for ra, rb in zip(a, b, strict=True):
        for name in ("u", "U", "cost", "predicted", "sample_costs", "weights", "ess"):
            assert torch.equal(getattr(ra, name), getattr(rb, name)), name
        assert torch.equal(ra.extras["samples"], rb.extras["samples"])


# ------------------------------------------------------------------------------------------
# (b) feed-forward through the model's inverse
# ------------------------------------------------------------------------------------------


def test_feedforward_inverts_a_linear_model_exactly_within_limits():
    B = 2
    g = torch.tensor(GAIN, dtype=torch.float64)
    x = torch.tensor([[1.0, -2.0], [0.5, 0.0]], dtype=torch.float64)
    r = torch.cumsum(torch.rand(B, H, D, dtype=torch.float64), dim=1) + x[:, None]
    U0 = torch.zeros(B, H, D, dtype=torch.float64)
    u = feedforward_controls(LinearModel(GAIN), x, r, U0, None, ControlLimits(), 1)
    prev = torch.cat([x[:, None], r[:, :-1]], dim=1)
    torch.testing.assert_close(u, (r - prev) / g, rtol=0, atol=1e-9)
    # ... so the model's rollout hits every target.
    torch.testing.assert_close(rollout(LinearModel(GAIN), x, u), r, rtol=0, atol=1e-8)


def test_feedforward_clips_to_the_limits_and_catches_up():
    limits = ControlLimits(max_increment=0.1)
    x = torch.zeros(1, D, dtype=torch.float64)
    # A jump of 3 deg needs 0.15 rad on pitch (gain 20): clipped to 0.1, the rest follows.
    r = torch.full((1, H, D), 3.0, dtype=torch.float64)
    u = feedforward_controls(LinearModel(GAIN), x, r, torch.zeros(1, H, D, dtype=torch.float64),
                             None, limits, 2)
    assert u.abs().max() <= 0.1 + 1e-15
    torch.testing.assert_close(u[0, :2, 0], torch.tensor([0.1, 0.05], dtype=torch.float64))
    torch.testing.assert_close(rollout(LinearModel(GAIN), x, u)[0, 1:], r[0, 1:])
    # With the motor angle at its upper end no positive increment is allowed.
    theta = torch.tensor([[limits.motor_max, 0.0]], dtype=torch.float64)
    u = feedforward_controls(LinearModel(GAIN), x, r, torch.zeros_like(r), theta, limits, 2)
    assert torch.all(u[..., 0] <= 1e-15) and torch.all(theta[:, None] + u.cumsum(1)
                                                        <= limits.motor_max + 1e-12)


def test_feedforward_newton_converges_on_a_nonlinear_model():
    x = torch.zeros(2, D, dtype=torch.float64)
    r = _preview(2, speed=0.6).double()
    u = feedforward_controls(CubicModel(), x, r, torch.zeros_like(r), None, ControlLimits(), 4)
    torch.testing.assert_close(rollout(CubicModel(), x, u), r, rtol=0, atol=1e-6)


def test_feedforward_sample_and_nominal_modes():
    B = 2
    model = LinearModel(GAIN)
    x = torch.zeros(B, D)
    ff = feedforward_controls(model, x, _preview(B), torch.zeros(B, H, D), None,
                              ControlLimits(), 2)
    eps = mppi_noise((B, 64, H, D), torch.Generator().manual_seed(0), x)
    # "sample": the last sample is the feed-forward sequence, sample 0 stays the nominal.
    c = MPPI(model, _cfg(feedforward="sample"), QuadraticCost())
    res = c(x, _preview(B), generator=torch.Generator().manual_seed(0))
    assert torch.equal(res.extras["samples"][:, -1], ff)
    assert torch.equal(res.extras["samples"][:, 0], torch.zeros(B, H, D))
    # "nominal": samples are centred on it (0.02 eps from ff, inside the limits here).
    c = MPPI(model, _cfg(feedforward="nominal", noise_std=0.001), QuadraticCost())
    res = c(x, _preview(B), generator=torch.Generator().manual_seed(0))
    assert torch.equal(res.extras["samples"][:, 0], ff)
    torch.testing.assert_close(res.extras["samples"][:, 1:], (ff[:, None] + 0.001 * eps)[:, 1:])
    # "mixture": the first half around the warm start (0 here), the second half around ff.
    c = MPPI(model, _cfg(feedforward="mixture", noise_std=0.001), QuadraticCost())
    res = c(x, _preview(B), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(res.extras["samples"][:, 1:32], 0.001 * eps[:, 1:32])
    torch.testing.assert_close(res.extras["samples"][:, 32:], ff[:, None] + 0.001 * eps[:, 32:])
    # "nominal" with a blend: the centre is U + blend (ff - U).
    c = MPPI(model, _cfg(feedforward="nominal", feedforward_blend=0.25), QuadraticCost())
    c.reset(B)
    c.U = torch.full((B, H, D), 0.01)
    ff = feedforward_controls(model, x, _preview(B), c.U, None, ControlLimits(), 2)
    res = c(x, _preview(B), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(res.extras["samples"][:, 0], 0.01 + 0.25 * (ff - 0.01))


# ------------------------------------------------------------------------------------------
# (c) several MPPI iterations per step
# ------------------------------------------------------------------------------------------


def test_two_iterations_equal_two_chained_single_steps():
    limits, model, cost = ControlLimits(), LinearModel(GAIN), QuadraticCost()
    B, M = 2, 32
    g = torch.Generator().manual_seed(1)
    x = torch.randn(B, D, generator=g)
    targets = x[:, None] + _preview(B)
    eps = torch.randn(B, 2, M, H, D, generator=g)
    U = torch.zeros(B, H, D)
    kw = dict(limits=limits, sampling="gaussian", noise_std=0.02, include_nominal=True,
              temperature=1.0, adaptive=True, target_ess_fraction=0.1, iterations=12)
    both = mppi_step(model, cost, x, targets, eps, U, U[:, 0], None, mppi_iterations=2, **kw)
    one = mppi_step(model, cost, x, targets, eps[:, 0], U, U[:, 0], None, **kw)
    two = mppi_step(model, cost, x, targets, eps[:, 1], one["U"], U[:, 0], None, **kw)
    for k in ("U", "U_next", "samples", "weights", "ess", "predicted", "cost"):
        assert torch.equal(both[k], two[k]), k


def test_iterations_draw_per_episode_noise_batch_reproduces_single_episodes():
    cfg = _cfg(iterations=3, noise_adaptation=0.3, feedforward="sample", noise_smoothing=0.5)
    model = LinearModel(GAIN)
    x = torch.tensor([[0.0, 1.0], [2.0, -1.0]])
    target = _preview(2)
    batched = MPPI(model, cfg, QuadraticCost())
    rb = batched(x, target, generator=[torch.Generator().manual_seed(s) for s in (5, 6)])
    for b, s in enumerate((5, 6)):
        single = MPPI(model, cfg, QuadraticCost())
        rs = single(x[b:b + 1], target[b:b + 1], generator=[torch.Generator().manual_seed(s)])
        torch.testing.assert_close(rs.U[0], rb.U[b], rtol=1e-6, atol=1e-7)
        torch.testing.assert_close(single.sigma[0], batched.sigma[b], rtol=1e-6, atol=1e-8)


# ------------------------------------------------------------------------------------------
# (d) AR(1) noise along the horizon
# ------------------------------------------------------------------------------------------


def test_ar1_noise_closed_form_and_statistics():
    beta = 0.7
    n = torch.randn((20000, H, D), generator=torch.Generator().manual_seed(0),
                    dtype=torch.float64)
    e = ar1_noise(n, beta)
    # Closed form: e_k = beta^k n_0 + sqrt(1 - beta^2) sum_{1<=j<=k} beta^(k-j) n_j.
    k = torch.arange(H, dtype=torch.float64)
    L = torch.where(k[:, None] >= k[None, :], beta ** (k[:, None] - k[None, :]),
                    torch.zeros(H, H, dtype=torch.float64)) * math.sqrt(1 - beta**2)
    L[:, 0] = beta**k
    torch.testing.assert_close(e, torch.einsum("kj,bjd->bkd", L, n), rtol=0, atol=1e-12)
    torch.testing.assert_close((L**2).sum(1), torch.ones(H, dtype=torch.float64))  # var 1
    var = e.var(dim=0)
    lag1 = (e[:, 1:] * e[:, :-1]).mean(0)
    assert torch.allclose(var, torch.ones_like(var), atol=0.05)
    assert torch.allclose(lag1, torch.full_like(lag1, beta), atol=0.03)
    assert ar1_noise(n, 0.0) is n


def test_smoothed_samples_deviate_by_ar1_noise():
    model = LinearModel(GAIN)
    c = MPPI(model, _cfg(noise_smoothing=0.9, noise_std=0.001), QuadraticCost())
    x = torch.zeros(2, D)
    res = c(x, _preview(2, speed=0.01), generator=torch.Generator().manual_seed(0))
    eps = mppi_noise((2, 64, H, D), torch.Generator().manual_seed(0), x)
    torch.testing.assert_close(res.extras["samples"][:, 1:], 0.001 * ar1_noise(eps, 0.9)[:, 1:])


# ------------------------------------------------------------------------------------------
# (a) per-DoF sampling std from the weighted samples
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("center", ["new", "old"])
def test_sigma_update_is_the_smoothed_weighted_std(center):
    alpha = 0.4
    cfg = _cfg(noise_adaptation=alpha, noise_adaptation_center=center, noise_std_min=1e-4,
               noise_std_max=1.0)
    c = MPPI(LinearModel(GAIN), cfg, QuadraticCost())
    x = torch.zeros(2, D)
    c.reset(2)
    U_old = c.U.clone()
    res = c(x, _preview(2), generator=torch.Generator().manual_seed(0))
    centre = res.U if center == "new" else U_old
    s = (res.weights * (res.extras["samples"] - centre[:, None]).square().mean(2)).sum(1).sqrt()
    expected = (1 - alpha) * 0.02 + alpha * s
    torch.testing.assert_close(c.sigma, expected, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(res.extras["noise_std"], expected, rtol=1e-5, atol=1e-7)
    assert c.sigma.shape == (2, D) and not torch.equal(c.sigma[:, 0], c.sigma[:, 1])


def test_sigma_converges_to_the_weighted_std_of_a_flat_problem():
    # A cost that does not depend on u gives uniform weights: the weighted std about the
    # new nominal (the sample mean) is the sample std, sigma * sqrt(1 - 1/M) in expectation
    # with the nominal sample (zero deviation) removed, so sigma stays at sigma_0 up to noise.
    class Flat(nn.Module):
        def forward(self, states, controls, targets):
            return torch.zeros(states.shape[:2] + states.shape[3:])

    M = 4096
    cfg = _cfg(num_samples=M, include_nominal=False, noise_adaptation=1.0, noise_std=0.01,
               noise_std_max=1.0)
    c = MPPI(LinearModel(GAIN), cfg, Flat())
    x = torch.zeros(1, D)
    g = torch.Generator().manual_seed(0)
    # With alpha = 1 sigma is each step's estimate from the last: the std of M H samples
    # has a relative standard error of 1 / sqrt(2 M H) = 0.45% (M = 4096, H = 6), so each
    # step's ratio is checked to 5 of them, rather than the drift compounded over 5 steps.
    se = (2 * M * H) ** -0.5
    c.reset(1)
    for _ in range(5):
        before = c.sigma.clone()
        c(x, _preview(1), generator=g)
        torch.testing.assert_close(c.sigma / before, torch.ones(1, D), rtol=5 * se, atol=0)


def test_sigma_clipped_and_reset():
    # Far targets: the weighted mean moves by much more than sigma, so about the old centre
    # the weighted deviation is large and sigma grows; about the new one it shrinks.
    grow = MPPI(LinearModel(GAIN), _cfg(noise_adaptation=1.0, noise_adaptation_center="old",
                                        noise_std_max=0.03), QuadraticCost())
    shrink = MPPI(LinearModel(GAIN), _cfg(noise_adaptation=1.0, noise_std_min=0.015),
                  QuadraticCost())
    x = torch.zeros(2, D)
    g = torch.Generator().manual_seed(0)
    clipped = torch.zeros(2, D, dtype=torch.bool)
    for _ in range(5):
        grow(x, _preview(2, speed=5.0), generator=g)
        shrink(x, _preview(2, speed=5.0), generator=g)
        # The clip binds (every entry reaches it within five steps; seeds 0-3 checked) and
        # holds.
        assert torch.all(grow.sigma <= 0.03) and torch.all(shrink.sigma >= 0.015)
        clipped |= grow.sigma == 0.03
    assert torch.all(clipped)
    assert torch.all(shrink.sigma < 0.02)
    grow.reset(2)
    assert torch.equal(grow.sigma, torch.full((2, D), 0.02))
    with pytest.raises(ValueError, match="noise_std_min"):
        _cfg(noise_std_min=0.1, noise_std_max=0.05)


# ------------------------------------------------------------------------------------------
# All switches: limits, finiteness, compiled = eager
# ------------------------------------------------------------------------------------------

SWITCHES = [
    dict(noise_adaptation=0.3),
    dict(noise_adaptation=0.3, noise_adaptation_center="old"),
    dict(feedforward="nominal"),
    dict(feedforward="sample"),
    dict(feedforward="mixture", feedforward_blend=0.5),
    dict(feedforward="nominal", feedforward_blend=0.5, iterations=2),
    dict(iterations=3),
    dict(noise_smoothing=0.8),
    dict(noise_adaptation=0.2, feedforward="nominal", iterations=2, noise_smoothing=0.5),
    dict(sampling="random_walk", iterations=2, feedforward="sample", noise_smoothing=0.5),
]


@pytest.mark.parametrize("kw", SWITCHES)
def test_limits_kept_and_finite(kw):
    limits = ControlLimits(max_increment=0.05)
    c = MPPI(CubicModel(), _cfg(**kw), QuadraticCost(), limits=limits)
    x = torch.zeros(2, D)
    theta = torch.tensor([[limits.motor_max - 0.02, limits.motor_min + 0.01]])
    theta = theta.expand(2, D).contiguous()
    g = torch.Generator().manual_seed(0)
    for k in range(4):
        r = c(x, _preview(2, k, speed=3.0), generator=g, theta=theta)
        for t in (r.u, r.U, r.cost, r.predicted, r.extras["samples"], r.extras["noise_std"]):
            assert torch.isfinite(t).all()
        assert r.extras["samples"].abs().max() <= limits.max_increment + 1e-7
        motor = theta[:, None, None] + r.extras["samples"].cumsum(2)
        assert motor.max() <= limits.motor_max + 1e-6 and motor.min() >= limits.motor_min - 1e-6
        x = CubicModel()(x, r.u)
        theta = theta + r.u


def test_compiled_equals_eager_for_every_switch():
    """One compiled controller with every switch on, and the plain one (slow: compiles)."""
    for kw in (dict(noise_adaptation=0.3, feedforward="sample", iterations=2,
                    noise_smoothing=0.5),
               dict(feedforward="nominal", noise_adaptation=0.2,
                    noise_adaptation_center="old")):
        with warnings.catch_warnings(record=True):
            warnings.simplefilter("always")
            comp = _closed_loop(_cfg(compile=True, num_samples=32, **kw), CubicModel(),
                                steps=3, B=2)
        eager = _closed_loop(_cfg(num_samples=32, **kw), CubicModel(), steps=3, B=2)
        for rc, re in zip(comp, eager, strict=True):
            for name in ("u", "U", "cost", "predicted", "weights"):
                torch.testing.assert_close(getattr(rc, name), getattr(re, name), rtol=1e-4,
                                           atol=1e-5, msg=name)
            torch.testing.assert_close(rc.extras["noise_std"], re.extras["noise_std"],
                                       rtol=1e-4, atol=1e-6)


def test_compiled_default_equals_compiled_neutral_switches_bit_for_bit():
    neutral = dict(noise_adaptation=0.0, feedforward="off", iterations=1, noise_smoothing=0.0)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        a = _closed_loop(_cfg(compile=True, num_samples=32), LinearModel(GAIN), steps=3)
        b = _closed_loop(_cfg(compile=True, num_samples=32, **neutral), LinearModel(GAIN),
                         steps=3)
    for ra, rb in zip(a, b, strict=True):
        for name in ("u", "U", "cost", "weights", "ess"):
            assert torch.equal(getattr(ra, name), getattr(rb, name)), name



def test_random_walk_samples_only_the_first_iteration():
    """docs/method.md §5 ``iterations``: the paper's random walk starts the first iteration at
    ``u_prev``; every later iteration samples, with fresh noise, Gaussian around the previous
    iteration's weighted mean."""
    limits, model, cost = ControlLimits(), LinearModel(GAIN), QuadraticCost()
    B, M, sigma = 2, 32, 0.02
    g = torch.Generator().manual_seed(4)
    x = torch.randn(B, D, generator=g)
    targets = x[:, None] + _preview(B)
    eps = torch.randn(B, 2, M, H, D, generator=g)
    U = torch.zeros(B, H, D)
    u_prev = torch.tensor([[0.05, -0.03], [0.0, 0.1]])
    kw = dict(limits=limits, noise_std=sigma, include_nominal=False, temperature=1.0,
              adaptive=True, target_ess_fraction=0.1, iterations=12)
    both = mppi_step(model, cost, x, targets, eps, U, u_prev, None, mppi_iterations=2,
                     sampling="random_walk", **kw)
    one = mppi_step(model, cost, x, targets, eps[:, 0], U, u_prev, None,
                    sampling="random_walk", **kw)
    expected = project_controls(one["U"][:, None] + sigma * eps[:, 1], limits)
    torch.testing.assert_close(both["samples"], expected, rtol=0, atol=1e-7)
    two = mppi_step(model, cost, x, targets, eps[:, 1], one["U"], u_prev, None,
                    sampling="gaussian", **kw)
    for k in ("U", "samples", "weights", "ess"):
        assert torch.equal(both[k], two[k]), k
