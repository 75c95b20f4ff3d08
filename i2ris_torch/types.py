"""Shape glossary, the component protocols and the records they exchange.

Key symbols (used in every docstring and inline shape comment)::

    B  episodes / robots in a batch          M  MPPI samples
    H  horizon (control steps)               D  degrees of freedom (2: pitch, yaw)
    N  RBF basis functions                   K  mixture components
    T  reference points

Units: tip angles ``x`` in degrees, motor angles ``theta`` and increments ``u`` in radians
(``docs/method.md`` §1). ``u`` is the motor increment applied in one control step.

The closed loop (:func:`i2ris_torch.sim.simulate`) talks to its parts only through the
protocols below, so a user's own robot, model or controller plugs in without subclassing:

- :class:`Dynamics` ``model(x, u) -> x_next`` — what controllers and the estimator roll out;
- :class:`Plant` ``reset(...) -> PlantStep``, ``step(u) -> PlantStep`` — the simulated robot;
- :class:`Identifier` — dynamics whose per-episode state is reset and updated online;
- :class:`Controller` ``reset(batch_size)``, ``controller(x, target, ...) -> ControlResult``.
"""

from __future__ import annotations

import math
import numbers
import operator
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "DOF_NAMES",
    "Dynamics",
    "Plant",
    "Identifier",
    "Controller",
    "PlantStep",
    "ControlResult",
    "KalmanStep",
    "real_number",
    "require_generator",
    "require_instance",
    "require_path",
    "resize_to_saved",
    "require_tensor",
    "whole_number",
]

#: Names of the robot's DoFs, in the order of the last dimension ``D`` everywhere.
DOF_NAMES: tuple[str, ...] = ("pitch", "yaw")


@runtime_checkable
class Dynamics(Protocol):
    """The one dynamics protocol: ``model(x, u) -> x_next``.

    ``x`` and ``u`` have shape ``(..., D)`` (for MPPI rollouts ``(B, M, D)``); the result has the
    same shape as ``x``. Implementations must be differentiable in ``u`` so that gradient-based
    MPC can backpropagate through them, and must broadcast any per-episode parameters over
    the extra sample dimension. Inputs need not be contiguous: a module with the optional
    attribute ``samples_innermost = True`` gets MPPI's ``(B, M, D)`` samples as views with
    ``M`` contiguous (``MPPIConfig.samples_innermost``, docs/method.md §5).
    """

    def __call__(self, x: Tensor, u: Tensor) -> Tensor:
        """``x (..., D)`` [deg], ``u (..., D)`` [rad] -> ``x_next (..., D)`` [deg]."""
        ...


@dataclass(frozen=True)
class PlantStep:
    """What a plant reports after ``reset`` or ``step``; everything the loop may read.

    Attributes:
        measurement: ``(B, D)`` camera measurement of the tip angle [deg] (NaN: missing).
        theta: ``(B, D)`` motor angle after the step [rad].
        state: ``(B, D)`` true tip angle after the step [deg].
        model_output: ``(B, D)`` the noise-free model output ``x_model`` [deg].
        noise_variance: ``(B, D)`` variance ``Q_k`` of the process noise injected this step
            [deg^2] (the noise floor is ``sqrt(mean_k Q_k)``, ``docs/method.md`` §2).
    """

    measurement: Tensor
    theta: Tensor
    state: Tensor
    model_output: Tensor
    noise_variance: Tensor


@runtime_checkable
class Plant(Protocol):
    """A simulated (or real) robot: ``reset`` then ``step`` per control step."""

    def reset(
        self,
        batch_size: int,
        theta0: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> PlantStep:
        """Start ``batch_size`` episodes at motor angles ``theta0 (B, D)`` (zeros if None)."""
        ...

    def step(self, u: Tensor) -> PlantStep:
        """Apply motor increments ``u (B, D)`` [rad]; return what the step produced."""
        ...


@dataclass(frozen=True)
class KalmanStep:
    """Diagnostics of one batched Kalman measurement update.

    Attributes:
        innovation: ``(B, D)`` ``z - H^T w`` before the update (0 where skipped).
        innovation_variance: ``(B, D)`` ``H^T P H + R`` (predicted; NaN-free).
        gain_norm: ``(B, D)`` Euclidean norm of the Kalman gain (0 where skipped).
        skipped: ``(B, D)`` bool, True where the measurement update was skipped
            (non-finite measurement or ``|u| < u_eps``); the predict step still ran.
        prediction_error: ``(B, D)`` one-step prediction error ``x_next - x_hat_next`` with the
            weights before the update [deg] (NaN where the measurement is missing).
    """

    innovation: Tensor
    innovation_variance: Tensor
    gain_norm: Tensor
    skipped: Tensor
    prediction_error: Tensor


@runtime_checkable
class Identifier(Protocol):
    """Dynamics with per-episode state learnt online (the RBF identifier, paper §III).

    ``reset`` gives each of ``B`` episodes its own state; ``update`` learns from one observed
    transition ``x -u-> x_next`` per episode; calling it is the dynamics protocol.
    """

    def __call__(self, x: Tensor, u: Tensor) -> Tensor:
        """Predicted next state with each episode's current state of learning."""
        ...

    def reset(self, batch_size: int = 1, generator: torch.Generator | None = None) -> None:
        """Per-episode state for ``batch_size`` episodes."""
        ...

    def update(self, x: Tensor, u: Tensor, x_next: Tensor) -> KalmanStep:
        """One online update from ``(B, D)`` transitions (NaN in ``x_next``: missing)."""
        ...


@dataclass(frozen=True)
class ControlResult:
    """What a controller returns for one control step.

    Attributes:
        u: ``(B, D)`` motor increment to apply now [rad].
        U: ``(B, H, D)`` the optimised control sequence (``U[:, 0] == u``).
        cost: ``(B, D)`` cost of the returned sequence under the controller's model, per DoF
            (the DoFs are decoupled, ``docs/method.md`` §1).
        predicted: ``(B, H, D)`` states predicted by the model under ``U``.
        sample_costs: ``(B, M, D)`` per-sample costs (MPPI), else ``None``.
        weights: ``(B, M, D)`` softmin weights (MPPI), else ``None``.
        ess: ``(B, D)`` effective sample size ``1 / sum rho^2`` (MPPI), else ``None``.
        temperature: ``(B, D)`` temperature used (MPPI), else ``None``.
        iterations: ``(B,)`` optimiser iterations used (MPC), else ``None``.
        grad_norm: ``(B,)`` final gradient norm (MPC), else ``None``.
        extras: further named diagnostics of a controller.
    """

    u: Tensor
    U: Tensor
    cost: Tensor
    predicted: Tensor
    sample_costs: Tensor | None = None
    weights: Tensor | None = None
    ess: Tensor | None = None
    temperature: Tensor | None = None
    iterations: Tensor | None = None
    grad_norm: Tensor | None = None
    extras: dict[str, Tensor] = field(default_factory=dict)

    @classmethod
    def _from_fields(cls, fields: dict[str, Any]) -> ControlResult:
        """An instance holding ``fields``, a dict with every field, which becomes the
        instance's ``__dict__`` as it is (pass a fresh dict; the hot path of a controller that
        builds one per step). The generated ``__init__`` of a frozen
        dataclass sets each field through ``object.__setattr__``: 2.5 µs against 1.0 µs
        here, which an MPPI step of ~110 µs notices (``docs/method.md`` §5, direct calls)."""
        result = object.__new__(cls)
        object.__setattr__(result, "__dict__", fields)
        return result


@runtime_checkable
class Controller(Protocol):
    """A feedback controller over a horizon ``H``: ``reset`` per batch, a call per step."""

    horizon: int

    def reset(self, batch_size: int) -> None:
        """Forget the warm start; prepare for ``batch_size`` episodes."""
        ...

    def __call__(
        self,
        x: Tensor,
        target: Tensor,
        generator: torch.Generator | None = None,
        theta: Tensor | None = None,
    ) -> ControlResult:
        """``x (B, D)``, ``target (B, D)`` or ``(B, H, D)`` -> :class:`ControlResult`."""
        ...


def whole_number(name: str, value: object) -> int:
    """``value`` as an ``int``, as the protocols' ``reset(batch_size)`` take it (numpy
    integers too).

    Raises:
        TypeError: naming ``name``, for a float, a string or a bool.
    """
    if isinstance(value, bool):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    try:
        return operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise TypeError(f"{name} must be an integer, got {value!r}") from None


def real_number(name: str, value: object, *, finite: bool = False) -> float:
    """``value`` as a ``float`` (numpy scalars and 0-d tensors or arrays too), as the library's
    scalar arguments take it.

    Raises:
        TypeError: naming ``name``, for a string, a bool, None or any non-real value (which
            would otherwise fail later in arithmetic, naming nothing).
        ValueError: with ``finite``, for NaN or inf.
    """
    if isinstance(value, (Tensor, np.ndarray)) and value.ndim == 0:
        # One number (one host read); a bool or complex one is still refused below.
        value = value.item()
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {value!r}")
    number = float(value)
    if finite and not math.isfinite(number):
        raise ValueError(f"{name} must be finite, got {value}")
    return number


def require_instance(name: str, value: object, kind: type, article: str = "a",
                     hint: str = "") -> None:
    """Raise a ``TypeError`` naming ``name`` unless ``value`` is a ``kind`` (a config passed
    as a plain dict failed with an AttributeError from deep inside, naming no argument)."""
    if not isinstance(value, kind):
        raise TypeError(f"{name} must be {article} {kind.__name__}{hint}, got "
                        f"{type(value).__name__}")


def require_path(name: str, value: object) -> Path:
    """``value`` as a ``Path``; pathlib's TypeError for None ("expected str, bytes or
    os.PathLike object") named no argument."""
    if not isinstance(value, (str, os.PathLike)):
        raise TypeError(f"{name} must be a path (str or os.PathLike), got "
                        f"{type(value).__name__}")
    return Path(value)


def resize_to_saved(module: torch.nn.Module, state_dict: Mapping[str, Any], prefix: str,
                    names: Sequence[str]) -> None:
    """Give each buffer ``names`` of ``module`` the shape of its entry in ``state_dict``
    before ``load_state_dict`` copies into it: per-episode state (weights, covariances,
    estimates) may have been saved for another batch size than the module now holds."""
    for name in names:
        saved = state_dict.get(prefix + name)
        current = getattr(module, name)
        if isinstance(saved, Tensor) and saved.shape != current.shape:
            setattr(module, name, current.new_empty(saved.shape))


def require_generator(name: str, value: object) -> None:
    """Raise a ``TypeError`` naming ``name`` unless ``value`` is a ``torch.Generator`` or
    ``None`` (a seed or a list passed as a generator would otherwise fail later, inside the
    first draw, with an ``AttributeError`` naming no argument)."""
    if value is not None and not isinstance(value, torch.Generator):
        raise TypeError(f"{name} must be a torch.Generator or None, got {type(value).__name__}")


def require_tensor(name: str, value: object) -> None:
    """Raise a ``TypeError`` naming ``name`` unless ``value`` is a ``torch.Tensor``.

    For the public functions whose inputs are used as tensors at once (a list or a numpy
    array would otherwise fail inside with an ``AttributeError`` naming no argument).
    """
    if not isinstance(value, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
