"""The closed loop over the protocols: a plain plant class (no ``nn.Module``) runs through
``simulate`` with both controllers, and the records equal what the plant reported."""

from __future__ import annotations

import math

import pytest
import torch

from i2ris_torch.config import MPPIConfig
from i2ris_torch.control.cost import QuadraticCost
from i2ris_torch.control.mpc import GradientMPC
from i2ris_torch.control.mppi import MPPI
from i2ris_torch.sim import preview_targets, simulate
from i2ris_torch.types import Plant
from tests.helpers import LinearModel, LinearPlant, eager_cfg

GAIN = (20.0, 18.0)


class RecordingPlant(LinearPlant):
    """:class:`LinearPlant` that keeps every ``PlantStep`` it returned."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.steps: list = []

    def step(self, u):
        s = super().step(u)
        self.steps.append(s)
        return s


def _controller(kind: str, horizon: int = 5):
    model = LinearModel(GAIN).double()
    cost = QuadraticCost(1.0, 0.01, 1.0)
    if kind == "mppi":
        cfg = MPPIConfig(num_samples=512, horizon=horizon, sampling="gaussian", noise_std=0.005,
                         adaptive_temperature=True, include_nominal=True, compile=False)
        return MPPI(model, cfg, cost).double()
    return GradientMPC(model, eager_cfg(horizon=horizon, max_iterations=50), cost).double()


def test_plain_plant_satisfies_the_protocol():
    assert isinstance(LinearPlant(), Plant)
    assert not isinstance(LinearPlant(), torch.nn.Module)


@pytest.mark.parametrize("kind", ["mppi", "mpc"])
def test_noise_free_linear_loop_reaches_a_constant_target(kind):
    """x[k+1] = x[k] + g u with the controller's own model: the target is reached."""
    B, T = 2, 40
    target = torch.tensor([[2.0, -1.5], [-1.0, 3.0]], dtype=torch.float64)
    ref = target[:, None].expand(B, T, 2).clone()
    plant = LinearPlant(GAIN, q=0.0, r=0.0)
    sim = simulate(plant, _controller(kind), ref, target="preview",
                   plant_generator=torch.Generator().manual_seed(0),
                   control_generator=torch.Generator().manual_seed(1))
    tol = 1e-3 if kind == "mpc" else 0.05
    assert (sim.error[:, -10:].abs() < tol).all(), sim.error[:, -10:].abs().max()
    # The applied increments sum to the motor travel g^-1 (target - x0) with x0 = 0.
    travel = sim.control.sum(1)
    torch.testing.assert_close(travel * torch.tensor(GAIN, dtype=torch.float64), target,
                               atol=tol, rtol=0)


@pytest.mark.parametrize("kind", ["mppi", "mpc"])
def test_records_are_what_the_plant_reported(kind):
    B, T, q = 3, 15, 0.04
    ref = torch.linspace(0.0, 3.0, T, dtype=torch.float64)[None, :, None].expand(B, T, 2)
    ref = ref.contiguous()
    plant = RecordingPlant(gain=GAIN, q=q, r=0.01)
    sim = simulate(plant, _controller(kind), ref, target="hold",
                   plant_generator=torch.Generator().manual_seed(3),
                   control_generator=torch.Generator().manual_seed(4))
    assert len(plant.steps) == T - 1
    torch.testing.assert_close(sim.state, torch.stack([s.state for s in plant.steps], 1),
                               rtol=0, atol=0)
    torch.testing.assert_close(sim.measurement,
                               torch.stack([s.measurement for s in plant.steps], 1),
                               rtol=0, atol=0)
    torch.testing.assert_close(sim.theta, torch.cumsum(sim.control, 1), rtol=0, atol=1e-12)
    torch.testing.assert_close(sim.noise_floor, torch.full((B, 2), math.sqrt(q),
                                                           dtype=torch.float64))
    # The raw measurement is what the controller started from after the first step.
    torch.testing.assert_close(sim.feedback[:, 1:], sim.measurement[:, :-1], rtol=0, atol=0)
    torch.testing.assert_close(sim.target, ref[:, 1:], rtol=0, atol=0)


def test_preview_targets_pad_with_the_last_point():
    ref = torch.arange(5.0)[None, :, None].expand(1, 5, 2)
    out = preview_targets(ref, k=2, horizon=4)
    assert out[0, :, 0].tolist() == [3.0, 4.0, 4.0, 4.0]


def test_bad_arguments_name_themselves():
    plant = LinearPlant(GAIN, q=0.0, r=0.0)
    ref = torch.zeros(1, 5, 2, dtype=torch.float64)
    cases = [
        ({"reference": ref.tolist()}, "reference must be a tensor of shape"),
        ({"reference": ref[:, :1]}, "reference must hold >= 2 points"),
        ({"reference": ref.long()}, "floating-point angles"),
        ({"target": "bogus"}, "target must be one of"),
        ({"feedback": "bogus"}, "feedback must be one of"),
        ({"identifier_input": "bogus"}, "identifier_input must be one of"),
    ]
    for kwargs, words in cases:
        args = {"reference": ref, **kwargs}
        with pytest.raises(ValueError, match=words):
            simulate(plant, _controller("mppi"), args.pop("reference"), **args)


@pytest.mark.parametrize(("kwargs", "error", "message"), [
    ({"plant": None}, TypeError, "plant must satisfy the i2ris_torch.types.Plant protocol, "
                                 "got NoneType"),
    ({"controller": None}, TypeError, "controller must satisfy the i2ris_torch.types.Controller "
                                      "protocol, got NoneType"),
    ({"identifier": 5}, TypeError, "identifier must satisfy the i2ris_torch.types.Identifier "
                                   "protocol, got int"),
    ({"estimator": "kalman"}, TypeError, "estimator must be a TipAngleEstimator or None, got str"),
    ({"on_step": 5}, TypeError, r"on_step must be callable as on_step\(k\) or None, got int"),
    ({"dropout_rate": "0.1"}, TypeError, r"dropout_rate must be a number, got '0.1'"),
])
def test_simulate_names_an_argument_of_the_wrong_kind(kwargs, error, message):
    """Before: AttributeError from inside (``on_step=5`` only after the first step)."""
    args = {"plant": LinearPlant(GAIN), "controller": _controller("mpc")}
    args.update(kwargs)
    ref = torch.zeros(1, 3, 2, dtype=torch.float64)
    rest = {k: v for k, v in args.items() if k not in ("plant", "controller")}
    with pytest.raises(error, match=message):
        simulate(args["plant"], args["controller"], ref, **rest)


def test_simulate_takes_a_controller_wrapper_that_forwards_attributes():
    """The protocol check reads attributes with getattr: a wrapper forwarding them through
    __getattr__ (as torch.compile's OptimizedModule does) is a controller too."""

    class Forwarding:
        def __init__(self, inner):
            self._inner = inner

        def __getattr__(self, name):
            return getattr(self._inner, name)

        def __call__(self, *args, **kwargs):
            return self._inner(*args, **kwargs)

    ref = torch.zeros(1, 4, 2, dtype=torch.float64)
    sim = simulate(LinearPlant(GAIN), Forwarding(_controller("mpc")), ref)
    assert torch.isfinite(sim.rmse).all()
