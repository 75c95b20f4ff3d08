"""Public functions given a list, a numpy array or a string where they take a tensor or a
sequence: one clear error naming the argument, not an AttributeError from inside."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from i2ris_torch.control.mpc import GradientMPC
from i2ris_torch.estimation.kalman import kalman_update
from i2ris_torch.estimation.state import TipAngleEstimator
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


@pytest.mark.parametrize("num_points", [2.5, "10", True])
def test_reference_num_points_must_be_an_integer(num_points):
    with pytest.raises(TypeError, match="^num_points must be an integer"):
        reference_trajectory("horizontal_oval", num_points)
    assert reference_trajectory("horizontal_oval", np.int64(5)).shape == (5, 2)


def test_resolve_references_rejects_a_bare_string():
    with pytest.raises(TypeError, match=r"got the string 'star'; pass \['star'\]"):
        resolve_references("star", 200)
    assert list(resolve_references(("star",), 20)) == ["star"]
