"""GaussianMixtureRegression: cross-checks against the `gmr` package and closed forms."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gmr import GMM

from i2ris_torch.models.gmr import GaussianMixtureRegression


def random_mixture(k: int, d: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Random weights (K,), means (K, d) and well-conditioned SPD covariances (K, d, d)."""
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.2, 1.0, size=k)
    w /= w.sum()
    mu = rng.normal(0.0, 1.5, size=(k, d))
    a = rng.normal(0.0, 1.0, size=(k, d, d))
    cov = a @ a.transpose(0, 2, 1) / d + 0.3 * np.eye(d)
    return w, mu, cov


def to_gmr_package(module: GaussianMixtureRegression) -> GMM:
    """The same mixture in data units for the `gmr` package."""
    std = module.data_std.double().numpy()
    mean = module.data_mean.double().numpy()
    means = module.means.double().numpy() * std + mean
    covs = module.covariances.double().numpy() * std[:, None] * std[None, :]
    return GMM(n_components=module.num_components, priors=module.weights.double().numpy(),
               means=means, covariances=covs)


@pytest.mark.parametrize("d_in,d_out,k", [(1, 1, 15), (2, 1, 4), (1, 2, 3), (2, 2, 5)])
def test_mean_matches_gmr_package(d_in: int, d_out: int, k: int) -> None:
    w, mu, cov = random_mixture(k, d_in + d_out, seed=k + d_in)
    data_mean = np.linspace(-1.0, 2.0, d_in + d_out)
    data_std = np.linspace(0.5, 20.0, d_in + d_out)
    module = GaussianMixtureRegression(
        torch.tensor(w), torch.tensor(mu), torch.tensor(cov), d_in,
        torch.tensor(data_mean), torch.tensor(data_std),
    )
    rng = np.random.default_rng(0)
    x = data_mean[:d_in] + data_std[:d_in] * rng.normal(0.0, 2.0, size=(200, d_in))
    ours = module(torch.tensor(x)).numpy()
    ref = to_gmr_package(module).predict(np.arange(d_in), x)
    np.testing.assert_allclose(ours, ref, rtol=1e-6, atol=1e-9 * data_std[d_in:].max())


def test_variance_matches_gmr_package_conditional() -> None:
    w, mu, cov = random_mixture(6, 3, seed=3)
    module = GaussianMixtureRegression(
        torch.tensor(w), torch.tensor(mu), torch.tensor(cov), 1,
        torch.tensor([0.5, -2.0, 3.0]), torch.tensor([1.5, 10.0, 0.2]),
    )
    gmm = to_gmr_package(module)
    for x0 in (-4.0, -0.3, 0.0, 1.7, 5.0):
        mean, cov_ours = module.predict(torch.tensor([[x0]], dtype=torch.float64),
                                        full_covariance=True)
        mvn = gmm.condition(np.array([0]), np.array([x0])).to_mvn()
        np.testing.assert_allclose(mean[0].numpy(), mvn.mean, rtol=1e-6)
        np.testing.assert_allclose(cov_ours[0].numpy(), mvn.covariance, rtol=1e-6, atol=1e-12)
        _, var = module.predict(torch.tensor([[x0]], dtype=torch.float64))
        np.testing.assert_allclose(var[0].numpy(), np.diag(mvn.covariance), rtol=1e-6)


def test_single_component_is_gaussian_conditional() -> None:
    mu = np.array([[0.3, -1.0, 2.0]])
    cov = np.array([[[2.0, 0.3, 0.8], [0.3, 1.0, -0.2], [0.8, -0.2, 1.5]]])
    module = GaussianMixtureRegression(torch.tensor([1.0], dtype=torch.float64),
                                       torch.tensor(mu), torch.tensor(cov), 2)
    x = np.array([[1.0, 0.5], [-2.0, 3.0], [0.3, -1.0]])
    s_ii, s_oi, s_oo = cov[0, :2, :2], cov[0, 2:, :2], cov[0, 2:, 2:]
    mean_ref = mu[0, 2:] + (s_oi @ np.linalg.solve(s_ii, (x - mu[0, :2]).T)).T
    var_ref = s_oo - s_oi @ np.linalg.solve(s_ii, s_oi.T)
    mean, var = module.predict(torch.tensor(x))
    np.testing.assert_allclose(mean.numpy(), mean_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(var.numpy(), np.broadcast_to(np.diag(var_ref), (3, 1)),
                               rtol=1e-12)


def test_gradcheck_float64() -> None:
    w, mu, cov = random_mixture(4, 3, seed=7)
    module = GaussianMixtureRegression(torch.tensor(w), torch.tensor(mu), torch.tensor(cov), 2,
                                       torch.tensor([0.0, 1.0, 2.0]), torch.tensor([1.0, 2.0, 5.0]))
    x = torch.randn(5, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(module, (x,), eps=1e-6, atol=1e-7)
    assert torch.autograd.gradcheck(lambda t: module.predict(t)[1], (x,), eps=1e-6, atol=1e-7)


@pytest.mark.parametrize("shape", [(1,), (7, 1), (2, 3, 1)])
def test_leading_batch_shapes(shape: tuple[int, ...]) -> None:
    w, mu, cov = random_mixture(3, 2, seed=1)
    module = GaussianMixtureRegression(torch.tensor(w), torch.tensor(mu), torch.tensor(cov), 1)
    x = torch.linspace(-2, 2, int(np.prod(shape)), dtype=torch.float64).reshape(shape)
    mean, var = module.predict(x)
    assert mean.shape == shape and var.shape == shape
    flat = module(x.reshape(-1, 1)).reshape(shape)
    torch.testing.assert_close(mean, flat, rtol=0, atol=0)
    resp = module.responsibilities(x)
    torch.testing.assert_close(resp.sum(-1), torch.ones(shape[:-1], dtype=torch.float64))


def _log_domain_reference(w: np.ndarray, mu: np.ndarray, cov: np.ndarray,
                          x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """GMR moments of a 1-in/1-out mixture at inputs ``x (n,)`` in numpy float64, with the
    responsibilities normalised by log-sum-exp: ``(mean (n,), var (n,), h (n, K))``."""
    s_ii, s_oi, s_oo = cov[:, 0, 0], cov[:, 1, 0], cov[:, 1, 1]
    log_h = (np.log(w) - 0.5 * np.log(2 * np.pi * s_ii)
             - 0.5 * (x[:, None] - mu[:, 0]) ** 2 / s_ii)  # (n, K)
    top = log_h.max(axis=1, keepdims=True)
    h = np.exp(log_h - top)
    h /= h.sum(axis=1, keepdims=True)  # log-sum-exp normalisation
    m_k = mu[:, 1] + s_oi / s_ii * (x[:, None] - mu[:, 0])
    c_k = s_oo - s_oi**2 / s_ii
    mean = (h * m_k).sum(1)
    var = (h * (c_k + (m_k - mean[:, None]) ** 2)).sum(1)
    return mean, var, h


def test_far_inputs_stay_finite() -> None:
    """Log-domain responsibilities: far from every component the densities underflow, the
    regression must not become 0/0; it equals the log-sum-exp reference there."""
    w, mu, cov = random_mixture(5, 2, seed=2)
    x = np.array([-1e3, 1e3, 50.0, 0.3])
    ref_mean, ref_var, ref_h = _log_domain_reference(w / w.sum(), mu, cov, x)
    for dtype in (torch.float32, torch.float64):
        module = GaussianMixtureRegression(torch.tensor(w), torch.tensor(mu), torch.tensor(cov),
                                           1).to(dtype)
        inputs = torch.tensor(x[:, None], dtype=dtype)
        m, v = module.predict(inputs)
        assert torch.isfinite(m).all() and torch.isfinite(v).all() and (v > 0).all()
        tol = 1e-4 if dtype == torch.float32 else 1e-9
        np.testing.assert_allclose(m[:, 0].double().numpy(), ref_mean, rtol=tol, atol=tol)
        np.testing.assert_allclose(v[:, 0].double().numpy(), ref_var, rtol=tol, atol=tol)
        np.testing.assert_allclose(module.responsibilities(inputs).double().numpy(), ref_h,
                                   rtol=tol, atol=tol)


def test_state_dict_round_trip_into_fresh_module() -> None:
    w, mu, cov = random_mixture(5, 2, seed=4)
    src = GaussianMixtureRegression(torch.tensor(w), torch.tensor(mu), torch.tensor(cov), 1,
                                    torch.tensor([1.0, -3.0]), torch.tensor([2.0, 15.0]))
    x = torch.linspace(-6, 6, 50, dtype=torch.float64)[:, None]
    state = src.state_dict()
    fresh = GaussianMixtureRegression.from_state_dict(state)
    torch.testing.assert_close(fresh.predict(x), src.predict(x), rtol=0, atol=0)
    # load into an existing module of the same shape but other values: the derived buffers
    # (precisions, regression matrices) must follow the loaded mixture
    w2, mu2, cov2 = random_mixture(5, 2, seed=5)
    other = GaussianMixtureRegression(torch.tensor(w2), torch.tensor(mu2), torch.tensor(cov2), 1)
    other.load_state_dict(state)
    torch.testing.assert_close(other.predict(x), src.predict(x), rtol=0, atol=0)
    assert set(state) == {"weights", "means", "covariances", "data_mean", "data_std",
                          "_extra_state"}


def test_to_float64_moves_every_buffer_and_keeps_precision() -> None:
    w, mu, cov = random_mixture(4, 2, seed=6)
    ref = GaussianMixtureRegression(torch.tensor(w), torch.tensor(mu), torch.tensor(cov), 1)
    m32 = GaussianMixtureRegression(torch.tensor(w, dtype=torch.float32),
                                    torch.tensor(mu, dtype=torch.float32),
                                    torch.tensor(cov, dtype=torch.float32), 1)
    assert all(b.dtype == torch.float32 for b in m32.buffers())
    m64 = m32.to(torch.float64)
    buffers = dict(m64.named_buffers())
    assert {"_precision_in", "_regression", "_cond_cov", "_log_norm"} <= set(buffers)
    assert all(b.dtype == torch.float64 for b in buffers.values())
    x = torch.linspace(-3, 3, 31, dtype=torch.float64)[:, None]
    # float32-rounded parameters, float64 arithmetic: agreement to float32 parameter precision
    torch.testing.assert_close(m64(x), ref(x), rtol=1e-5, atol=1e-5)
    x32 = x.float()
    torch.testing.assert_close(m32.float()(x32), ref(x).float(), rtol=1e-4, atol=1e-4)


def test_device(device: torch.device, dtype: torch.dtype) -> None:
    w, mu, cov = random_mixture(6, 2, seed=8)
    cpu = GaussianMixtureRegression(torch.tensor(w), torch.tensor(mu), torch.tensor(cov), 1)
    moved = GaussianMixtureRegression(torch.tensor(w), torch.tensor(mu), torch.tensor(cov), 1)
    moved = moved.to(device=device, dtype=dtype)
    assert all(b.device.type == device.type and b.dtype == dtype for b in moved.buffers())
    x = torch.linspace(-3, 3, 41, dtype=torch.float64)[:, None]
    mean, var = moved.predict(x.to(device=device, dtype=dtype))
    assert mean.device.type == device.type and mean.dtype == dtype
    tol = 1e-10 if dtype == torch.float64 else 1e-4
    ref_mean, ref_var = cpu.predict(x)
    torch.testing.assert_close(mean.cpu().double(), ref_mean, rtol=tol, atol=tol)
    torch.testing.assert_close(var.cpu().double(), ref_var, rtol=tol, atol=tol)


def test_fit_matches_sklearn_and_recovers_a_curve() -> None:
    from sklearn.mixture import GaussianMixture

    rng = np.random.default_rng(0)
    x = rng.uniform(-3.0, 3.0, size=600)
    y = 20.0 * np.tanh(x) + rng.normal(0.0, 0.5, size=600)
    module = GaussianMixtureRegression.fit(x, y, num_components=6, seed=3, reg_covar=1e-6)
    assert module.num_components == 6 and module.input_dim == 1
    data = np.stack([x, y], 1)
    z = (data - data.mean(0)) / data.std(0)
    gmm = GaussianMixture(6, covariance_type="full", random_state=3, reg_covar=1e-6).fit(z)
    order = np.argsort(gmm.means_[:, 0])
    np.testing.assert_allclose(module.means.numpy(), gmm.means_[order], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(module.weights.numpy(), gmm.weights_[order], rtol=1e-10)
    grid = torch.linspace(-2.5, 2.5, 51, dtype=torch.float64)[:, None]
    err = module(grid)[:, 0].numpy() - 20.0 * np.tanh(grid[:, 0].numpy())
    assert np.abs(err).max() < 1.0, f"GMR mean off the curve by {np.abs(err).max():.3f}"


def test_validation_errors_name_the_argument() -> None:
    w, mu, cov = random_mixture(3, 2, seed=9)
    module = GaussianMixtureRegression(torch.tensor(w), torch.tensor(mu), torch.tensor(cov), 1)
    with pytest.raises(ValueError, match=r"inputs must have shape \(\.\.\., 1\), got \(4, 2\)"):
        module(torch.zeros(4, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="covariances must have shape"):
        GaussianMixtureRegression(torch.tensor(w), torch.tensor(mu), torch.tensor(cov[:, :1]), 1)
    with pytest.raises(ValueError, match="input_dim"):
        GaussianMixtureRegression(torch.tensor(w), torch.tensor(mu), torch.tensor(cov), 2)
    bad = cov.copy()
    bad[0, 0, 0] = -1.0
    with pytest.raises(ValueError, match="positive definite"):
        GaussianMixtureRegression(torch.tensor(w), torch.tensor(mu), torch.tensor(bad), 1)
    with pytest.raises(ValueError, match="same number of rows"):
        GaussianMixtureRegression.fit(np.zeros(10), np.zeros(11))


def test_integer_means_are_refused_not_truncated() -> None:
    # Before: the buffers took int64 and the input precision truncated to [0, 0].
    with pytest.raises(TypeError,
                       match=r"^means must be a floating-point tensor, got torch\.int64$"):
        GaussianMixtureRegression(torch.tensor([1, 3]), torch.tensor([[0, 0], [1, 1]]),
                                  torch.tensor([[[2, 1], [1, 2]]] * 2), 1)


@pytest.mark.parametrize("change,error,match", [
    ({"data_mean": [float("nan"), 0.0]}, ValueError, r"^GMR data_mean must be finite$"),
    ({"data_mean": [0.0, float("inf")]}, ValueError, r"^GMR data_mean must be finite$"),
    ({"data_std": [float("inf"), 1.0]}, ValueError, r"^GMR data_std must be positive and finite$"),
    ({"covariances": [[[1.0, 0.0], [0.0, -1.0]]] * 2}, ValueError,
     r"^GMR covariances must be positive semi-definite, got component 0 with a conditional "
     r"output variance of -1$"),
    ({"covariances": [[[1.0, 2.0], [2.0, 1.0]]] * 2}, ValueError,
     r"^GMR covariances must be positive semi-definite, got component 0 .* of -3$"),
    ({"input_dim": True}, TypeError, r"^input_dim must be an integer, got True$"),
    ({"input_dim": 1.0}, TypeError, r"^input_dim must be an integer, got 1\.0$"),
])
def test_construction_refuses_bad_statistics(change, error, match) -> None:
    args = {"weights": torch.tensor([1.0, 3.0]), "means": torch.tensor([[0.0, 0.0], [1.0, 1.0]]),
            "covariances": [[[2.0, 1.0], [1.0, 2.0]]] * 2, "input_dim": 1}
    args.update(change)
    with pytest.raises(error, match=match):
        GaussianMixtureRegression(**args)


def test_numpy_integer_input_dim_and_singular_covariance_are_accepted() -> None:
    # Before: np.int64(1) gave "input_dim must be an integer in [1, 1], got np.int64(1)".
    w, mu = torch.tensor([1.0, 3.0]), torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    module = GaussianMixtureRegression(w, mu, torch.tensor([[[1.0, 1.0], [1.0, 1.0]]] * 2),
                                       np.int64(1))
    assert module.input_dim == 1 and type(module.input_dim) is int
    _, var = module.predict(torch.tensor([[0.5]]))
    assert torch.isfinite(var).all() and (var >= 0).all()


@pytest.mark.parametrize("kwargs,error,match", [
    ({"seed": -1}, ValueError, r"^seed must be in \[0, 2\*\*32\), got -1$"),
    ({"seed": 2**32}, ValueError, r"^seed must be in \[0, 2\*\*32\)"),
    ({"seed": 1.5}, TypeError, r"^seed must be an integer, got 1\.5$"),
    ({"reg_covar": -1}, ValueError, r"^reg_covar must be a finite number >= 0, got -1$"),
    ({"reg_covar": float("nan")}, ValueError, r"^reg_covar must be a finite number >= 0"),
    ({"reg_covar": "1e-6"}, TypeError, r"^reg_covar must be a number, got '1e-6'$"),
    ({"num_components": True}, TypeError, r"^num_components must be an integer, got True$"),
    ({"num_components": 2.0}, TypeError, r"^num_components must be an integer, got 2\.0$"),
])
def test_fit_arguments_are_named(kwargs, error, match) -> None:
    # Before: sklearn's InvalidParameterError naming random_state/reg_covar, or "an integer
    # is required" from sklearn for num_components=True.
    x = np.linspace(-1.0, 1.0, 40)
    with pytest.raises(error, match=match):
        GaussianMixtureRegression.fit(x, x**2, **{"num_components": 3, **kwargs})


def test_state_dict_with_integer_buffer_is_refused() -> None:
    w, mu, cov = random_mixture(2, 2, seed=4)
    state = GaussianMixtureRegression(torch.tensor(w), torch.tensor(mu), torch.tensor(cov),
                                      1).state_dict()
    state["means"] = state["means"].round().long()
    with pytest.raises(ValueError, match=r"^GMR buffer 'means' must be a floating tensor, got "
                                         r"torch\.int64$"):
        GaussianMixtureRegression.from_state_dict(state)


def test_a_singular_float32_mixture_and_a_float32_copy_are_accepted() -> None:
    """The semi-definiteness tolerance follows the stored dtype: float32 rounding of a
    singular component (outputs a linear function of the inputs) read as a negative
    variance of ~-2e-7 and refused the mixture, and .float() of a valid float64 one."""
    g = torch.Generator().manual_seed(0)
    A = torch.randn(3, 3, 2, generator=g, dtype=torch.float64)
    cov, w = A @ A.mT, torch.full((3,), 1.0 / 3.0, dtype=torch.float64)
    mu = torch.randn(3, 3, generator=g, dtype=torch.float64)
    module = GaussianMixtureRegression(w, mu, cov, 2)
    assert module.float().means.dtype == torch.float32
    GaussianMixtureRegression(w.float(), mu.float(), cov.float(), 2)
