"""Public functions given a list, a numpy array or a string where they take a tensor or a
sequence: one clear error naming the argument, not an AttributeError from inside."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from i2ris_torch.config import load_config
from i2ris_torch.control.mpc import GradientMPC
from i2ris_torch.estimation.kalman import kalman_update
from i2ris_torch.estimation.state import TipAngleEstimator
from i2ris_torch.experiment import run_experiment, validate_config
from i2ris_torch.metrics import rmse
from i2ris_torch.models.rbf import RBFIdentifier
from i2ris_torch.trajectories import reference_trajectory, resolve_references
from i2ris_torch.types import require_tensor
from tests.helpers import LinearModel, eager_cfg

NOT_TENSORS = [[[1.0, 2.0]], np.ones((1, 2)), 1.0]


@pytest.fixture(scope="module")
def identifier():
    try:
        ident = RBFIdentifier.pretrained()
    except FileNotFoundError:
        pytest.skip("identifier asset missing")
    ident.reset(1)
    return ident


def test_require_tensor_names_the_argument():
    require_tensor("x", torch.zeros(2))
    with pytest.raises(TypeError, match=r"^x must be a torch\.Tensor, got list$"):
        require_tensor("x", [1.0])


@pytest.mark.parametrize("value", NOT_TENSORS, ids=["list", "ndarray", "float"])
def test_tensor_arguments(identifier, value):
    t = torch.ones(1, 2)
    calls = {
        "error": lambda: rmse(value),
        "U": lambda: GradientMPC(LinearModel(), eager_cfg(horizon=3)).warm_start(value),
        "x": lambda: identifier.model(value, t),
        "u": lambda: identifier(t, value),
        "x_next": lambda: identifier.update(t, t, value),
        "z0": lambda: TipAngleEstimator(LinearModel()).reset(value),
        "z": lambda: TipAngleEstimator(LinearModel()).step(t, value),
        "P": lambda: kalman_update(torch.zeros(1, 3), value, torch.zeros(1, 3),
                                   torch.zeros(1), 1.0),
    }
    for name, call in calls.items():
        with pytest.raises(TypeError, match=rf"^{name} must be a torch\.Tensor"):
            call()


@pytest.mark.parametrize("name, noise", [("Q", -1.0), ("Q", math.nan), ("R", -0.5),
                                         ("R", math.inf)])
def test_kalman_rejects_bad_float_variances(name, noise):
    w, P, H, z = torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3), torch.ones(2, 3), torch.zeros(2)
    kw = {"R": 1.0, "Q": 0.1, name: noise}
    with pytest.raises(ValueError, match=rf"^{name} must be a finite variance >= 0"):
        kalman_update(w, P, H, z, **kw)
    kalman_update(w, P, H, z, R=0.0, Q=0)  # zero variances stay valid


@pytest.mark.parametrize("Q", [torch.tensor(-1e-3), torch.tensor(math.nan),
                               -1e-3 * torch.eye(3), torch.full((2, 3, 3), math.inf)],
                         ids=["negative scalar", "nan scalar", "negative diagonal", "inf matrix"])
def test_kalman_rejects_a_bad_tensor_q(Q):
    w, P, H, z = torch.zeros(2, 3), torch.eye(3).expand(2, 3, 3), torch.ones(2, 3), torch.zeros(2)
    with pytest.raises(ValueError, match=r"^Q must be finite with a diagonal >= 0"):
        kalman_update(w, P, H, z, 1.0, Q)
    # Zero and positive covariances, a scalar and a matrix, stay valid.
    for good in (torch.tensor(0.0), 0.1 * torch.eye(3), torch.full((3, 3), 0.05)):
        w_new, P_new, _ = kalman_update(w, P, H, z, 1.0, good)
        assert torch.isfinite(P_new).all()


@pytest.mark.parametrize("num_points", [2.5, "10", True])
def test_reference_num_points_must_be_an_integer(num_points):
    with pytest.raises(TypeError, match="^num_points must be an integer"):
        reference_trajectory("horizontal_oval", num_points)
    assert reference_trajectory("horizontal_oval", np.int64(5)).shape == (5, 2)


def test_resolve_references_rejects_a_bare_string():
    with pytest.raises(TypeError, match=r"got the string 'star'; pass \['star'\]"):
        resolve_references("star", 200)
    assert list(resolve_references(("star",), 20)) == ["star"]


NOT_GENERATORS = [5, "seed", [torch.Generator()]]


def _plants():
    from i2ris_torch.models.hysteresis import HysteresisPlant
    from i2ris_torch.models.plant import I2RISPlant

    try:
        return [I2RISPlant.pretrained(), HysteresisPlant.pretrained()]
    except FileNotFoundError:
        pytest.skip("plant asset missing")


@pytest.mark.parametrize("value", NOT_GENERATORS, ids=["int", "str", "list"])
def test_plant_generator_must_be_a_generator(value):
    for plant in _plants():
        with pytest.raises(TypeError, match=r"^generator must be a torch\.Generator or None"):
            plant.reset(2, generator=value)
        plant.reset(2, generator=torch.Generator().manual_seed(0))
        theta = plant.theta.clone()
        with pytest.raises(TypeError, match=r"^generator must be a torch\.Generator or None"):
            plant.step(torch.full((2, 2), 0.01), generator=value)
        assert torch.equal(plant.theta, theta)  # nothing updated


def test_plant_batch_size_is_a_whole_number_as_in_the_controllers():
    """A numpy integer was a ValueError in the plants and accepted by the controllers."""
    for plant in _plants():
        assert plant.reset(np.int64(3)).measurement.shape == (3, 2)
        for bad in (2.5, "2", True):
            with pytest.raises(TypeError, match="^batch_size must be an integer"):
                plant.reset(bad)
        with pytest.raises(ValueError, match="^batch_size must be a positive integer, got 0"):
            plant.reset(0)


@pytest.mark.parametrize("value", [5, "seed", [5, 6]], ids=["int", "str", "list of ints"])
def test_controller_generator_must_be_generator_like(identifier, value):
    from i2ris_torch.config import MPPIConfig
    from i2ris_torch.control.mppi import MPPI

    ctrl = MPPI(LinearModel(), MPPIConfig(compile=False))
    ctrl.reset(2)
    with pytest.raises(TypeError, match=r"^generator must be a torch\.Generator, a sequence"):
        ctrl(torch.zeros(2, 2), torch.ones(2, 2), generator=value)
    gens = [torch.Generator().manual_seed(i) for i in range(2)]
    assert ctrl(torch.zeros(2, 2), torch.ones(2, 2), generator=gens).u.shape == (2, 2)


@pytest.mark.parametrize("name", ["plant_generator", "identifier_generator",
                                  "dropout_generator", "control_generator"])
def test_simulate_names_a_bad_generator(name):
    from i2ris_torch.config import MPPIConfig
    from i2ris_torch.control.mppi import MPPI
    from i2ris_torch.sim import simulate

    plant = _plants()[0]
    ctrl = MPPI(LinearModel(), MPPIConfig(compile=False))
    with pytest.raises(TypeError, match=rf"^{name} must be a torch\.Generator"):
        simulate(plant, ctrl, torch.zeros(2, 5, 2), **{name: 7})


def test_resolve_references_names_must_be_strings_and_unique(tmp_path):
    with pytest.raises(TypeError, match=r"^reference names must be strings, got 5 \(int\)$"):
        resolve_references([5], 10)
    csv = tmp_path / "star.csv"
    np.savetxt(csv, reference_trajectory("vertical_oval", 10), delimiter=",",
               header="pitch,yaw", comments="")
    with pytest.raises(ValueError, match=r"^reference 'star' is named twice"):
        resolve_references(["star", str(csv)], 10)  # the file's stem is a built-in's name


def test_quadratic_cost_names_bad_weights_states_and_targets():
    from i2ris_torch.control.cost import QuadraticCost

    z = torch.zeros(4, 5, 2)
    cases = [
        (lambda: QuadraticCost(torch.ones(3))(z, z, z), ValueError,
         r"^state_weight has 3 entries but the states have D=2$"),
        (lambda: QuadraticCost()(z, z, torch.zeros(4, 3, 2)), ValueError,
         r"^targets must broadcast to the states' shape \(4, 5, 2\), got \(4, 3, 2\)$"),
        (lambda: QuadraticCost()(torch.zeros(2), torch.zeros(2), torch.zeros(2)), ValueError,
         r"^states must have shape \(\.\.\., H, D\)"),
        (lambda: QuadraticCost()([[0.0]], z, z), TypeError, r"^states must be a torch\.Tensor"),
        (lambda: QuadraticCost("a"), TypeError, r"^state_weight must be a number or a \(D,\)"),
    ]
    for call, error, match in cases:
        with pytest.raises(error, match=match):
            call()
    # Broadcast targets (held over the horizon, one per episode) and per-DoF weights stay valid.
    assert QuadraticCost(torch.ones(2))(z, z, torch.zeros(4, 1, 2)).shape == (4, 2)


def test_scalar_arguments_take_numpy_and_0_d_values_and_refuse_bools():
    """types.real_number, behind the builders', the models' and simulate's scalars: a 0-d
    array or tensor is one number (the builders took them before these checks)."""
    from i2ris_torch.trajectories import lissajous
    from i2ris_torch.types import real_number

    for value in (2, 2.5, np.float32(2.5), np.array(2.5), torch.tensor(2.5)):
        assert real_number("x", value) == float(value)
    for value in (True, np.bool_(True), torch.tensor(True), np.array([2.5]), "2.5", None):
        with pytest.raises(TypeError, match="^x must be a number, got "):
            real_number("x", value)
    with pytest.raises(ValueError, match="^x must be finite, got nan"):
        real_number("x", float("nan"), finite=True)
    assert np.array_equal(lissajous(20, amp_pitch_deg=np.array(10.0)), lissajous(20))


@pytest.mark.parametrize("call,message", [
    (lambda: load_config(None, "mppi.num_samples=5"),
     r"overrides must be a list of 'key=value' strings, got str \(wrap it in a list\)"),
    (lambda: load_config(None, [5]),
     "overrides must be a list of 'key=value' strings, got list"),
    (lambda: load_config(5),
     "path must be a str or Path"),
    (lambda: run_experiment({}, "."),
     "cfg must be a RunConfig"),
    (lambda: validate_config({}),
     "cfg must be a RunConfig"),
    (lambda: TipAngleEstimator(None), "dynamics must be a callable"),
], ids=["overrides-str", "overrides-int", "path-int", "run-dict", "validate-dict",
        "estimator-none"])
def test_config_and_run_entry_points_name_a_wrong_type(call, message):
    """A bare string of overrides was read character by character ("override 'm' must look
    like key=value"), a dict config failed with an AttributeError, a missing estimator model
    only at the first step."""
    with pytest.raises(TypeError, match=message):
        call()
