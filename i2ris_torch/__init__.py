"""i2ris_torch: GPU-ready sampling-based control of the I2RIS eye-surgery snake robot.

Every component is an ``nn.Module``; ``docs/method.md`` says what is computed and
``docs/design.md`` how the package is laid out. Components, configs and protocols are
importable from the package itself and resolved lazily so that ``import i2ris_torch`` stays
cheap; the experiment harness (:mod:`i2ris_torch.experiment`, :mod:`i2ris_torch.factory`,
:mod:`i2ris_torch.results`, :mod:`i2ris_torch.tuning`) and the bench-data tools
(:mod:`i2ris_torch.data`) stay in their submodules.
"""

from __future__ import annotations

import importlib
from typing import Any

from .config import (
    BenchDataConfig,
    ConfigError,
    ControllerSpec,
    ControlLimits,
    CostConfig,
    EstimatorConfig,
    ExperimentConfig,
    GMRConfig,
    KalmanConfig,
    MPCConfig,
    MPPIConfig,
    NoiseConfig,
    PlantConfig,
    RBFConfig,
    RunConfig,
    load_config,
)
from .types import (
    DOF_NAMES,
    Controller,
    ControlResult,
    Dynamics,
    Identifier,
    KalmanStep,
    Plant,
    PlantStep,
)

__version__ = "0.1.0"

_LAZY = {
    "GaussianMixtureRegression": "i2ris_torch.models.gmr",
    "I2RISPlant": "i2ris_torch.models.plant",
    "HysteresisPlant": "i2ris_torch.models.hysteresis",
    "RBFModel": "i2ris_torch.models.rbf",
    "RBFIdentifier": "i2ris_torch.models.rbf",
    "kalman_update": "i2ris_torch.estimation.kalman",
    "TipAngleEstimator": "i2ris_torch.estimation.state",
    "ControllerBase": "i2ris_torch.control.base",
    "QuadraticCost": "i2ris_torch.control.cost",
    "MPPI": "i2ris_torch.control.mppi",
    "GradientMPC": "i2ris_torch.control.mpc",
    "reference_trajectory": "i2ris_torch.trajectories",
    "REFERENCE_NAMES": "i2ris_torch.trajectories",
    "SUITE_NAMES": "i2ris_torch.trajectories",
    "TUNING_NAMES": "i2ris_torch.trajectories",
    "reference_stats": "i2ris_torch.trajectories",
    "simulate": "i2ris_torch.sim",
    "SimResult": "i2ris_torch.sim",
}

__all__ = sorted(
    [
        "BenchDataConfig",
        "ConfigError",
        "ControlLimits",
        "ControlResult",
        "Controller",
        "ControllerSpec",
        "CostConfig",
        "DOF_NAMES",
        "Dynamics",
        "EstimatorConfig",
        "ExperimentConfig",
        "GMRConfig",
        "Identifier",
        "KalmanConfig",
        "KalmanStep",
        "MPCConfig",
        "MPPIConfig",
        "NoiseConfig",
        "Plant",
        "PlantConfig",
        "PlantStep",
        "RBFConfig",
        "RunConfig",
        "load_config",
        *_LAZY,
    ]
)


def __getattr__(name: str) -> Any:
    """Import a component's module on first use."""
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'i2ris_torch' has no attribute {name!r}")


def __dir__() -> list[str]:
    """The public names."""
    return __all__
