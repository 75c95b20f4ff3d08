"""Objects from a config: shipped assets chosen by their own metadata, and "adaptive or
frozen" decided in one place (``build_loop``)."""

from __future__ import annotations

import pytest
import torch

from i2ris_torch.config import ControllerSpec, load_config
from i2ris_torch.factory import build_loop, build_model, build_plant
from i2ris_torch.models.plant import I2RISPlant
from i2ris_torch.models.rbf import RBFIdentifier, RBFModel


def test_shipped_assets_are_used_when_their_metadata_matches():
    cfg = load_config(None)
    plant = build_plant(cfg)
    # The run's plant is the shipped asset loaded at the default dtype, then float64
    # (kept so that results stay comparable with earlier runs).
    shipped = I2RISPlant.pretrained().double()
    theta = torch.linspace(-3.0, 3.0, 7, dtype=torch.float64)[:, None].expand(7, 2)
    assert torch.equal(plant.mean(theta), shipped.mean(theta))
    model = build_model(cfg)
    assert torch.equal(model.centers, RBFModel.pretrained().centers)
    # init only changes how episodes start, not the fitted model.
    random_init = build_model(load_config(None, ["rbf.init=random"]))
    assert torch.equal(random_init.prior_weights, model.prior_weights)


def test_every_shipped_identifier_is_its_fit_and_is_used_without_fitting(monkeypatch):
    """Each shipped identifier asset (N = 10, and N = 15 for tuned.yaml) is bit for bit what
    the fit on the shipped bench data gives at the run's dtype, and build_model loads it
    instead of fitting (no scikit-learn k-means at start-up)."""
    from i2ris_torch import factory
    from i2ris_torch.data import load_bench_data
    from i2ris_torch.models.rbf import shipped_assets

    x, u, x_next = load_bench_data().transitions()
    sizes = sorted(RBFModel.asset_metadata(p)["rbf"]["num_basis"] for p in shipped_assets())
    assert sizes == [10, 15]
    cfgs = [load_config(None, [f"rbf.num_basis={n}"]) for n in sizes]
    fits = [RBFModel.from_data(x, u, x_next, c.rbf) for c in cfgs]

    def no_fit(*_args, **_kwargs):
        raise AssertionError("fitted although a shipped asset matches")

    monkeypatch.setattr(factory.RBFModel, "from_data", no_fit)
    for cfg, fit in zip(cfgs, fits, strict=True):
        model = build_model(cfg)
        assert model.num_basis == cfg.rbf.num_basis
        pairs = zip(model.state_dict().items(), fit.state_dict().items(), strict=True)
        for (k, a), (k2, b) in pairs:
            assert k == k2 and a.dtype == b.dtype and torch.equal(a, b), k


def test_shipped_identifier_is_not_used_for_other_bench_data(monkeypatch):
    """An asset records the SHA-256 of the data it was fitted on: other data is fitted."""
    from i2ris_torch import factory

    fitted: list[int] = []
    real = factory.RBFModel.from_data

    def counting(*args, **kwargs):
        fitted.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(factory.RBFModel, "from_data", counting)
    monkeypatch.setattr(factory, "_file_sha256", lambda _path: "0" * 64)
    model = build_model(load_config(None))
    assert fitted == [1] and model.num_basis == 10


def test_other_structure_is_fitted_on_the_bench_data():
    model = build_model(load_config(None, ["rbf.num_basis=12"]))
    assert model.num_basis == 12
    assert torch.isfinite(model.prior_weights).all() and model.prior_weights.abs().sum() > 0


def test_noise_and_limits_reach_the_plant():
    cfg = load_config(None, ["noise.process_coeff=0.05", "limits.motor_max=2.0"])
    plant = build_plant(cfg)
    s = plant.reset(2, theta0=torch.full((2, 2), 2.5, dtype=torch.float64))
    assert (s.theta == 2.0).all()  # clipped to the configured motor range
    torch.testing.assert_close(s.noise_variance, 0.05 * s.model_output.abs())


def test_adaptive_or_frozen_is_one_decision():
    cfg = load_config(None, ["mppi.compile=false"])
    model = build_model(cfg)
    device, dtype = torch.device("cpu"), torch.float32
    adaptive = build_loop(ControllerSpec(name="a", type="mppi"), cfg, model, device, dtype)
    frozen = build_loop(ControllerSpec(name="f", type="mppi", model="frozen",
                                       feedback="estimate"), cfg, model, device, dtype)
    assert isinstance(adaptive.identifier, RBFIdentifier)
    assert adaptive.controller.dynamics is adaptive.identifier
    assert adaptive.identifier.model is model  # shared fitted model, own filter state
    assert frozen.identifier is None
    assert frozen.controller.dynamics is model and frozen.estimator is not None
    assert frozen.estimator.dynamics is model
    # Learning in the adaptive loop never touches the frozen model.
    ident = adaptive.identifier
    ident.reset(1)
    x, u = torch.tensor([[5.0, -5.0]]), torch.tensor([[0.05, -0.05]])
    before = model(x, u).clone()
    for _ in range(20):
        ident.update(x, u, x + 3.0)
    assert not torch.allclose(ident(x, u), before)
    assert torch.equal(model(x, u), before)


def test_factory_functions_name_a_config_passed_as_a_dict():
    """Before: AttributeError ('dict' object has no attribute ...) from inside."""
    from i2ris_torch import factory
    from i2ris_torch.config import RunConfig

    cfg = RunConfig()
    spec = cfg.experiment.controllers[0]
    for call, name in ((lambda: factory.run_dtype({}), "cfg"),
                       (lambda: factory.build_plant(None), "cfg"),
                       (lambda: factory.build_model({"rbf": {}}), "cfg"),
                       (lambda: factory.build_controller({"type": "mppi"}, cfg, None), "spec"),
                       (lambda: factory.build_controller(spec, {}, None), "cfg")):
        with pytest.raises(TypeError, match=f"^{name} must be a "):
            call()
