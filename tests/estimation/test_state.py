"""Tip-angle estimator (SPEC §9) against an independent float64 loop of the same equations."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from i2ris_torch.config import EstimatorConfig
from i2ris_torch.estimation.state import TipAngleEstimator


class Linear(nn.Module):
    """x_next = x + g u, a model with the dynamics protocol."""

    def __init__(self, gain: float) -> None:
        super().__init__()
        self.register_buffer("gain", torch.tensor(gain))

    def forward(self, x, u):
        return x + self.gain.to(x.dtype) * u


def _reference(z, u, gain, cfg):
    """Scalar Kalman filter with online model-error variance, written out in numpy."""
    B, S, D = u.shape
    x = z[:, 0].copy()
    P = cfg.noise_law_coeff * np.abs(x) + cfg.camera_noise_var
    ms = np.zeros_like(x)
    out = []
    for k in range(S):
        xp = x + gain * u[:, k]
        r = cfg.noise_law_coeff * np.abs(xp) + cfg.camera_noise_var
        zk = z[:, k + 1]
        ok = np.isfinite(zk)
        nu = np.where(ok, zk - xp, 0.0)
        ms = np.where(ok, cfg.innovation_decay * ms + (1 - cfg.innovation_decay) * nu**2, ms)
        q = cfg.process_noise_min + np.maximum(ms - (r + P + cfg.process_noise_min), 0.0)
        Pp = P + q
        K = np.where(ok, Pp / (Pp + r), 0.0)
        x = xp + K * nu
        P = (1 - K) ** 2 * Pp + K**2 * r
        out.append(x.copy())
    return np.stack(out, 1)


def test_matches_independent_loop_float64():
    rng = np.random.default_rng(0)
    B, S, D = 3, 60, 2
    u = rng.normal(scale=0.05, size=(B, S, D))
    truth = np.cumsum(np.concatenate([np.zeros((B, 1, D)), 25.0 * u], 1), 1) + 2.0
    z = truth + rng.normal(scale=0.3, size=truth.shape)
    z[0, 10, 1] = np.nan  # a dropped measurement: predict only
    cfg = EstimatorConfig()
    est = TipAngleEstimator(Linear(20.0), cfg).double()  # model gain error 20 vs 25
    est.reset(torch.from_numpy(z[:, 0]))
    got = torch.stack(
        [est.step(torch.from_numpy(u[:, k]), torch.from_numpy(z[:, k + 1])) for k in range(S)],
        1,
    ).numpy()
    np.testing.assert_allclose(got, _reference(z, u, 20.0, cfg), rtol=1e-10, atol=1e-10)
    assert (est.process_noise > cfg.process_noise_min).any()  # model error was detected


def test_estimate_beats_raw_measurement_with_a_good_model(generator):
    B, S = 64, 200
    u = 0.02 * torch.randn(B, S, 2, generator=generator, dtype=torch.float64)
    truth = torch.cat([torch.zeros(B, 1, 2, dtype=torch.float64), 20.0 * u.cumsum(1)], 1)
    z = truth + 0.5 * torch.randn(truth.shape, generator=generator, dtype=torch.float64)
    est = TipAngleEstimator(Linear(20.0), EstimatorConfig(camera_noise_var=0.25)).double()
    est.reset(z[:, 0])
    xs = torch.stack([est.step(u[:, k], z[:, k + 1]) for k in range(S)], 1)
    err_est = (xs - truth[:, 1:]).square().mean().sqrt()
    err_raw = (z[:, 1:] - truth[:, 1:]).square().mean().sqrt()
    assert err_est < 0.5 * err_raw


def test_all_missing_is_pure_prediction_and_finite():
    est = TipAngleEstimator(Linear(20.0))
    est.reset(torch.zeros(2, 2))
    nan = torch.full((2, 2), float("nan"))
    x = est.step(torch.full((2, 2), 0.1), nan)
    torch.testing.assert_close(x, torch.full((2, 2), 2.0))
    assert torch.isfinite(est.P).all()


def test_bad_shapes():
    est = TipAngleEstimator(Linear(1.0))
    with pytest.raises(ValueError, match="z0"):
        est.reset(torch.zeros(3))
    est.reset(torch.zeros(2, 2))
    with pytest.raises(ValueError, match="shape"):
        est.step(torch.zeros(2, 3), torch.zeros(2, 2))
