"""Objects from a :class:`~i2ris_torch.config.RunConfig`: plant, identifier, controllers.

Shipped assets are used when their own metadata says they were fitted with the configured
settings; anything else is fitted on the shipped bench data. Whether a controller's model
adapts online or stays at its fitted (prior) weights is decided in one place,
:func:`build_loop`: an adaptive loop gets an :class:`~i2ris_torch.models.rbf.RBFIdentifier`
(per-episode weights, updated by the loop), a frozen loop gets the fitted
:class:`~i2ris_torch.models.rbf.RBFModel` itself and no identifier to update.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .config import (
    ConfigError,
    ControllerSpec,
    MPCConfig,
    MPPIConfig,
    RunConfig,
    config_to_dict,
    from_dict,
)
from .control.base import ControllerBase
from .control.cost import QuadraticCost
from .estimation.state import TipAngleEstimator
from .models.hysteresis import HysteresisPlant
from .models.plant import I2RISPlant
from .models.rbf import RBFIdentifier, RBFModel, shipped_assets
from .types import require_instance

__all__ = ["build_plant", "build_model", "build_controller", "build_loop", "LoopParts", "run_dtype"]

# RBFConfig fields that change the fitted model (init only changes how episodes start).
_RBF_FIT_KEYS = ("num_basis", "ridge", "kmeans_seed", "kmeans_n_init")


def _require(name: str, value: object, kind: type) -> None:
    """A ``TypeError`` naming the argument: a plain dict (a config not loaded through
    :func:`~.config.load_config` or :func:`~.config.from_dict`) failed before with an
    AttributeError from deep inside."""
    source = ("an entry of cfg.experiment.controllers" if kind is ControllerSpec
              else "config.load_config or config.from_dict builds one")
    require_instance(name, value, kind, hint=f" ({source})")


def _bench_data(cfg: RunConfig) -> Any:
    """The bench data of ``cfg.plant.bench_data``: a shipped CSV or generated from
    ``cfg.bench``."""
    from .data import REALISTIC_BENCH_CSV, generate_bench_data, load_bench_data

    if cfg.plant.bench_data == "config":
        return generate_bench_data(cfg.bench)
    return load_bench_data(REALISTIC_BENCH_CSV if cfg.plant.bench_data == "realistic" else None)


def _build_hysteresis_plant(cfg: RunConfig, kwargs: dict[str, Any]) -> HysteresisPlant:
    """``plant.model: gmr_hysteresis`` (docs/method.md §10): the shipped fit of
    ``assets/hysteresis/<bench_data>/`` when its metadata records the configured GMR settings
    and the bench CSV's sha256, else a fit on the configured bench data."""
    import hashlib

    from .data import DEFAULT_BENCH_CSV, REALISTIC_BENCH_CSV
    from .models.hysteresis import hysteresis_asset_dir

    source = cfg.plant.bench_data
    if source != "config":
        directory = hysteresis_asset_dir(source)
        csv = REALISTIC_BENCH_CSV if source == "realistic" else DEFAULT_BENCH_CSV
        meta = HysteresisPlant.asset_metadata(directory)
        if (meta.get("gmr_config") == config_to_dict(cfg.gmr) and csv.is_file()
                and meta.get("bench_data_sha256") == hashlib.sha256(csv.read_bytes()).hexdigest()):
            return HysteresisPlant.from_directory(directory, cfg.plant, **kwargs).double()
    with _fit_errors("gmr", "the hysteresis plant's GMMs on the bench data"):
        return HysteresisPlant.fit(cfg.gmr, cfg.plant, _bench_data(cfg), **kwargs).double()


def run_dtype(cfg: RunConfig) -> torch.dtype:
    """The dtype of the models and controllers of a run (``experiment.dtype``); the plant
    always runs in float64."""
    _require("cfg", cfg, RunConfig)
    return torch.float64 if cfg.experiment.dtype == "float64" else torch.float32


def build_plant(cfg: RunConfig) -> I2RISPlant | HysteresisPlant:
    """The plant in float64 (``cfg.plant.model``). ``gmr``: the shipped fit when its metadata
    records the configured GMR settings and ``plant.bench_data`` is ``default``, else a fit on
    the configured bench data with ``cfg.gmr``. ``gmr_hysteresis``: a
    :class:`~i2ris_torch.models.hysteresis.HysteresisPlant` (same ``Plant`` protocol, same
    ``motor_angle_for``), shipped or fitted likewise."""
    _require("cfg", cfg, RunConfig)
    kwargs: dict[str, Any] = {"noise": cfg.noise, "limits": cfg.limits}
    if cfg.plant.model == "gmr_hysteresis":
        return _build_hysteresis_plant(cfg, kwargs)
    if cfg.plant.bench_data != "default":
        with _fit_errors("gmr", "the plant's GMM on plant.bench_data"):
            return I2RISPlant.fit(cfg.gmr, cfg.plant, _bench_data(cfg), **kwargs).double()
    shipped = I2RISPlant.asset_metadata().get("gmr_config")
    if shipped == config_to_dict(cfg.gmr):
        plant = I2RISPlant.pretrained(cfg.plant, **kwargs)
    else:
        with _fit_errors("gmr", "the plant's GMM on the shipped bench data"):
            plant = I2RISPlant.fit(cfg.gmr, cfg.plant, **kwargs)
    return plant.double()


@contextlib.contextmanager
def _fit_errors(section: str, what: str) -> Iterator[None]:
    """A fit that the data cannot support (too few points for the configured size) as a
    :class:`ConfigError` naming the config section, not the fitting code's own terms."""
    try:
        yield
    except ConfigError:
        raise
    except ValueError as err:
        raise ConfigError(f"cannot fit {what} with these settings: {err}", key=section) from None


@functools.lru_cache(maxsize=4)
def _file_sha256(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def build_model(cfg: RunConfig) -> RBFModel:
    """The fitted RBF model: a shipped asset (:func:`~.models.rbf.shipped_assets`) whose
    metadata records the configured structure and the shipped bench data's SHA-256, else
    fitted on the shipped bench data with ``cfg.rbf`` (e.g. another number of basis
    functions). An asset is the float64 fit of ``train/fit_identifier.py`` with the same
    settings on the same data, so it gives the same model without scikit-learn's k-means at
    start-up (~1.5 s per process, most of it the import). A coupled model (``rbf.coupled``,
    docs/method.md §10) or another ``plant.bench_data`` is always fitted on the configured
    bench data."""
    _require("cfg", cfg, RunConfig)
    from .data import DEFAULT_BENCH_CSV, load_bench_data

    if cfg.rbf.coupled or cfg.plant.bench_data != "default":
        x, u, x_next = _bench_data(cfg).transitions()
        with _fit_errors("rbf", "the identifier on the configured bench data"):
            return RBFModel.from_data(x, u, x_next, cfg.rbf)
    wanted = config_to_dict(cfg.rbf)
    digest = _file_sha256(str(DEFAULT_BENCH_CSV))
    for path in shipped_assets():
        meta = RBFModel.asset_metadata(path)
        fitted = meta.get("rbf", {})
        # A coupled model (its save marks it) has other buffer shapes (docs/method.md §10).
        if (meta.get("data_sha256") == digest and not meta.get("coupled")
                and isinstance(fitted, dict)
                and all(fitted.get(k) == wanted[k] for k in _RBF_FIT_KEYS)):
            return RBFModel.load(path, cfg.rbf.num_basis)
    x, u, x_next = load_bench_data().transitions()
    with _fit_errors("rbf", "the identifier on the shipped bench data"):
        return RBFModel.from_data(x, u, x_next, cfg.rbf)


def _with_overrides(base: Any, overrides: dict[str, Any]) -> Any:
    if not overrides:
        return base
    data = config_to_dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(data.get(key), dict):
            data[key] = {**data[key], **value}
        else:
            data[key] = value
    return from_dict(data, type(base))


def build_controller(spec: ControllerSpec, cfg: RunConfig, dynamics: nn.Module) -> ControllerBase:
    """MPPI or GradientMPC on ``dynamics`` with the run's cost, limits and the spec's
    overrides."""
    _require("spec", spec, ControllerSpec)
    _require("cfg", cfg, RunConfig)
    cost = QuadraticCost.from_config(cfg.cost)
    if spec.type == "mppi":
        from .control.mppi import MPPI

        mcfg: MPPIConfig = _with_overrides(cfg.mppi, dict(spec.overrides))
        return MPPI(dynamics, mcfg, cost, limits=cfg.limits)
    from .control.mpc import GradientMPC

    ccfg: MPCConfig = _with_overrides(cfg.mpc, dict(spec.overrides))
    return GradientMPC(dynamics, ccfg, cost, limits=cfg.limits)


@dataclass
class LoopParts:
    """What one controller spec runs with, built once and reused for every episode batch
    (compiled graphs are then built once per batch shape).

    Attributes:
        controller: the controller on ``dynamics``.
        dynamics: the model the controller and the estimator roll out.
        identifier: the adaptive identifier the loop resets and updates (it is ``dynamics``),
            or ``None`` for a frozen model.
        estimator: the tip-angle estimate when the spec feeds it back or learns from it.
    """

    controller: ControllerBase
    dynamics: nn.Module
    identifier: RBFIdentifier | None
    estimator: TipAngleEstimator | None


def build_loop(spec: ControllerSpec, cfg: RunConfig, model: RBFModel,
               device: torch.device, dtype: torch.dtype) -> LoopParts:
    """Controller, model, identifier and estimator of one controller spec.

    ``spec.model == "adaptive"``: a fresh :class:`RBFIdentifier` on ``model`` (its own
    per-episode filter state); ``"frozen"``: ``model`` itself, at its fitted prior weights.
    """
    _require("spec", spec, ControllerSpec)
    _require("cfg", cfg, RunConfig)
    model = model.to(device=device, dtype=dtype)
    identifier: RBFIdentifier | None = None
    dynamics: nn.Module
    if spec.model == "adaptive":
        identifier = RBFIdentifier(model, cfg.kalman, cfg.rbf.init, cfg.noise)
        identifier = identifier.to(device=device, dtype=dtype)
        dynamics = identifier
    else:
        dynamics = model
    controller = build_controller(spec, cfg, dynamics).to(device)
    estimator = None
    if spec.feedback == "estimate" or spec.identifier_input == "estimate":
        estimator = TipAngleEstimator(dynamics, cfg.estimator, cfg.noise).to(device)
    return LoopParts(controller, dynamics, identifier, estimator)

