"""Tests of the RBF identifier and its Kalman weight update (docs/method.md §3–4).

:class:`RBFModel` is the fitted structure (standardisation, centres, widths, prior weights,
noise statistics) and the frozen dynamics; :class:`RBFIdentifier` adds the per-episode weights
``(B, D, N)`` and covariance ``(B, D, N, N)`` that the Kalman step adapts.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from sklearn.cluster import KMeans

from i2ris_torch.config import KalmanConfig, NoiseConfig, RBFConfig
from i2ris_torch.models.rbf import CoupledRBFModel, RBFIdentifier, RBFModel
from i2ris_torch.noise import increment_variance

ASSET_BUFFERS = ("input_mean", "input_std", "centers", "widths", "prior_weights",
                 "model_error_var", "residual_var")  # docs/method.md §3


def _toy_bench(T: int = 1500, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous sine sweeps through a tanh envelope with camera noise (float64)."""
    rng = np.random.default_rng(seed)
    t = np.arange(T + 1) / 10.0
    theta = np.stack([3.0 * np.sin(2 * np.pi * 0.03 * t),
                      2.5 * np.sin(2 * np.pi * 0.05 * t + 1.0)], axis=-1)
    x = 45.0 * np.tanh(theta * 20.0 / 45.0) + 0.5 * rng.standard_normal(theta.shape)
    return x[:-1], np.diff(theta, axis=0), x[1:]


@pytest.fixture(scope="module")
def toy_model() -> RBFIdentifier:
    x, u, xn = _toy_bench()
    return RBFIdentifier.from_data(x, u, xn, RBFConfig(), KalmanConfig())


def _fresh(toy: RBFIdentifier, kalman: KalmanConfig | None = None, init: str = "pretrained",
           noise: NoiseConfig | None = None) -> RBFIdentifier:
    """A new identifier on a placeholder model, filled from ``toy``'s state_dict."""
    ident = RBFIdentifier(RBFModel(2, 10), kalman, init, noise)
    ident.load_state_dict(toy.state_dict())
    return ident


def _naive_f_hat(model: RBFModel, x: torch.Tensor, u: torch.Tensor,
                 w: torch.Tensor) -> torch.Tensor:
    """docs/method.md §3 written literally: standardise, Gaussian basis, phi^T w.

    x, u (..., D), broadcastable; w broadcastable to (..., D, N).
    """
    x, u = torch.broadcast_tensors(x, u)
    s = torch.stack([(x - model.input_mean[:, 0]) / model.input_std[:, 0],
                     (u - model.input_mean[:, 1]) / model.input_std[:, 1]], dim=-1)  # (..., D, 2)
    d2 = ((s.unsqueeze(-2) - model.centers) ** 2).sum(-1)  # (..., D, N)
    phi = torch.exp(-d2 / (2 * model.widths**2))
    return (phi * w).sum(-1)


def test_broadcast_shapes_match_the_literal_formula(toy_model):
    """Every input layout of docs/method.md §3 gives ``x + f_hat u`` with each episode's
    weights: (D,) and (B, D) before reset, (B, D), (B, M, D), (B, M, K, D) and broadcast
    ``(B, 1, D)`` against ``(B, M, D)`` after ``reset(B)``."""
    m = copy.deepcopy(toy_model).to(torch.float64)
    g = torch.Generator().manual_seed(3)
    m.reset(1)
    x1 = 10 * torch.randn(3, 2, generator=g, dtype=torch.float64)
    u1 = 0.1 * torch.randn(3, 2, generator=g, dtype=torch.float64)
    w0 = m.weights[0]
    torch.testing.assert_close(m(x1, u1), x1 + _naive_f_hat(m.model, x1, u1, w0) * u1,
                               rtol=1e-12, atol=1e-12)  # one set of weights over any batch
    torch.testing.assert_close(m(x1[0], u1[0]), m(x1, u1)[0], rtol=0, atol=0)
    m.reset(batch_size=4)
    m.weights.add_(torch.randn(4, 2, 10, generator=g, dtype=torch.float64))  # distinct episodes
    w = m.weights  # (B, D, N)
    x = 10 * torch.randn(4, 7, 5, 2, generator=g, dtype=torch.float64)
    u = 0.1 * torch.randn(4, 7, 5, 2, generator=g, dtype=torch.float64)
    f4 = _naive_f_hat(m.model, x, u, w[:, None, None])
    torch.testing.assert_close(m.f_hat(x, u), f4, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(m(x, u), x + f4 * u, rtol=1e-12, atol=1e-12)
    x3, u3 = x[:, :, 0], u[:, :, 0]
    torch.testing.assert_close(m(x3, u3), x3 + _naive_f_hat(m.model, x3, u3, w[:, None]) * u3,
                               rtol=1e-12, atol=1e-12)
    x2, u2 = x[:, 0, 0], u[:, 0, 0]
    torch.testing.assert_close(m(x2, u2), x2 + _naive_f_hat(m.model, x2, u2, w) * u2,
                               rtol=1e-12, atol=1e-12)
    # (B, 1, D) against (B, M, D): the state broadcasts over the samples
    xb = x2.unsqueeze(1)
    pred = m.predict_next(xb, u3)
    torch.testing.assert_close(pred, xb + _naive_f_hat(m.model, xb, u3, w[:, None]) * u3,
                               rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(pred, m(xb.expand_as(u3), u3), rtol=0, atol=0)
    with pytest.raises(ValueError, match="leading dim B=4"):
        m(torch.zeros(3, 2), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="no batch dim but 4 episodes"):
        m(torch.zeros(2), torch.zeros(2))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\)"):
        m(torch.zeros(4, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="x must have shape"):
        m.update(torch.zeros(3, 2), torch.zeros(3, 2), torch.zeros(3, 2))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\)"):
        m.model(torch.zeros(4, 3), torch.zeros(4, 3))


def test_forward_matches_literal_formula_float64(toy_model):
    m = copy.deepcopy(toy_model).to(torch.float64)
    g = torch.Generator().manual_seed(0)
    m.reset(5)
    m.weights.add_(torch.randn(5, 2, 10, generator=g, dtype=torch.float64))
    x = 15 * torch.randn(5, 2, generator=g, dtype=torch.float64)
    u = 0.1 * torch.randn(5, 2, generator=g, dtype=torch.float64)
    f = _naive_f_hat(m.model, x, u, m.weights)
    torch.testing.assert_close(m.f_hat(x, u), f, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(m(x, u), x + f * u, rtol=1e-12, atol=1e-12)
    # (B, M, D): each episode's weights broadcast over the samples.
    xs = x.unsqueeze(1).expand(5, 3, 2) + torch.arange(3.0, dtype=torch.float64)[:, None]
    us = u.unsqueeze(1).expand(5, 3, 2)
    for j in range(3):
        torch.testing.assert_close(m.f_hat(xs, us)[:, j],
                                   _naive_f_hat(m.model, xs[:, j], us[:, j], m.weights))
    # the fitted model alone: the same formula with the prior weights, and its features
    w0 = m.model.prior_weights
    torch.testing.assert_close(m.model.f_hat(x, u), _naive_f_hat(m.model, x, u, w0),
                               rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(m.model.f_hat(x, u, m.weights), f, rtol=1e-12, atol=1e-12)
    onehot = torch.eye(10, dtype=torch.float64)  # phi_i = f_hat with w = e_i
    phi = torch.stack([_naive_f_hat(m.model, x, u, onehot[i]) for i in range(10)], -1)
    torch.testing.assert_close(m.model.features(x, u), phi, rtol=1e-12, atol=1e-12)


def _samples_innermost(t: torch.Tensor) -> torch.Tensor:
    """``t (B, M, D)`` with the same values, stored with ``M`` contiguous (MPPI's layout)."""
    return t.transpose(1, 2).contiguous().transpose(1, 2)


def test_samples_innermost_path_matches_the_literal_formula_float64(toy_model):
    """The samples-innermost path of ``f_hat`` (docs/method.md §5) gives the literal formula
    of §3 with each episode's weights, with the prior weights and with one broadcast set, for
    a state broadcast over the samples and for a state with its own samples, and the same
    gradients as the row-major path; it is taken only for that layout."""
    m = copy.deepcopy(toy_model).to(torch.float64)
    g = torch.Generator().manual_seed(11)
    m.reset(3)
    m.weights.add_(torch.randn(3, 2, 10, generator=g, dtype=torch.float64))
    x = 15 * torch.randn(3, 40, 2, generator=g, dtype=torch.float64)
    u = _samples_innermost(0.1 * torch.randn(3, 40, 2, generator=g, dtype=torch.float64))
    assert u.stride(1) == 1 and m.model._samples_innermost(x, u, m.model.prior_weights)
    assert not m.model._samples_innermost(x, u.contiguous(), m.model.prior_weights)
    for xs in (x, _samples_innermost(x), x[:, :1].expand(3, 40, 2)):
        f = _naive_f_hat(m.model, xs, u, m.weights[:, None])
        torch.testing.assert_close(m.f_hat(xs, u), f, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(m(xs, u), xs + f * u, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(m.model.f_hat(xs, u),
                                   _naive_f_hat(m.model, xs, u, m.model.prior_weights),
                                   rtol=1e-12, atol=1e-12)
    m.reset(1)  # one set of weights broadcast over every episode
    torch.testing.assert_close(m.f_hat(x, u), _naive_f_hat(m.model, x, u, m.weights[0]),
                               rtol=1e-12, atol=1e-12)
    called = []
    original = m.model._f_hat_samples_innermost
    m.model._f_hat_samples_innermost = lambda *a: called.append(1) or original(*a)
    m(x, u)
    m(x, u.contiguous())
    assert called == [1]
    del m.model._f_hat_samples_innermost
    # gradients with respect to x and u equal the row-major path's
    xa = x.clone().requires_grad_(True)
    ua = u.clone().requires_grad_(True)
    m(xa, ua).square().sum().backward()
    xb = x.clone().requires_grad_(True)
    ub = u.contiguous().requires_grad_(True)
    m(xb, ub).square().sum().backward()
    torch.testing.assert_close(xa.grad, xb.grad, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(ua.grad, ub.grad, rtol=1e-12, atol=1e-12)
    assert m.samples_innermost and m.model.samples_innermost


def test_samples_innermost_path_compiles_and_matches_float32(toy_model):
    """Compiled (fullgraph) and eager, the samples-innermost path agrees with the row-major
    path to float32 rounding (the basis sum runs in another order)."""
    m = _fresh(toy_model)
    m.reset(2)
    m.weights.add_(0.5)
    g = torch.Generator().manual_seed(2)
    x = 10 * torch.randn(2, 64, 2, generator=g)
    u = _samples_innermost(0.1 * torch.randn(2, 64, 2, generator=g))
    ref = m(x, u.contiguous())
    torch.testing.assert_close(m(x, u), ref, rtol=1e-6, atol=1e-5)
    compiled = torch.compile(m, fullgraph=True, dynamic=False)
    torch.testing.assert_close(compiled(x, u), ref, rtol=1e-6, atol=1e-5)


def test_slope_of_toy_envelope(toy_model):
    """Pretrained on tanh(20 theta / 45) data: f_hat near the centre ~ 20 deg/rad
    (docs/method.md §2).

    Sine sweeps put (x, u) on an ellipse (|u| largest at x = 0), so evaluate on the data:
    at x = 0 with the sweep's peak increments (0.0565 and 0.0785 rad). Measured: 20.3 / 17.0
    against the envelope's 20 (secant slope over one step, 19.9 / 19.8, minus noise bias).
    """
    u = torch.tensor([[0.0565, 0.0785], [-0.0565, -0.0785]])
    f = toy_model.f_hat(torch.zeros(2, 2), u)
    assert ((f - 20.0).abs() < 3.5).all(), f


def test_gradcheck_float64(toy_model):
    m = copy.deepcopy(toy_model).to(torch.float64)
    g = torch.Generator().manual_seed(1)
    m.reset(2)
    x = (10 * torch.randn(2, 3, 2, generator=g, dtype=torch.float64)).requires_grad_()
    u = (0.1 * torch.randn(2, 3, 2, generator=g, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(m, (x, u), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(m.f_hat, (x, u), eps=1e-6, atol=1e-6)


def test_fit_centers_match_sklearn_and_width_rule():
    x, u, xn = _toy_bench()
    m = RBFModel(2, 10).fit_centers(x, u, seed=0, n_init=10)
    for d in range(2):
        pair = np.stack([x[:, d], u[:, d]], axis=-1)
        mean, std = pair.mean(0), pair.std(0, ddof=1)
        km = KMeans(n_clusters=10, random_state=0, n_init=10).fit((pair - mean) / std)
        np.testing.assert_allclose(m.input_mean[d].numpy(), mean, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(m.input_std[d].numpy(), std, rtol=1e-6)
        np.testing.assert_allclose(m.centers[d].numpy(), km.cluster_centers_, atol=1e-6)
        c = km.cluster_centers_
        d_max = np.max(np.linalg.norm(c[:, None] - c[None], axis=-1))
        np.testing.assert_allclose(m.widths[d].numpy(), d_max / math.sqrt(20), rtol=1e-6)


def test_pretrain_is_ridge_least_squares():
    x, u, xn = _toy_bench()
    m = RBFModel(2, 10).to(torch.float64).fit_centers(x, u)
    ridge = 1e-2
    out = m.pretrain(x, u, xn, ridge=ridge)
    xt, ut = torch.tensor(x), torch.tensor(u)
    for d in range(2):
        onehot = torch.zeros(1, 2, 10, dtype=torch.float64)
        A = []
        for i in range(10):
            onehot.zero_()
            onehot[0, d, i] = 1.0
            A.append(_naive_f_hat(m, xt, ut, onehot)[:, d] * ut[:, d])
        A = torch.stack(A, -1).numpy()
        z = xn[:, d] - x[:, d]
        lam = ridge * np.trace(A.T @ A) / 10
        w = np.linalg.solve(A.T @ A + lam * np.eye(10), A.T @ z)
        np.testing.assert_allclose(m.prior_weights[d].numpy(), w, rtol=1e-8, atol=1e-8)
        e = z - A @ w
        assert out["rmse"][d] == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-10)
        # Camera noise 0.5 deg: the increment carries 2 * 0.25 deg^2; lag-1 finds most of it.
        assert 0.15 < out["noise_var"][d] < 0.3
        # docs/method.md §3: residual_var = var(e), model_error_var = max(0, var(e) - 2 sigma_v^2)
        assert float(m.residual_var[d]) == pytest.approx(np.mean(e**2), rel=1e-10)
        assert float(m.model_error_var[d]) == pytest.approx(
            max(np.mean(e**2) - 2 * out["noise_var"][d], 0.0), rel=1e-10, abs=1e-15)
    # a pretrained identifier on this model starts every episode from the ridge weights
    ident = RBFIdentifier(m)
    ident.reset(2)
    assert torch.equal(ident.weights, m.prior_weights.expand(2, 2, 10))


def test_reset_prior_copies_and_random_init_is_seeded(toy_model):
    m = copy.deepcopy(toy_model)
    prior = m.model.prior_weights
    for bad in (2.5, True, "3"):
        with pytest.raises(TypeError, match="batch_size must be an integer"):
            m.reset(bad)
    with pytest.raises(TypeError, match="generator must be a torch.Generator or None, got int"):
        m.reset(2, generator=3)
    m.reset(np.int64(3))  # numpy integers count
    assert m.weights.shape[0] == 3
    m.reset(3)
    assert torch.equal(m.weights, prior.expand(3, 2, 10))
    m.weights[0].add_(1.0)  # each episode owns its copy
    assert torch.equal(m.weights[1], prior)
    assert torch.equal(m.model.prior_weights, toy_model.model.prior_weights)  # model untouched
    eye = torch.eye(10, dtype=torch.float64)
    torch.testing.assert_close(m.covariance, eye.expand(3, 2, 10, 10))
    r = _fresh(m, init="random")
    r.reset(4, generator=torch.Generator().manual_seed(5))
    w1 = r.weights.clone()
    r.reset(4, generator=torch.Generator().manual_seed(5))
    assert torch.equal(w1, r.weights)
    assert not torch.equal(w1[0], w1[1])
    # the paper's w0 ~ N(0, I): the same draws as torch.randn from that generator
    expected = torch.randn((4, 2, 10), generator=torch.Generator().manual_seed(5),
                           dtype=r.weights.dtype)
    assert torch.equal(w1, expected)


def test_frozen_model_is_the_identifier_before_any_update(toy_model):
    """docs/method.md §3: the frozen model (``ident.model``, prior weights) equals the adaptive
    identifier right after ``reset`` with init="pretrained", does not depend on any batch
    size, and ``update`` changes the identifier's prediction but never the model's."""
    g = torch.Generator().manual_seed(21)
    for dtype in (torch.float32, torch.float64):
        ident = _fresh(toy_model).to(dtype)
        model = ident.model
        x = (10 * torch.randn(6, 5, 2, generator=g, dtype=torch.float64)).to(dtype)
        u = (0.1 * torch.randn(6, 5, 2, generator=g, dtype=torch.float64)).to(dtype)
        frozen = model(x, u)  # (B, M, D) with the prior weights
        torch.testing.assert_close(frozen, x + _naive_f_hat(model, x, u, model.prior_weights) * u)
        # no batch dependence: any leading shape, any slice, any identifier batch size
        torch.testing.assert_close(model(x[:2], u[:2]), frozen[:2], rtol=0, atol=0)
        torch.testing.assert_close(model(x[3, 1], u[3, 1]), frozen[3, 1], rtol=0, atol=0)
        torch.testing.assert_close(model(x.reshape(30, 2), u.reshape(30, 2)),
                                   frozen.reshape(30, 2), rtol=0, atol=0)
        torch.testing.assert_close(model(x[None], u[None])[0], frozen, rtol=0, atol=0)
        for B in (1, 6):
            ident.reset(B)
            torch.testing.assert_close(model(x, u), frozen, rtol=0, atol=0)
            torch.testing.assert_close(ident(x, u), frozen, rtol=0, atol=0)
            torch.testing.assert_close(ident.f_hat(x, u), model.f_hat(x, u), rtol=0, atol=0)
        torch.testing.assert_close(ident(x[:, 0], u[:, 0]), model(x[:, 0], u[:, 0]), rtol=0,
                                   atol=0)
        prior = model.prior_weights.clone()
        for k in range(5):  # the plant's slope is not the toy's: nonzero innovations
            xk, uk = x[:, k], u[:, k].abs() + 0.05
            ident.update(xk, uk, xk + 30.0 * uk)
        adapted = ident(x, u)
        assert (adapted - frozen).abs().max() > 1e-2, "update did not change the identifier"
        torch.testing.assert_close(model(x, u), frozen, rtol=0, atol=0)
        assert torch.equal(model.prior_weights, prior)
        ident.reset(6)  # a new episode starts from the model again
        torch.testing.assert_close(ident(x, u), frozen, rtol=0, atol=0)


def test_state_dict_round_trip(toy_model):
    m = copy.deepcopy(toy_model)
    m.reset(3)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 2, generator=g) * 5
    m.update(x, torch.full((3, 2), 0.05), x + 1.0)
    state = m.state_dict()
    assert set(state) == {"weights", "covariance", *(f"model.{k}" for k in ASSET_BUFFERS)}
    other = RBFIdentifier(RBFModel(2, 10))
    other.load_state_dict(state)
    assert other.weights.shape == (3, 2, 10) and other.covariance.dtype == torch.float64
    for k, v in state.items():
        assert torch.equal(other.state_dict()[k], v), k
    xs, us = torch.randn(3, 4, 2, generator=g), torch.randn(3, 4, 2, generator=g) * 0.1
    assert torch.equal(other(xs, us), m(xs, us))
    assert torch.equal(other.model(xs, us), m.model(xs, us))  # folded constants rebuilt on load
    assert not torch.equal(other(xs, us), other.model(xs, us))  # the updated episode state


def test_save_load_asset(toy_model, tmp_path):
    pt, js = toy_model.model.save(tmp_path / "ident", {"note": "toy"})
    assert pt == tmp_path / "ident.pt" and js == tmp_path / "ident.json"
    meta = RBFModel.asset_metadata(pt)
    assert meta["note"] == "toy" and (meta["num_dofs"], meta["num_basis"]) == (2, 10)
    model = RBFModel.load(tmp_path / "ident")
    for k in ASSET_BUFFERS:
        torch.testing.assert_close(getattr(model, k), getattr(toy_model.model, k), rtol=0,
                                   atol=0)
    loaded = RBFIdentifier(model, init="random")
    assert loaded.init == "random"
    x, u = torch.randn(5, 2) * 10, torch.randn(5, 2) * 0.1
    torch.testing.assert_close(loaded.model(x, u), toy_model.model(x, u), rtol=1e-6, atol=1e-5)
    loaded.reset(5, generator=torch.Generator().manual_seed(0))
    assert (loaded(x, u) - model(x, u)).abs().max() > 1e-3  # random w0, not the prior
    with pytest.raises(ValueError, match="num_basis"):
        RBFModel.load(tmp_path / "ident", num_basis=12)


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        RBFModel.load(tmp_path / "nothing")
    (tmp_path / "bad.pt").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="cannot read identifier asset"):
        RBFModel.load(tmp_path / "bad")


def test_asset_metadata_that_is_not_a_json_object_is_refused(tmp_path):
    """Like the plants' ``plant.json``: a list (or a number) is named, not read as ``{}``."""
    assert RBFModel.asset_metadata(tmp_path / "none.pt") == {}  # no metadata beside it
    for text in ("[1, 2]", "3", "not json"):
        (tmp_path / "ident.json").write_text(text)
        with pytest.raises(ValueError, match=r"ident\.json: .*identifier metadata"):
            RBFModel.asset_metadata(tmp_path / "ident.pt")


def test_shipped_asset_reproduces_from_bench_data():
    """The asset is what train/fit_identifier.py fits on the shipped CSV (float64)."""
    from i2ris_torch.data import load_bench_data

    x, u, xn = load_bench_data().transitions()
    shipped = RBFIdentifier.pretrained(dtype=torch.float64)
    assert RBFIdentifier.pretrained().model.centers.dtype == torch.get_default_dtype()
    assert RBFModel.pretrained().centers.dtype == torch.get_default_dtype()
    refit = RBFModel.from_data(x, u, xn).double()  # float32 buffers: agree to ~1e-7
    bare = RBFModel.pretrained(dtype=torch.float64)
    for k in ASSET_BUFFERS:
        torch.testing.assert_close(getattr(refit, k), getattr(shipped.model, k), rtol=1e-6,
                                   atol=1e-6)
        torch.testing.assert_close(getattr(bare, k), getattr(shipped.model, k), rtol=0, atol=0)
    meta = RBFModel.asset_metadata()
    xt, ut = torch.tensor(x), torch.tensor(u)
    pred = shipped(xt, ut)
    torch.testing.assert_close(shipped.model(xt, ut), pred, rtol=0, atol=0)
    rmse = (pred - torch.tensor(xn)).square().mean(0).sqrt()
    np.testing.assert_allclose(rmse.numpy(), meta["fit"]["rmse"], rtol=1e-9)
    assert (rmse < 0.8).all()  # measured 0.745 / 0.744 deg (camera noise alone: ~0.6-0.7)


def test_dtype_and_device(toy_model, device, dtype):
    m = _fresh(toy_model)
    ref = _fresh(toy_model).to(torch.float64)
    m = m.to(device=device, dtype=dtype)
    m.reset(2)
    ref.reset(2)
    assert m.weights.dtype == dtype and m.covariance.dtype == torch.float64
    assert m.weights.device.type == device.type
    g = torch.Generator().manual_seed(8)
    x64 = torch.randn(2, 8, 2, generator=g, dtype=torch.float64) * 10
    u64 = torch.randn(2, 8, 2, generator=g, dtype=torch.float64) * 0.1
    x, u = x64.to(device, dtype), u64.to(device, dtype)
    y = m(x, u)
    assert y.dtype == dtype and y.device.type == device.type
    # the buffers are the float32 fit, so float64 agrees with itself to rounding only
    tol = 1e-4 if dtype == torch.float32 else 1e-10
    torch.testing.assert_close(y.cpu().double(), ref(x64, u64), rtol=tol, atol=tol)
    xn64 = ref(x64, u64)[:, 0] + 0.1
    step = m.update(x[:, 0], u[:, 0], xn64.to(device, dtype))
    ref_step = ref.update(x64[:, 0], u64[:, 0], xn64)
    assert step.innovation.dtype == dtype and step.skipped.dtype == torch.bool
    assert not step.skipped.any()
    torch.testing.assert_close(step.innovation.cpu().double(), ref_step.innovation, rtol=tol,
                               atol=tol)
    torch.testing.assert_close(m.weights.cpu().double(), ref.weights, rtol=tol, atol=tol)
    torch.testing.assert_close(m.covariance.cpu(), ref.covariance, rtol=tol, atol=tol)
    assert (m.weights.cpu().double() - m.model.prior_weights.cpu().double()).abs().max() > 0


def test_batched_update_equals_per_episode_loop(toy_model):
    """B x D episodes in one call == B separate identifiers (float64, 1e-12)."""
    B, steps = 5, 30
    g = torch.Generator().manual_seed(11)
    batched = _fresh(toy_model, init="random").to(torch.float64)
    batched.reset(B, generator=torch.Generator().manual_seed(0))
    singles = []
    for b in range(B):
        s = RBFIdentifier(RBFModel(2, 10)).to(torch.float64)
        s.load_state_dict(batched.state_dict())
        s.reset(1)
        s.weights.copy_(batched.weights[b : b + 1])
        singles.append(s)
    for _ in range(steps):
        x = 10 * torch.randn(B, 2, generator=g, dtype=torch.float64)
        u = 0.1 * torch.randn(B, 2, generator=g, dtype=torch.float64)
        u[0, 1] = 0.0
        xn = x + 18 * u + 0.5 * torch.randn(B, 2, generator=g, dtype=torch.float64)
        xn[2, 0] = float("nan")
        batched.update(x, u, xn)
        for b, s in enumerate(singles):
            s.update(x[b : b + 1], u[b : b + 1], xn[b : b + 1])
    for b, s in enumerate(singles):
        torch.testing.assert_close(batched.weights[b], s.weights[0], rtol=0, atol=1e-12)
        torch.testing.assert_close(batched.covariance[b], s.covariance[0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("preset", ["paper", "default"])
def test_ratio_and_increment_forms_agree(toy_model, preset):
    """Same information (docs/method.md §4): ratio z = dx/u, H = phi, R/u^2 == increment
    z = dx, H = u phi."""
    g = torch.Generator().manual_seed(4)
    models = {}
    for form in ("increment", "ratio"):
        m = _fresh(toy_model, KalmanConfig(preset=preset, measurement=form)).to(torch.float64)
        m.reset(3)
        models[form] = m
    for _ in range(40):
        x = 10 * torch.randn(3, 2, generator=g, dtype=torch.float64)
        u = 0.05 + 0.1 * torch.rand(3, 2, generator=g, dtype=torch.float64)
        xn = x + 18 * u + 0.5 * torch.randn(3, 2, generator=g, dtype=torch.float64)
        a = models["increment"].update(x, u, xn)
        b = models["ratio"].update(x, u, xn)
        torch.testing.assert_close(a.prediction_error, b.prediction_error, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(models["increment"].weights, models["ratio"].weights,
                               rtol=1e-7, atol=1e-7)


@pytest.mark.parametrize("noise", [None, NoiseConfig(process_coeff=0.05, camera_var=0.3)],
                         ids=["default_noise", "custom_noise"])
def test_presets_and_overrides(toy_model, noise):
    """docs/method.md §4: the default preset's R = model_error_var + c (|x| + |x_next|) + 2 r
    with c, r from the identifier's NoiseConfig (default c = 0.02, r = 0.01)."""
    x = torch.tensor([[10.0, -5.0]], dtype=torch.float64)
    xn = torch.tensor([[11.0, -4.0]], dtype=torch.float64)
    m = _fresh(toy_model, noise=noise).to(torch.float64)
    c, r = (0.02, 0.01) if noise is None else (0.05, 0.3)
    assert (m.noise.process_coeff, m.noise.camera_var) == (c, r)
    mev = m.model.model_error_var
    assert (mev > 0).all()  # the term is present in R
    expected = mev + c * (x.abs() + xn.abs()) + 2 * r
    torch.testing.assert_close(increment_variance(x, xn, m.noise, mev), expected)
    # One default-preset step from P0 = I: S = H^T (I + 1e-4 I) H + R.
    u = torch.tensor([[0.05, 0.05]], dtype=torch.float64)
    m.reset(1)
    step = m.update(x, u, xn)
    H = u.unsqueeze(-1) * _basis(m.model, x, u)
    S = (1 + 1e-4) * (H * H).sum(-1) + expected
    torch.testing.assert_close(step.innovation_variance, S, rtol=1e-12, atol=1e-12)
    # kalman.model_error_var overrides the value stored with the model
    e = _fresh(toy_model, KalmanConfig(model_error_var=0.5), noise=noise).to(torch.float64)
    e.reset(1)
    step = e.update(x, u, xn)
    S = (1 + 1e-4) * (H * H).sum(-1) + 0.5 + c * (x.abs() + xn.abs()) + 2 * r
    torch.testing.assert_close(step.innovation_variance, S, rtol=1e-12, atol=1e-12)
    # Paper preset: R' = 0.1 in ratio units, Q' = 0.07, P0 = I (the noise law is not used).
    p = _fresh(toy_model, KalmanConfig(preset="paper", measurement="ratio"),
               noise=noise).to(torch.float64)
    p.reset(1)
    step = p.update(x, u, xn)
    S = 1.07 * (_basis(p.model, x, u) ** 2).sum(-1) + 0.1
    torch.testing.assert_close(step.innovation_variance, S, rtol=1e-12, atol=1e-12)
    # Explicit values override the preset.
    o = _fresh(toy_model, KalmanConfig(preset="paper", p0=2.0, process_noise=0.0,
                                       measurement_noise=0.3), noise=noise).to(torch.float64)
    o.reset(1)
    torch.testing.assert_close(o.covariance[0, 0], 2.0 * torch.eye(10, dtype=torch.float64))
    step = o.update(x, u, xn)
    H = u.unsqueeze(-1) * _basis(o.model, x, u)
    torch.testing.assert_close(step.innovation_variance, 2.0 * (H * H).sum(-1) + 0.3)


def _basis(m: RBFModel, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    eye = torch.eye(10, dtype=x.dtype).expand(2, 10, 10)  # (D, N, N)
    return torch.stack([_naive_f_hat(m, x, u, eye[:, i].unsqueeze(0)) for i in range(10)], -1)


def test_skip_and_never_nan_float32_1e5_updates(toy_model):
    """10^5 float32 updates (B = 1000 x D = 2 x 50 steps) with exact zeros and NaNs."""
    m = _fresh(toy_model, init="random")
    m.reset(1000, generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    x = torch.zeros(1000, 2)
    for _ in range(50):
        u = 0.1 * torch.randn(1000, 2, generator=g)
        u[torch.rand(1000, 2, generator=g) < 0.1] = 0.0
        xn = x + 18 * u + 0.5 * torch.randn(1000, 2, generator=g)
        xn[torch.rand(1000, 2, generator=g) < 0.1] = float("nan")
        w_before, P_before = m.weights.clone(), m.covariance.clone()
        step = m.update(x, u, xn)
        skip = (u == 0) | xn.isnan()
        assert torch.equal(step.skipped, skip)
        assert torch.equal(m.weights[skip], w_before[skip])
        eye = torch.eye(10, dtype=torch.float64)
        torch.testing.assert_close(m.covariance[skip], (P_before + 1e-4 * eye)[skip])
        assert torch.isfinite(step.innovation).all() and torch.isfinite(step.gain_norm).all()
        x = torch.where(xn.isnan(), x, xn).clamp(-40, 40)
    assert torch.isfinite(m.weights).all()
    P = m.covariance
    assert torch.equal(P, P.transpose(-1, -2))
    eig = torch.linalg.eigvalsh(P)
    assert (eig[..., 0] >= -1e-6 * eig[..., -1]).all()


def test_compiles_fullgraph(toy_model):
    """No data-dependent Python branching or .item() in forward (torch.compile-friendly)."""
    m = _fresh(toy_model)
    m.reset(2)
    m.weights.add_(0.5)  # adaptive and frozen predictions differ
    x, u = torch.randn(2, 16, 2) * 10, torch.randn(2, 16, 2) * 0.1
    compiled = torch.compile(m, fullgraph=True, dynamic=False)
    torch.testing.assert_close(compiled(x, u), m(x, u), rtol=1e-6, atol=1e-5)
    frozen = torch.compile(m.model, fullgraph=True, dynamic=False)
    torch.testing.assert_close(frozen(x, u), m.model(x, u), rtol=1e-6, atol=1e-5)


# ---------------------------------------------------------------------------------------------
# On the plant (docs/method.md §2 default: output disturbance, load 0.03 x sin(10 x [rad])
# switched on)
#
# Measured (shipped assets, float64, B = 16 episodes, last 100 of 400 steps, one-step RMSE of
# the measured z [deg] pooled per DoF pitch/yaw; seeds 0 | 1; amp = 0.05 as in the tests):
#   w0 ~ N(0, I), default preset:  updated 0.515/0.505 | 0.508/0.510, frozen 1.075/1.029 |
#                                  1.047/1.013 -> ratio 0.48-0.50 (>= 50% lower; worst single
#                                  episode 0.58)
#   pretrained, default preset:    updated 0.399/0.369 | 0.383/0.402, frozen 0.416/0.383 |
#                                  0.398/0.414 -> ratio 0.958-0.970 (worst single episode 1.001,
#                                  1 of 32 episode-DoFs above 1)
#   paper preset (ratio form; the increment form gives identical numbers): updated
#                                  5.02/5.91 | 67.3/60.2 from either start (12-170x the
#                                  pretrained frozen RMSE, 5-64x the random one): chases noise
#   oracle (true noise-free increment) 0.34 deg: the measurement-noise floor of this metric.
# With amp = 0.1 (|u| up to the 0.2 clip, beyond most bench increments): random+default 0.52-0.55
# of frozen, pretrained+default 0.988-0.990 (worst episode 1.007), paper 4-13x frozen.
# ---------------------------------------------------------------------------------------------


_PLANT_CASES = {
    "random_default": (KalmanConfig(preset="default"), "random"),
    "pretrained_default": (KalmanConfig(preset="default"), "pretrained"),
    "paper": (KalmanConfig(preset="paper", measurement="ratio"), "pretrained"),
}


def _plant_run(seed: int, batch: int = 16, steps: int = 400,
               amp: float = 0.05) -> dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """400 steps of random motor increments; one-step prediction RMSE over the last 100.

    Increments ``u = clip(-0.05 theta + amp eps, +-0.2)`` (eps ~ N(0, 1); the weak pull
    keeps the motor near the working region, |x| of a few to ~15 deg; amp = 0.05 rad is the
    bench data's increment std). Every identifier of ``_PLANT_CASES`` sees the same measured
    z and applied increments; its frozen copy keeps the episode's initial weights.

    Returns:
        per case: pooled RMSE per DoF with updates ``(D,)``, frozen ``(D,)``, and the
        per-episode ratio ``(B, D)``.
    """
    from i2ris_torch.models.plant import I2RISPlant

    plant = I2RISPlant.pretrained(dtype=torch.float64)
    assert plant.cfg.load_coeff > 0
    z = plant.reset(batch, generator=torch.Generator().manual_seed(seed)).measurement
    idents, frozens = {}, {}
    for name, (kalman, init) in _PLANT_CASES.items():
        ident = RBFIdentifier.pretrained(kalman, RBFConfig(init=init), dtype=torch.float64)
        ident.reset(batch, generator=torch.Generator().manual_seed(seed + 100))
        idents[name], frozens[name] = ident, copy.deepcopy(ident)
    gu = torch.Generator().manual_seed(seed + 200)
    err_upd: dict[str, list[torch.Tensor]] = {name: [] for name in idents}
    err_frz: dict[str, list[torch.Tensor]] = {name: [] for name in idents}
    for _ in range(steps):
        theta = plant.theta.clone()
        eps = torch.randn(batch, 2, generator=gu, dtype=torch.float64)
        z_next = plant.step((-0.05 * theta + amp * eps).clamp(-0.2, 0.2)).measurement
        u = plant.theta - theta  # the applied increment (after motor clipping)
        for name, ident in idents.items():
            err_frz[name].append(z_next - frozens[name](z, u))
            err_upd[name].append(ident.update(z, u, z_next).prediction_error)
        z = z_next
    out = {}
    for name, ident in idents.items():
        eu = torch.stack(err_upd[name])[-100:]  # (100, B, D)
        ef = torch.stack(err_frz[name])[-100:]
        assert torch.isfinite(eu).all() and torch.isfinite(ident.weights).all()
        per = (eu.square().mean(0) / ef.square().mean(0)).sqrt()
        out[name] = (eu.square().mean((0, 1)).sqrt(), ef.square().mean((0, 1)).sqrt(), per)
    return out


@pytest.fixture(scope="module")
def plant_runs() -> dict[int, dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]]:
    return {seed: _plant_run(seed) for seed in (0, 1)}


@pytest.mark.parametrize("seed", [0, 1])
def test_plant_adaptation_from_random_init(plant_runs, seed):
    """Paper init w0 ~ N(0, I): updates (default preset) cut the last-100 RMSE by >= 30%."""
    upd, frz, _ = plant_runs[seed]["random_default"]
    assert (upd <= 0.7 * frz).all(), (upd, frz)


@pytest.mark.parametrize("seed", [0, 1])
def test_plant_pretrained_default_preset_never_worse(plant_runs, seed):
    """Pretrained weights + default preset: updated one-step RMSE <= frozen, per DoF."""
    upd, frz, _ = plant_runs[seed]["pretrained_default"]
    assert (upd <= frz).all(), (upd, frz)


@pytest.mark.parametrize("seed", [0, 1])
def test_plant_paper_preset_chases_noise(plant_runs, seed):
    """docs/method.md §4: the paper's R' = 0.1 is far below the noise on z = dx/u in deg/rad
    units, so the filter chases measurement noise and one-step prediction degrades (kept,
    reported)."""
    upd, frz, _ = plant_runs[seed]["paper"]
    assert (upd > frz).all(), (upd, frz)


@pytest.mark.parametrize("cls", [RBFModel, CoupledRBFModel])
def test_fit_centers_on_data_without_spread_is_an_error(cls):
    """Constant bench data put every centre on one point: zero widths and NaN basis values,
    which train/fit_identifier.py then saved as an asset. The coupled model's fit gave zero
    widths and infinite feature constants without a word."""
    x = torch.full((40, 2), 3.0, dtype=torch.float64)
    u = torch.zeros(40, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"^DoF 0: the 40 \(x, u\) rows have no spread"):
        cls(2, 4).fit_centers(x, u, n_init=1)


@pytest.mark.parametrize("cls", [RBFModel, CoupledRBFModel])
@pytest.mark.parametrize(("key", "value", "match"), [
    ("widths", 0.0, r"^load_state_dict: widths must be positive"),
    ("input_std", -1.0, r"^load_state_dict: input_std must be positive"),
    ("centers", float("nan"), r"^load_state_dict: centers has non-finite values$"),
    ("prior_weights", float("inf"), r"^load_state_dict: prior_weights has non-finite"),
])
def test_load_state_dict_refuses_buffers_that_make_features_non_finite(cls, key, value, match):
    """A zero width loaded through load_state_dict (the asset loader checked it, this path
    did not) made every feature infinite and every prediction NaN; nothing is copied."""
    model = cls(2, 4)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    state = {k: v.clone() for k, v in before.items()}
    state[key].view(-1)[0] = value
    with pytest.raises(ValueError, match=match):
        model.load_state_dict(state)
    for k, v in model.state_dict().items():
        assert torch.equal(v, before[k]), k
    model.load_state_dict(before)  # a valid state still loads


def test_an_identifier_refusing_its_model_state_keeps_its_weights():
    """torch loads the identifier before its model: the model's check ran after the
    identifier's weights had been replaced by the refused state's."""
    ident = RBFIdentifier(RBFModel(2, 4), KalmanConfig())
    ident.reset(2)
    before = {k: v.clone() for k, v in ident.state_dict().items()}
    state = {k: v.clone() for k, v in before.items()}
    state["weights"] = state["weights"] + 1.0
    state["model.widths"].view(-1)[0] = 0.0
    with pytest.raises(ValueError, match=r"^load_state_dict: model\.widths must be positive"):
        ident.load_state_dict(state)
    for k, v in ident.state_dict().items():
        assert torch.equal(v, before[k]), k


@pytest.mark.parametrize("cls", [RBFModel, CoupledRBFModel])
@pytest.mark.parametrize("args,error,match", [
    ((2, 2.7), TypeError, r"^num_basis must be an integer, got 2\.7$"),
    ((2.5, 3), TypeError, r"^num_dofs must be an integer, got 2\.5$"),
    (("2", 3), TypeError, r"^num_dofs must be an integer, got '2'$"),
    ((2, True), TypeError, r"^num_basis must be an integer, got True$"),
    ((2, 0), ValueError, r"^num_basis must be >= 1, got 0$"),
])
def test_structure_must_be_whole_numbers(cls, args, error, match):
    # Before: 2.7 and 2.5 were truncated to 2 silently, '2' failed comparing str with int.
    with pytest.raises(error, match=match):
        cls(*args)
    assert cls(np.int64(2), np.int32(3)).centers.shape[:2] == (2, 3)


@pytest.mark.parametrize("cls", [RBFModel, CoupledRBFModel])
def test_from_data_names_a_dict_config_and_an_all_nan_x_next(cls):
    x, u, xn = _toy_bench(T=200)
    # Before: AttributeError 'dict' object has no attribute 'coupled' / 'num_basis'.
    with pytest.raises(TypeError, match=r"^cfg must be an RBFConfig, got dict$"):
        cls.from_data(x, u, xn, cfg={"num_basis": 4})
    # Before: torch.linalg.solve's "singular" LinAlgError (a RuntimeError).
    with pytest.raises(ValueError, match=r"^x_next has no finite rows \(DoF 0\)$"):
        cls.from_data(x, u, np.full_like(xn, np.nan),
                      RBFConfig(num_basis=4, kmeans_n_init=1, coupled=cls is CoupledRBFModel))


@pytest.mark.parametrize("cls", [RBFModel, CoupledRBFModel])
@pytest.mark.parametrize("kwargs,error,match", [
    ({"seed": -1}, ValueError, r"^seed must be in \[0, 2\*\*32\), got -1$"),
    ({"seed": 0.5}, TypeError, r"^seed must be an integer, got 0\.5$"),
    ({"n_init": 0}, ValueError, r"^n_init must be >= 1, got 0$"),
    ({"n_init": 1.5}, TypeError, r"^n_init must be an integer, got 1\.5$"),
])
def test_fit_centers_names_seed_and_n_init(cls, kwargs, error, match):
    # Before: sklearn's InvalidParameterError naming random_state / n_init.
    x, u, _ = _toy_bench(T=200)
    with pytest.raises(error, match=match):
        cls(2, 4).fit_centers(x, u, **kwargs)


@pytest.mark.parametrize("kwargs,error,match", [
    ({"dtype": "float32"}, TypeError,
     r"^dtype must be a floating-point torch\.dtype or None, got 'float32'$"),
    ({"dtype": torch.int64}, TypeError, r"^dtype must be a floating-point torch\.dtype"),
    ({"device": "foo"}, ValueError, r"^device must be a valid torch device string .* got 'foo'$"),
    ({"device": [0]}, TypeError, r"^device must be a torch\.device, a device string or None"),
])
def test_pretrained_names_dtype_and_device(kwargs, error, match):
    # Before: "to() received an invalid combination of arguments" and a RuntimeError.
    with pytest.raises(error, match=match):
        RBFModel.pretrained(**kwargs)
    with pytest.raises(error, match=match):
        RBFIdentifier.pretrained(**kwargs)


@pytest.mark.parametrize("kwargs,match", [
    ({"kalman": {"p0": 1.0}}, r"^kalman must be a KalmanConfig, got dict$"),
    ({"noise": {"camera_var": 1.0}}, r"^noise must be a NoiseConfig, got dict$"),
])
def test_identifier_settings_must_be_config_objects(kwargs, match):
    # Before: AttributeError for kalman; noise was accepted and failed in the first update.
    with pytest.raises(TypeError, match=match):
        RBFIdentifier(RBFModel(2, 3), **kwargs)


def test_pretrained_identifier_names_a_dict_rbf_config():
    with pytest.raises(TypeError, match=r"^rbf must be an RBFConfig, got dict$"):
        RBFIdentifier.pretrained(rbf={"num_basis": 10})


def test_update_skips_below_u_eps_and_uses_u_eps_itself(toy_model):
    """docs/method.md §4: the measurement update is skipped for |u| < kalman.u_eps only, so an
    increment of exactly u_eps (either sign) is used and the next float below it is not."""
    eps = 1e-3
    m = _fresh(toy_model, KalmanConfig(u_eps=eps)).to(torch.float64)
    x = torch.tensor([[5.0, -3.0]], dtype=torch.float64)
    below = math.nextafter(eps, 0.0)
    for value, skip in ((eps, False), (-eps, False), (below, True), (-below, True)):
        m.reset(1)
        u = torch.full((1, 2), value, dtype=torch.float64)
        step = m.update(x, u, x + 20.0 * u + 0.01)
        assert step.skipped.tolist() == [[skip, skip]], value
        assert torch.equal(m.weights[0], m.model.prior_weights.double()) == skip


def test_prediction_error_uses_the_weights_before_the_update(toy_model):
    """``KalmanStep.prediction_error`` is ``x_next - x_hat`` with the weights *before* the
    update (docs/method.md §4): the identifier's one-step error of the run's metrics."""
    m = _fresh(toy_model).to(torch.float64)
    m.reset(3)
    g = torch.Generator().manual_seed(6)
    m.weights.add_(torch.randn(3, 2, 10, generator=g, dtype=torch.float64))
    x = 10 * torch.randn(3, 2, generator=g, dtype=torch.float64)
    u = 0.05 + 0.1 * torch.rand(3, 2, generator=g, dtype=torch.float64)
    xn = x + 18 * u + 0.5 * torch.randn(3, 2, generator=g, dtype=torch.float64)
    before = x + _naive_f_hat(m.model, x, u, m.weights.clone()) * u
    step = m.update(x, u, xn)
    torch.testing.assert_close(step.prediction_error, xn - before, rtol=1e-12, atol=1e-12)
    after = x + _naive_f_hat(m.model, x, u, m.weights) * u
    assert ((after - before).abs() > 1e-6).all()  # the update moved every prediction


@pytest.mark.parametrize("dtype,x_next,u", [
    (torch.float32, 3e38, 0.01),   # finite in float32; the new weights are not
    (torch.float64, 1e305, 1e-5),  # finite in float64; the ratio form's (x' - x)/u is not
])
def test_an_update_that_would_overflow_the_weights_is_skipped(dtype, x_next, u):
    """With the paper's constant measurement noise one absurd but finite frame made the
    weights inf (the stored float32 copy, or the update itself), and every later prediction
    stayed inf or NaN; it is skipped like a missing measurement, the other DoF updated."""
    ident = RBFIdentifier.pretrained(kalman=KalmanConfig(preset="paper", measurement="ratio"),
                                     dtype=dtype)
    ident.reset(1)
    x = torch.tensor([[5.0, 3.0]], dtype=dtype)
    uu = torch.tensor([[u, 0.01]], dtype=dtype)
    step = ident.update(x, uu, torch.tensor([[x_next, 3.1]], dtype=dtype))
    assert step.skipped.tolist() == [[True, False]]
    assert torch.isfinite(ident.weights).all() and torch.isfinite(ident.covariance).all()
    assert torch.isfinite(ident(x, uu)).all()
