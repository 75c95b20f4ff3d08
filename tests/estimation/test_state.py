"""Tip-angle estimator (docs/method.md §7), checked against references that do not share its code:

- with the model-error adaptation inert, filterpy's ``KalmanFilter`` (dim_x = 1 per DoF, F = 1,
  the control through ``B u`` of the linear model ``x + g u``, H = 1, R = c |x_pred| + r, Q = q);
- with the adaptation active, the same filterpy filter driven by the documented law for q_k;
- the closed-form fixed point of the scalar Riccati recursion for a constant measurement;
- the missing-measurement (NaN) and shape rules.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter

from i2ris_torch.config import EstimatorConfig, NoiseConfig
from i2ris_torch.estimation.state import TipAngleEstimator
from tests.helpers import LinearModel

GAIN = (20.0, 18.0)  # LinearModel's default g per DoF [deg/rad]


def _data(seed: int, B: int = 3, S: int = 60, true_gain: float = 25.0, u_scale: float = 0.05,
          z_std: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Measurements ``z (B, S+1, D)`` of a plant with slope ``true_gain`` (the model's g is
    GAIN: a model error), increments ``u (B, S, D)``; a few dropped measurements (NaN)."""
    rng = np.random.default_rng(seed)
    u = rng.normal(scale=u_scale, size=(B, S, 2))
    truth = np.cumsum(np.concatenate([np.zeros((B, 1, 2)), true_gain * u], 1), 1) + 2.0
    z = truth + rng.normal(scale=z_std, size=truth.shape)
    z[0, 10, 1] = np.nan  # a dropped measurement: predict only
    z[2, 30:33, 0] = np.nan  # three in a row
    return z, u


def _filterpy(z0: float, g: float, p0: float, q: float) -> KalmanFilter:
    kf = KalmanFilter(dim_x=1, dim_z=1, dim_u=1)
    kf.x = np.array([[z0]])
    kf.P = np.array([[p0]])
    kf.F = np.array([[1.0]])
    kf.B = np.array([[g]])
    kf.H = np.array([[1.0]])
    kf.Q = np.array([[q]])
    return kf


def _run(est: TipAngleEstimator, z: np.ndarray, u: np.ndarray):
    """Estimates, variances and process noise per step, each ``(B, S, D)``."""
    est.reset(torch.from_numpy(z[:, 0]))
    xs, Ps, qs = [], [], []
    for k in range(u.shape[1]):
        xs.append(est.step(torch.from_numpy(u[:, k]), torch.from_numpy(z[:, k + 1])).clone())
        Ps.append(est.P.clone())
        qs.append(est.process_noise.clone())
    return (torch.stack(xs, 1).numpy(), torch.stack(Ps, 1).numpy(), torch.stack(qs, 1).numpy())


@pytest.mark.parametrize("noise", [NoiseConfig(process_coeff=0.03, camera_var=0.05),
                                   NoiseConfig(process_coeff=0.0, camera_var=0.2)],
                         ids=["noise_law", "camera_only"])
def test_equals_filterpy_when_the_adaptation_is_inert(noise: NoiseConfig):
    """innovation_decay = 1 - 1e-9: the running mean of nu^2 stays below 1e-5 deg^2, far below
    r + P (r >= camera_var), so q_model = 0 and q_k = process_noise_min at every step; the
    estimator is then the textbook scalar filter (float64, 1e-9)."""
    z, u = _data(0)
    B, S, D = u.shape
    q_min = 0.004
    cfg = EstimatorConfig(process_noise_min=q_min, innovation_decay=1.0 - 1e-9)
    est = TipAngleEstimator(LinearModel(GAIN), cfg, noise=noise).double()
    xs, Ps, qs = _run(est, z, u)
    assert (qs == q_min).all()  # the premise: no model-error term
    c, r_cam = noise.process_coeff, noise.camera_var
    for b in range(B):
        for d in range(D):
            kf = _filterpy(z[b, 0, d], GAIN[d], c * abs(z[b, 0, d]) + r_cam, q_min)
            for k in range(S):
                kf.predict(u=np.array([[u[b, k, d]]]))
                R = c * abs(kf.x[0, 0]) + r_cam
                zk = z[b, k + 1, d]
                kf.update(np.array([[zk]]) if np.isfinite(zk) else None, R=np.array([[R]]))
                np.testing.assert_allclose(xs[b, k, d], kf.x[0, 0], rtol=0, atol=1e-9)
                np.testing.assert_allclose(Ps[b, k, d], kf.P[0, 0], rtol=0, atol=1e-9)


def test_online_model_error_follows_the_documented_law():
    """Default decay a = 0.95 and a 25 vs 20 deg/rad model error: q_k = q_min + max(0,
    mean(nu^2) - (r_k + P + q_min)) with the running mean of docs/method.md §7 (held where z is
    missing), fed as Q into filterpy's filter, gives the estimator's x, P and q (1e-9)."""
    z, u = _data(1, u_scale=0.1, z_std=0.5)
    B, S, D = u.shape
    cfg = EstimatorConfig()
    noise = NoiseConfig()
    a, q_min = cfg.innovation_decay, cfg.process_noise_min
    c, r_cam = noise.process_coeff, noise.camera_var
    est = TipAngleEstimator(LinearModel(GAIN)).double()  # default cfg and noise
    xs, Ps, qs = _run(est, z, u)
    assert (qs > q_min).any() and (qs == q_min).any()  # the model error was detected
    for b in range(B):
        for d in range(D):
            kf = _filterpy(z[b, 0, d], GAIN[d], c * abs(z[b, 0, d]) + r_cam, q_min)
            ms = 0.0
            for k in range(S):
                x_pred = kf.x[0, 0] + GAIN[d] * u[b, k, d]
                r = c * abs(x_pred) + r_cam
                zk = z[b, k + 1, d]
                if np.isfinite(zk):
                    ms = a * ms + (1 - a) * (zk - x_pred) ** 2
                q = q_min + max(0.0, ms - (r + kf.P[0, 0] + q_min))
                kf.predict(u=np.array([[u[b, k, d]]]), Q=np.array([[q]]))
                kf.update(np.array([[zk]]) if np.isfinite(zk) else None, R=np.array([[r]]))
                np.testing.assert_allclose(qs[b, k, d], q, rtol=0, atol=1e-9)
                np.testing.assert_allclose(xs[b, k, d], kf.x[0, 0], rtol=0, atol=1e-9)
                np.testing.assert_allclose(Ps[b, k, d], kf.P[0, 0], rtol=0, atol=1e-9)


@pytest.mark.parametrize("q_min,c,r_cam", [(1e-3, 0.02, 0.01), (1e-2, 0.05, 0.3),
                                           (1e-4, 0.0, 0.5)])
def test_constant_measurement_converges_to_the_riccati_fixed_point(q_min, c, r_cam):
    """u = 0 and z_k = z for all k: x -> z and P -> P*, the positive root of the scalar
    Riccati equation P = (P + q) r / (P + q + r), i.e. P^2 + q P - q r = 0, with
    r = c |z| + r_cam and q = q_min once the innovations have died out."""
    target = torch.tensor([[5.0, -12.0], [0.0, 30.0]], dtype=torch.float64)
    est = TipAngleEstimator(LinearModel(GAIN), EstimatorConfig(process_noise_min=q_min),
                            noise=NoiseConfig(process_coeff=c, camera_var=r_cam)).double()
    est.reset(target + torch.tensor([[1.5, -2.0], [0.7, 3.0]], dtype=torch.float64))
    zero = torch.zeros_like(target)
    for _ in range(4000):
        est.step(zero, target)
    r = c * target.abs() + r_cam
    p_star = (-q_min + torch.sqrt(q_min**2 + 4 * q_min * r)) / 2
    torch.testing.assert_close(p_star, (p_star + q_min) * r / (p_star + q_min + r), rtol=1e-12,
                               atol=0)  # it is the fixed point
    torch.testing.assert_close(est.P, p_star, rtol=1e-9, atol=0)
    torch.testing.assert_close(est.x, target, rtol=0, atol=1e-9)
    assert (est.process_noise == q_min).all()
    # started on the target: the estimate never moves and P follows the same recursion
    est.reset(target)
    p = c * target.abs() + r_cam
    for _ in range(50):
        est.step(zero, target)
        p = (p + q_min) * r / (p + q_min + r)
        assert torch.equal(est.x, target)
    torch.testing.assert_close(est.P, p, rtol=1e-12, atol=0)


def test_reset_uses_the_noise_law():
    """At reset, x = z0 and P = c |z0| + r (docs/method.md §7), from the estimator's noise."""
    z0 = torch.tensor([[10.0, -5.0], [0.0, 2.5]], dtype=torch.float64)
    est = TipAngleEstimator(LinearModel(GAIN)).double()
    torch.testing.assert_close(est.reset(z0), z0, rtol=0, atol=0)
    torch.testing.assert_close(est.P, 0.02 * z0.abs() + 0.01, rtol=0, atol=1e-15)
    custom = TipAngleEstimator(LinearModel(GAIN), noise=NoiseConfig(process_coeff=0.1,
                                                                    camera_var=0.5)).double()
    custom.reset(z0)
    torch.testing.assert_close(custom.P, 0.1 * z0.abs() + 0.5, rtol=0, atol=1e-15)
    torch.testing.assert_close(custom.measurement_variance(z0), 0.1 * z0.abs() + 0.5, rtol=0,
                               atol=1e-15)


def test_estimate_beats_raw_measurement_with_a_good_model(generator):
    B, S = 64, 200
    u = 0.02 * torch.randn(B, S, 2, generator=generator, dtype=torch.float64)
    truth = torch.cat([torch.zeros(B, 1, 2, dtype=torch.float64), 20.0 * u.cumsum(1)], 1)
    z = truth + 0.5 * torch.randn(truth.shape, generator=generator, dtype=torch.float64)
    est = TipAngleEstimator(LinearModel((20.0, 20.0)),
                            noise=NoiseConfig(camera_var=0.25)).double()
    est.reset(z[:, 0])
    xs = torch.stack([est.step(u[:, k], z[:, k + 1]) for k in range(S)], 1)
    err_est = (xs - truth[:, 1:]).square().mean().sqrt()
    err_raw = (z[:, 1:] - truth[:, 1:]).square().mean().sqrt()
    assert err_est < 0.5 * err_raw


def test_all_missing_is_pure_prediction_and_finite():
    """Missing z: x follows the model, P grows by q each step, the running mean is kept."""
    est = TipAngleEstimator(LinearModel(GAIN))
    z0 = torch.tensor([[0.0, 4.0], [-3.0, 1.0]])
    est.reset(z0)
    p0 = 0.02 * z0.abs() + 0.01
    nan = torch.full((2, 2), float("nan"))
    u = torch.full((2, 2), 0.1)
    g = torch.tensor(GAIN)
    for k in range(1, 4):
        x = est.step(u, nan)
        torch.testing.assert_close(x, z0 + k * 0.1 * g)
        torch.testing.assert_close(est.P, p0 + k * 1e-3)
        assert torch.equal(est.innovation_ms, torch.zeros(2, 2))
        assert torch.isfinite(est.P).all()
    # the next measurement is used again: the estimate moves toward it and P shrinks
    p_pred = est.P + 1e-3
    z = x + 1.0
    x_new = est.step(torch.zeros(2, 2), z)
    assert ((x_new > x) & (x_new < z)).all()
    assert (est.P < p_pred).all()


def test_partial_nan_skips_only_that_entry():
    """A NaN in one (episode, DoF) runs the predict for that entry only; every other entry
    gives exactly the numbers of a run without the NaN (the entries are independent)."""
    z, u = _data(2, B=3, S=20)
    z = np.nan_to_num(z, nan=1.0)  # a clean record
    holed = z.copy()
    holed[1, 7, 0] = np.nan
    cfg = EstimatorConfig()
    clean = TipAngleEstimator(LinearModel(GAIN), cfg).double()
    hole = TipAngleEstimator(LinearModel(GAIN), cfg).double()
    clean.reset(torch.from_numpy(z[:, 0]))
    hole.reset(torch.from_numpy(z[:, 0]))
    for k in range(6):
        clean.step(torch.from_numpy(u[:, k]), torch.from_numpy(z[:, k + 1]))
        hole.step(torch.from_numpy(u[:, k]), torch.from_numpy(holed[:, k + 1]))
    x_prev, p_prev, ms_prev = hole.x.clone(), hole.P.clone(), hole.innovation_ms.clone()
    uk = torch.from_numpy(u[:, 6])
    x_c = clean.step(uk, torch.from_numpy(z[:, 7]))
    x_h = hole.step(uk, torch.from_numpy(holed[:, 7]))
    other = torch.ones(3, 2, dtype=torch.bool)
    other[1, 0] = False
    assert torch.equal(x_h[other], x_c[other])
    assert torch.equal(hole.P[other], clean.P[other])
    assert float(x_h[1, 0]) == pytest.approx(float(x_prev[1, 0]) + GAIN[0] * u[1, 6, 0],
                                             rel=0, abs=1e-12)
    assert float(hole.innovation_ms[1, 0]) == float(ms_prev[1, 0])
    q = float(hole.process_noise[1, 0])
    assert q >= cfg.process_noise_min
    assert float(hole.P[1, 0]) == pytest.approx(float(p_prev[1, 0]) + q, rel=1e-12)
    assert math.isfinite(float(x_h[1, 0]))


def test_bad_shapes_and_non_finite_start():
    est = TipAngleEstimator(LinearModel(GAIN))
    with pytest.raises(ValueError, match=r"z0 must have shape \(B, D\), got \(3,\)"):
        est.reset(torch.zeros(3))
    with pytest.raises(ValueError, match="z0 must be finite"):
        est.reset(torch.tensor([[0.0, float("nan")]]))
    est.reset(torch.zeros(2, 2))
    with pytest.raises(ValueError, match=r"u and z must have shape \(2, 2\)"):
        est.step(torch.zeros(2, 3), torch.zeros(2, 2))
    with pytest.raises(ValueError, match=r"u and z must have shape \(2, 2\)"):
        est.step(torch.zeros(2, 2), torch.zeros(3, 2))
    # the failed calls changed nothing
    torch.testing.assert_close(est.x, torch.zeros(2, 2), rtol=0, atol=0)
    torch.testing.assert_close(est.P, torch.full((2, 2), 0.01), rtol=0, atol=0)


def test_step_before_reset_is_an_error_and_state_dict_round_trips():
    from tests.helpers import LinearModel

    fresh = TipAngleEstimator(LinearModel())
    with pytest.raises(ValueError, match=r"^call reset\(z0\) before step\(u, z\)$"):
        fresh.step(torch.zeros(3, 2), torch.zeros(3, 2))
    est = TipAngleEstimator(LinearModel())
    est.reset(torch.tensor([[1.0, -2.0], [0.5, 3.0], [0.0, 0.0]]))
    est.step(torch.full((3, 2), 0.01), torch.tensor([[1.2, -1.9], [0.6, 3.1], [0.1, 0.0]]))
    fresh.load_state_dict(est.state_dict())  # a batch of 3 into the (0, D) buffers
    u, z = torch.full((3, 2), -0.02), torch.tensor([[1.0, -2.1], [0.4, 2.9], [float("nan"), 0.2]])
    assert torch.equal(fresh.step(u, z), est.step(u, z))
    assert torch.equal(fresh.P, est.P)


def test_an_absurd_finite_measurement_counts_as_missing():
    """A corrupt frame of 1e20 overflowed the squared innovation in float32 and the estimate
    was NaN from then on; it is skipped like a dropped one (the same numbers as NaN)."""
    z, u = _data(3, B=3, S=12)
    z = np.nan_to_num(z, nan=1.0).astype(np.float32)
    u = u.astype(np.float32)
    runs = []
    for bad in (np.nan, 1e20):
        corrupt = z.copy()
        corrupt[0, 3, 1] = bad
        est = TipAngleEstimator(LinearModel(GAIN), EstimatorConfig())
        est.reset(torch.from_numpy(z[:, 0]))
        for k in range(6):
            est.step(torch.from_numpy(u[:, k]), torch.from_numpy(corrupt[:, k + 1]))
        assert torch.isfinite(est.x).all() and torch.isfinite(est.P).all()
        runs.append(est.x.clone())
    assert torch.equal(runs[0], runs[1])
