"""The coupled RBF identifier (``rbf.coupled: true``, docs/method.md §10): features over both
DoFs' (x, u) in closed form, the unchanged Kalman form, the decoupled path untouched, and on
an uncoupled plant the same one-step error as the decoupled identifier."""

from __future__ import annotations

import math

import pytest
import torch

from i2ris_torch.config import BenchDataConfig, KalmanConfig, NoiseConfig, RBFConfig, load_config
from i2ris_torch.data import generate_bench_data, load_bench_data
from i2ris_torch.factory import build_model
from i2ris_torch.models.plant import I2RISPlant
from i2ris_torch.models.rbf import CoupledRBFModel, RBFIdentifier, RBFModel

F64 = torch.float64


@pytest.fixture(scope="module")
def uncoupled_data():
    # An uncoupled robot (identity coupling, the default DoFs of the shipped plant) driven by
    # independent motor sweeps, so that a 4-D basis sees both DoFs move on their own.
    return generate_bench_data(BenchDataConfig(excitation="independent"))


@pytest.fixture(scope="module")
def models(uncoupled_data):
    x, u, xn = uncoupled_data.transitions()
    dec = RBFModel.from_data(x, u, xn, RBFConfig(num_basis=10)).double()
    cpl = RBFModel.from_data(x, u, xn, RBFConfig(num_basis=10, coupled=True)).double()
    return dec, cpl


def test_coupled_features_closed_form():
    # phi_{d,i} = exp(-sum_c ((s_c - c_{d,i,c}) / (sqrt(2) sigma_{d,i}))^2) over the
    # standardised s = [(x_1, x_2, u_1, u_2) - mu] / sd.
    m = CoupledRBFModel(2, 3).double()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        m.input_mean.copy_(torch.randn(2, 4, generator=g, dtype=F64))
        m.input_std.copy_(torch.rand(2, 4, generator=g, dtype=F64) + 0.5)
        m.centers.copy_(torch.randn(2, 3, 4, generator=g, dtype=F64))
        m.widths.copy_(torch.rand(2, 3, generator=g, dtype=F64) + 0.5)
        m._refresh()
    x = torch.randn(5, 2, generator=g, dtype=F64)
    u = torch.randn(5, 2, generator=g, dtype=F64)
    s = (torch.cat([x, u], -1)[:, None, None, :] - m.input_mean[None, :, None, :]) \
        / m.input_std[None, :, None, :]
    want = torch.exp(-((s - m.centers) ** 2).sum(-1) / (2 * m.widths**2))
    torch.testing.assert_close(m.features(x, u), want, rtol=1e-12, atol=1e-14)
    assert m.features(x[:, None].expand(5, 7, 2), u[:, None]).shape == (5, 7, 2, 3)
    # No samples-innermost path for the joint basis (docs/method.md §5): MPPI keeps the
    # row-major layout under `auto`, and a samples-innermost input takes the generic path.
    assert not m.samples_innermost
    us = torch.randn(5, 7, 2, generator=g, dtype=F64).transpose(1, 2).contiguous().transpose(1, 2)
    xs = x[:, None].expand(5, 7, 2)
    torch.testing.assert_close(m.f_hat(xs, us), m.f_hat(xs, us.contiguous()), rtol=0, atol=0)


def test_coupled_basis_reduces_to_the_decoupled_one_without_cross_terms():
    # With the other DoF's columns scaled away (huge sd) the coupled basis is the decoupled one.
    dec = RBFModel(2, 4).double()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        dec.input_mean.copy_(torch.randn(2, 2, generator=g, dtype=F64))
        dec.input_std.copy_(torch.rand(2, 2, generator=g, dtype=F64) + 0.5)
        dec.centers.copy_(torch.randn(2, 4, 2, generator=g, dtype=F64))
        dec.widths.copy_(torch.rand(2, 4, generator=g, dtype=F64) + 0.5)
        dec._refresh()
        cpl = CoupledRBFModel(2, 4).double()
        cpl.centers.zero_()
        for d in range(2):
            own = [d, 2 + d]
            cpl.input_std[d] = 1e150
            cpl.input_mean[d, own] = dec.input_mean[d]
            cpl.input_std[d, own] = dec.input_std[d]
            cpl.centers[d, :, own] = dec.centers[d]
        cpl.widths.copy_(dec.widths)
        cpl._refresh()
    x = 10 * torch.randn(6, 2, generator=g, dtype=F64)
    u = 0.1 * torch.randn(6, 2, generator=g, dtype=F64)
    torch.testing.assert_close(cpl.features(x, u), dec.features(x, u), rtol=1e-12, atol=1e-15)


def test_from_data_dispatches_on_coupled(models):
    dec, cpl = models
    assert type(dec) is RBFModel and type(cpl) is CoupledRBFModel
    assert cpl.centers.shape == (2, 10, 4) and cpl.input_std.shape == (2, 4)
    # Own columns keep the data's std, the other DoF's are divided by the cross weight 0.25.
    torch.testing.assert_close(cpl.input_std[0, 1] / cpl.input_std[1, 1],
                               torch.tensor(4.0, dtype=F64))


def test_decoupled_path_is_unchanged():
    # rbf.coupled=false is the plain RBFModel fit, step by step, and refits the shipped asset.
    x, u, xn = load_bench_data().transitions()
    cfg = RBFConfig()
    refit = RBFModel.from_data(x, u, xn, cfg)  # in the default dtype
    assert type(refit) is RBFModel
    manual = RBFModel(2, cfg.num_basis).double()
    manual.fit_centers(x, u, seed=cfg.kmeans_seed, n_init=cfg.kmeans_n_init)
    manual.pretrain(x, u, xn, ridge=cfg.ridge)
    shipped = RBFModel.pretrained(dtype=F64)
    for k in RBFModel._ASSET_BUFFERS:
        want = getattr(manual, k)
        torch.testing.assert_close(getattr(refit, k), want.to(getattr(refit, k).dtype),
                                   rtol=0, atol=0)
        torch.testing.assert_close(want, getattr(shipped, k), rtol=1e-9, atol=1e-12)


def test_kalman_form_is_unchanged(models):
    # One update from P0 = p0 I with a constant R: the scalar closed form per DoF,
    # H = u_d phi_d, K = P H / (H^T P H + R), w' = w + K (dx - H^T w).
    _, cpl = models
    kal = KalmanConfig(p0=1.0, process_noise=0.0, measurement_noise=0.05)
    ident = RBFIdentifier(cpl, kal, "pretrained", NoiseConfig()).double()
    ident.reset(1)
    x = torch.tensor([[3.0, -2.0]], dtype=F64)
    u = torch.tensor([[0.1, -0.05]], dtype=F64)
    xn = torch.tensor([[5.2, -3.1]], dtype=F64)
    w0 = ident.weights.clone()
    ident.update(x, u, xn)
    phi = cpl.features(x, u)[0]  # (D, N)
    for d in range(2):
        h = u[0, d] * phi[d]
        k = h / (h @ h + 0.05)
        want = w0[0, d] + k * ((xn - x)[0, d] - h @ w0[0, d])
        torch.testing.assert_close(ident.weights[0, d], want, rtol=1e-10, atol=1e-12)


def test_coupled_model_is_differentiable_across_dofs(models):
    # Pitch's prediction depends on the yaw increment (what MPC's gradient needs).
    _, cpl = models
    x = torch.tensor([[4.0, -3.0]], dtype=F64)
    u = torch.tensor([[0.05, 0.1]], dtype=F64, requires_grad=True)
    (g,) = torch.autograd.grad(cpl(x, u)[0, 0], u)
    assert g[0, 1] != 0.0


def test_one_step_error_matches_the_decoupled_identifier_on_an_uncoupled_plant(models):
    dec, cpl = models
    plant = I2RISPlant.pretrained(dtype=F64)  # uncoupled: fitted on the same DoF settings
    b, steps = 8, 200
    g = torch.Generator().manual_seed(0)
    k = torch.arange(steps, dtype=F64)[None, :, None]
    freq = torch.rand(b, 1, 2, generator=g, dtype=F64) * 0.05 + 0.01
    phase = torch.rand(b, 1, 2, generator=g, dtype=F64) * 2 * math.pi
    amp = torch.rand(b, 1, 2, generator=g, dtype=F64) * 0.08 + 0.04
    u = amp * torch.sin(2 * math.pi * freq * k + phase)  # (B, S, D): independent per DoF

    def rmse(model: RBFModel) -> float:
        ident = RBFIdentifier(model, KalmanConfig(), "pretrained", NoiseConfig()).double()
        ident.reset(b)
        z = plant.reset(b, None, torch.Generator().manual_seed(1)).measurement
        errors = []
        for s in range(steps):
            z_next = plant.step(u[:, s]).measurement
            errors.append(ident.update(z, u[:, s], z_next).prediction_error)
            z = z_next
        return float(torch.stack(errors).square().mean().sqrt())

    e_dec, e_cpl = rmse(dec), rmse(cpl)
    assert abs(e_cpl - e_dec) <= 0.05 * e_dec, (e_cpl, e_dec)


def test_save_and_load(tmp_path, models):
    _, cpl = models
    pt, js = cpl.save(tmp_path / "coupled")
    back = CoupledRBFModel.load(pt, dtype=F64)
    x, u = torch.randn(4, 2, dtype=F64), 0.1 * torch.randn(4, 2, dtype=F64)
    torch.testing.assert_close(back(x, u), cpl(x, u), rtol=0, atol=0)
    assert RBFModel.asset_metadata(pt)["coupled"] is True
    with pytest.raises(ValueError, match="shape"):
        RBFModel.load(pt)  # a decoupled loader rejects the 4-column layout by name


def test_factory_fits_a_coupled_model_on_the_configured_data():
    model = build_model(load_config(None, ["rbf.coupled=true", "plant.bench_data=realistic",
                                           "rbf.kmeans_n_init=2"]))
    assert isinstance(model, CoupledRBFModel)
    assert type(build_model(load_config(None))) is RBFModel  # default: the shipped asset


def test_factory_never_loads_a_coupled_asset_for_a_decoupled_config(tmp_path, models,
                                                                      monkeypatch):
    """A coupled asset with the default fit settings and the shipped data's hash, listed
    first among the shipped assets, is passed over: its buffers have the coupled layout."""
    import hashlib

    from i2ris_torch import factory
    from i2ris_torch.config import config_to_dict
    from i2ris_torch.data import DEFAULT_BENCH_CSV
    from i2ris_torch.models.rbf import shipped_assets

    _, cpl = models
    digest = hashlib.sha256(DEFAULT_BENCH_CSV.read_bytes()).hexdigest()
    cfg = load_config(None)
    pt, _ = cpl.save(tmp_path / "identifier_coupled",
                     {"rbf": config_to_dict(cfg.rbf), "data_sha256": digest})
    monkeypatch.setattr(factory, "shipped_assets", lambda: [pt, *shipped_assets()])
    model = build_model(cfg)
    assert type(model) is RBFModel
    assert torch.equal(model.centers, RBFModel.pretrained().centers)


@pytest.mark.parametrize("weight,error,match", [
    ("0.5", TypeError, r"^cross_weight must be a number, got '0\.5'$"),
    (None, TypeError, r"^cross_weight must be a number, got None$"),
    (0.0, ValueError, r"^cross_weight must be in \(0, 1\], got 0\.0$"),
    (math.nan, ValueError, r"^cross_weight must be in \(0, 1\], got nan$"),
])
def test_fit_centers_names_a_bad_cross_weight(uncoupled_data, weight, error, match):
    # Before: '0.5' gave "TypeError: '<' not supported between 'float' and 'str'".
    x, u, _ = uncoupled_data.transitions()
    with pytest.raises(error, match=match):
        CoupledRBFModel(2, 3).fit_centers(x, u, n_init=1, cross_weight=weight)
