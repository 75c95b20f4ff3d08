"""i2ris_torch: GPU-ready sampling-based control of the I2RIS eye-surgery snake robot.

Every component is an ``nn.Module``; see SPEC.md for what is computed and DESIGN.md for the
layout. Public names are importable from the package itself and resolved lazily so that
``import i2ris_torch`` stays cheap.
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
    PlantConfig,
    RBFConfig,
    RunConfig,
    load_config,
)
from .types import ControlResult, Dynamics, KalmanStep

__version__ = "0.1.0"

_LAZY = {
    "GaussianMixtureRegression": "i2ris_torch.models.gmr",
    "I2RISPlant": "i2ris_torch.models.plant",
    "RBFIdentifier": "i2ris_torch.models.rbf",
    "kalman_update": "i2ris_torch.estimation.kalman",
    "TipAngleEstimator": "i2ris_torch.estimation.state",
    "Controller": "i2ris_torch.control.base",
    "QuadraticCost": "i2ris_torch.control.cost",
    "MPPI": "i2ris_torch.control.mppi",
    "GradientMPC": "i2ris_torch.control.mpc",
    "generate_bench_data": "i2ris_torch.data",
    "load_bench_data": "i2ris_torch.data",
    "reference_trajectory": "i2ris_torch.trajectories",
    "REFERENCE_NAMES": "i2ris_torch.trajectories",
    "simulate": "i2ris_torch.sim",
    "run_experiment": "i2ris_torch.experiment",
}

__all__ = sorted(
    [
        "BenchDataConfig",
        "ConfigError",
        "ControlLimits",
        "ControlResult",
        "ControllerSpec",
        "CostConfig",
        "Dynamics",
        "EstimatorConfig",
        "ExperimentConfig",
        "GMRConfig",
        "KalmanConfig",
        "KalmanStep",
        "MPCConfig",
        "MPPIConfig",
        "PlantConfig",
        "RBFConfig",
        "RunConfig",
        "load_config",
        *_LAZY,
    ]
)


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'i2ris_torch' has no attribute {name!r}")


def __dir__() -> list[str]:
    return __all__
