"""Tests of the batched linear Kalman step (docs/method.md §4), cross-checked against filterpy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from filterpy.kalman import KalmanFilter

from i2ris_torch.estimation.kalman import kalman_update


def _spd(n: int, rng: np.random.Generator, scale: float = 1.0) -> np.ndarray:
    a = rng.standard_normal((n, n))
    return scale * (a @ a.T / n + 0.1 * np.eye(n))


def test_one_update_equals_filterpy():
    """Predict + update with the same H, R, Q as filterpy's KalmanFilter (F = I): 1e-9."""
    rng = np.random.default_rng(0)
    n, batch = 10, 6
    w = rng.standard_normal((batch, n))
    P = np.stack([_spd(n, rng) for _ in range(batch)])
    Q = np.stack([_spd(n, rng, 0.05) for _ in range(batch)])
    H = rng.standard_normal((batch, n))
    z = rng.standard_normal(batch)
    R = rng.uniform(0.05, 2.0, batch)
    w_t, P_t, info = kalman_update(
        torch.tensor(w), torch.tensor(P), torch.tensor(H), torch.tensor(z), torch.tensor(R),
        torch.tensor(Q),
    )
    for b in range(batch):
        kf = KalmanFilter(dim_x=n, dim_z=1)
        kf.x = w[b].reshape(n, 1).copy()
        kf.P = P[b].copy()
        kf.Q = Q[b].copy()
        kf.F = np.eye(n)
        kf.H = H[b].reshape(1, n).copy()
        kf.R = np.array([[R[b]]])
        kf.predict()
        kf.update(np.array([[z[b]]]))
        np.testing.assert_allclose(w_t[b].numpy(), kf.x.ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(P_t[b].numpy(), kf.P, rtol=0, atol=1e-9)
        np.testing.assert_allclose(info.innovation[b].item(), kf.y.item(), atol=1e-9)
        np.testing.assert_allclose(info.innovation_variance[b].item(), kf.S.item(), atol=1e-9)
        np.testing.assert_allclose(info.gain_norm[b].item(), np.linalg.norm(kf.K), atol=1e-9)
    assert not info.skipped.any()


def test_scalar_q_means_q_times_identity_and_none_skips_predict():
    rng = np.random.default_rng(1)
    n = 4
    w = torch.tensor(rng.standard_normal((3, n)))
    P = torch.tensor(np.stack([_spd(n, rng) for _ in range(3)]))
    H = torch.tensor(rng.standard_normal((3, n)))
    z = torch.tensor(rng.standard_normal(3))
    a = kalman_update(w, P, H, z, 0.3, 0.07)
    b = kalman_update(w, P, H, z, 0.3, torch.tensor(0.07, dtype=torch.float64))
    c = kalman_update(w, P, H, z, 0.3, 0.07 * torch.eye(n, dtype=torch.float64))
    d = kalman_update(w, P + 0.07 * torch.eye(n, dtype=torch.float64), H, z, 0.3, None)
    for other in (b, c, d):
        torch.testing.assert_close(a[0], other[0], rtol=0, atol=1e-14)
        torch.testing.assert_close(a[1], other[1], rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match="Q must be"):
        kalman_update(w, P, H, z, 0.3, torch.ones(n))
    with pytest.raises(ValueError, match="P must have shape"):
        kalman_update(w, P[:, :2], H, z, 0.3)
    with pytest.raises(ValueError, match="z must have shape"):
        kalman_update(w, P, H, z[:2], 0.3)
    with pytest.raises(ValueError, match="R must be"):
        kalman_update(w, P, H, z, torch.ones(5), 0.1)


def test_scalar_state_closed_form():
    """N = 1 (the tip-angle estimator's use): the textbook scalar filter, float64."""
    x = torch.tensor([[1.0], [-2.0]], dtype=torch.float64)
    p = torch.tensor([[[0.5]], [[2.0]]], dtype=torch.float64)
    z = torch.tensor([1.5, 0.0], dtype=torch.float64)
    r = torch.tensor([0.2, 1.0], dtype=torch.float64)
    q = 0.1
    x1, p1, info = kalman_update(x, p, torch.ones_like(x), z, r, q)
    pp = p[:, 0, 0] + q
    k = pp / (pp + r)
    torch.testing.assert_close(x1[:, 0], x[:, 0] + k * (z - x[:, 0]), rtol=0, atol=1e-15)
    torch.testing.assert_close(p1[:, 0, 0], (1 - k) * pp, rtol=0, atol=1e-15)
    torch.testing.assert_close(info.innovation_variance, pp + r, rtol=0, atol=1e-15)


def test_skipped_measurement_keeps_predict_and_never_nan():
    n = 3
    w = torch.randn(5, n, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    P = torch.eye(n, dtype=torch.float64).expand(5, n, n).clone()
    H = torch.ones(5, n, dtype=torch.float64)
    H[3, 1] = float("inf")
    z = torch.tensor([0.5, float("nan"), 0.2, 0.1, 0.3], dtype=torch.float64)
    R = torch.tensor([0.1, 0.1, float("nan"), 0.1, 0.1], dtype=torch.float64)
    mask = torch.tensor([True, True, True, True, False])
    w1, P1, info = kalman_update(w, P, H, z, R, 0.07, mask)
    skipped = torch.tensor([False, True, True, True, True])
    assert torch.equal(info.skipped, skipped)
    assert torch.equal(w1[skipped], w[skipped])
    P_pred = P + 0.07 * torch.eye(n, dtype=torch.float64)
    torch.testing.assert_close(P1[skipped], P_pred[skipped], rtol=0, atol=0)
    assert torch.isfinite(w1).all() and torch.isfinite(P1).all()
    for t in info:
        assert torch.isfinite(t.double()).all()
    assert (info.gain_norm[skipped] == 0).all() and (info.innovation[skipped] == 0).all()
    assert info.gain_norm[0] > 0


def test_converges_to_batch_least_squares():
    """Linear-Gaussian toy, Q = 0, large P0: the filter is the ridge-1/P0 LS solution."""
    g = torch.Generator().manual_seed(3)
    n, T, r, p0 = 5, 400, 0.25, 1e6
    w_true = torch.randn(n, dtype=torch.float64, generator=g)
    A = torch.randn(T, n, dtype=torch.float64, generator=g)
    y = A @ w_true + r**0.5 * torch.randn(T, dtype=torch.float64, generator=g)
    w = torch.zeros(1, n, dtype=torch.float64)
    P = p0 * torch.eye(n, dtype=torch.float64).unsqueeze(0)
    for k in range(T):
        w, P, _ = kalman_update(w, P, A[k : k + 1], y[k : k + 1], r)
    # Exact posterior of the same prior (closed form), and plain LS.
    info = A.T @ A / r + torch.eye(n, dtype=torch.float64) / p0
    w_post = torch.linalg.solve(info, A.T @ y / r)
    w_ls = torch.linalg.lstsq(A, y.unsqueeze(-1)).solution.squeeze(-1)
    torch.testing.assert_close(w[0], w_post, rtol=0, atol=1e-9)
    torch.testing.assert_close(P[0], torch.linalg.inv(info), rtol=0, atol=1e-9)
    torch.testing.assert_close(w[0], w_ls, rtol=0, atol=1e-6)
    assert (w[0] - w_true).abs().max() < 0.1


def test_float32_1e5_updates_stay_psd():
    """10^5 float32 updates (B = 1000 x 100 steps), H with exact zeros, NaN measurements."""
    g = torch.Generator().manual_seed(7)
    B, n, steps = 1000, 10, 100
    w = torch.randn(B, n, generator=g)
    P = torch.eye(n).expand(B, n, n).clone()
    for _ in range(steps):
        u = torch.randn(B, 1, generator=g) * 0.1
        u[torch.rand(B, 1, generator=g) < 0.1] = 0.0  # exact zeros: H = 0
        phi = torch.rand(B, n, generator=g)
        H = u * phi
        z = torch.randn(B, generator=g)
        z[torch.rand(B, generator=g) < 0.1] = float("nan")
        w, P, info = kalman_update(w, P, H, z, 0.1, 1e-4)
        assert P.dtype == torch.float32
    assert torch.isfinite(w).all() and torch.isfinite(P).all()
    assert torch.equal(P, P.transpose(-1, -2))
    eig = torch.linalg.eigvalsh(P.double())
    assert (eig[:, 0] >= -1e-6 * eig[:, -1]).all(), float((eig[:, 0] / eig[:, -1]).min())


def test_dtypes_and_devices(device, dtype):
    g = torch.Generator().manual_seed(2)
    w = torch.randn(4, 2, 3, generator=g).to(device, dtype)
    P = torch.eye(3).expand(4, 2, 3, 3).clone().to(device, dtype)
    H = torch.randn(4, 2, 3, generator=g).to(device, dtype)
    z = torch.randn(4, 2, generator=g).to(device, dtype)
    w1, P1, info = kalman_update(w, P, H, z, torch.full((2,), 0.5), 0.01)
    assert w1.dtype == dtype and P1.dtype == dtype and w1.device.type == device.type
    assert info.innovation.shape == (4, 2) and info.skipped.dtype == torch.bool
    ref = kalman_update(w.cpu().double(), P.cpu().double(), H.cpu().double(),
                        z.cpu().double(), 0.5, 0.01)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(w1.cpu().double(), ref[0], rtol=tol, atol=tol)
    torch.testing.assert_close(P1.cpu().double(), ref[1], rtol=tol, atol=tol)


def test_exact_measurement_r0_updates_and_matches_filterpy():
    """R = 0 (a noise-free measurement) is a valid update, S = H^T P H > 0 (docs/method.md
    §4 skips only for S <= 0): filterpy's numbers, and the posterior meets H^T w = z exactly
    with P H = 0."""
    rng = np.random.default_rng(5)
    n, batch = 4, 3
    w = rng.standard_normal((batch, n))
    P = np.stack([_spd(n, rng) for _ in range(batch)])
    H = rng.standard_normal((batch, n))
    z = rng.standard_normal(batch)
    w_t, P_t, info = kalman_update(torch.tensor(w), torch.tensor(P), torch.tensor(H),
                                   torch.tensor(z), 0.0, 0.05)
    assert not info.skipped.any()
    for b in range(batch):
        kf = KalmanFilter(dim_x=n, dim_z=1)
        kf.x, kf.P = w[b].reshape(n, 1).copy(), P[b].copy()
        kf.Q, kf.F = 0.05 * np.eye(n), np.eye(n)
        kf.H, kf.R = H[b].reshape(1, n).copy(), np.zeros((1, 1))
        kf.predict()
        kf.update(np.array([[z[b]]]))
        np.testing.assert_allclose(w_t[b].numpy(), kf.x.ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(P_t[b].numpy(), kf.P, rtol=0, atol=1e-9)
    Ht = torch.tensor(H)
    torch.testing.assert_close((Ht * w_t).sum(-1), torch.tensor(z), rtol=0, atol=1e-10)
    torch.testing.assert_close(P_t @ Ht.unsqueeze(-1), torch.zeros(batch, n, 1,
                                                                   dtype=torch.float64),
                               rtol=0, atol=1e-10)
