"""Batched closed loop (``docs/method.md`` §8): controller -> plant -> measurement -> estimate
-> identifier update -> next target, for B episodes at once.

The loop talks to its parts only through the protocols of :mod:`i2ris_torch.types`: it reads
nothing off the plant but the :class:`~i2ris_torch.types.PlantStep` records it returns.

At step k the controller starts from the fed-back state (the last measurement, or the
estimate of ``docs/method.md`` §7) and aims at reference point ``r[k+1]`` (held over the
horizon, paper) or at ``r[k+1 : k+1+H]`` (preview, padded with the last point). The tracking
error is the true tip angle after the step minus the point it aimed at,
``e[k] = x[k+1] - r[k+1]``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from .control.base import check_generator_like
from .estimation.state import TipAngleEstimator
from .metrics import rmse
from .noise import noise_floor
from .types import Controller, Identifier, Plant, real_number, require_generator

__all__ = ["SimResult", "simulate", "preview_targets"]


@dataclass(frozen=True)
class SimResult:
    """Per-step records of a batched closed loop; S = T - 1 control steps.

    Attributes:
        state: ``(B, S, D)`` true tip angle after each step [deg].
        measurement: ``(B, S, D)`` measurement after each step (NaN where dropped) [deg].
        feedback: ``(B, S, D)`` state the controller started from at each step [deg].
        target: ``(B, S, D)`` the reference point each step aimed at [deg].
        control: ``(B, S, D)`` applied increments [rad].
        theta: ``(B, S, D)`` motor angle after each step [rad].
        noise_variance: ``(B, S, D)`` injected process-noise variance Q_k [deg^2].
        identifier_error: ``(B, S, D)`` identifier one-step prediction error on its input
            signal (NaN where no update input) [deg].
        ess: ``(B, S, D)`` MPPI effective sample size (NaN for other controllers).
        solve_time: ``(S,)`` wall-clock seconds of each batched controller call.
        dropped: ``(B, D)`` number of dropped measurements.
        skipped_updates: ``(B, D)`` identifier updates skipped (missing data, ``|u| < eps``).
        start_state: ``(B, D)`` true tip angle at the start.
    """

    state: Tensor
    measurement: Tensor
    feedback: Tensor
    target: Tensor
    control: Tensor
    theta: Tensor
    noise_variance: Tensor
    identifier_error: Tensor
    ess: Tensor
    solve_time: Tensor
    dropped: Tensor
    skipped_updates: Tensor
    start_state: Tensor

    @property
    def error(self) -> Tensor:
        """``(B, S, D)`` tracking error ``x[k+1] - r[k+1]`` [deg]."""
        return self.state - self.target

    @property
    def rmse(self) -> Tensor:
        """``(B, D)`` RMSE of the true tip angle [deg]."""
        return rmse(self.error)

    @property
    def rmse_measured(self) -> Tensor:
        """``(B, D)`` RMSE of the measurement against the target [deg]."""
        return rmse(self.measurement - self.target)

    @property
    def noise_floor(self) -> Tensor:
        """``(B, D)`` ``sqrt(mean_k Q_k)`` (``docs/method.md`` §2)."""
        return noise_floor(self.noise_variance)


def preview_targets(reference: Tensor, k: int, horizon: int) -> Tensor:
    """``r[k+1 : k+1+H]`` padded with the last point: ``(B, T, D) -> (B, H, D)``."""
    T = reference.shape[1]
    idx = torch.arange(k + 1, k + 1 + horizon, device=reference.device).clamp_max(T - 1)
    return reference.index_select(1, idx)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@torch.no_grad()
def simulate(
    plant: Plant,
    controller: Controller,
    reference: Tensor,
    *,
    identifier: Identifier | None = None,
    estimator: TipAngleEstimator | None = None,
    target: Literal["hold", "preview"] = "hold",
    feedback: Literal["measurement", "estimate"] | None = None,
    identifier_input: Literal["measurement", "estimate"] = "measurement",
    theta0: Tensor | None = None,
    dropout_rate: float = 0.0,
    plant_generator: torch.Generator | None = None,
    control_generator: torch.Generator | None = None,
    identifier_generator: torch.Generator | None = None,
    dropout_generator: torch.Generator | None = None,
    on_step: Callable[[int], None] | None = None,
) -> SimResult:
    """Run B closed-loop episodes at once.

    Args:
        plant: the simulated robot (:class:`~i2ris_torch.types.Plant`).
        controller: any :class:`~i2ris_torch.types.Controller`; its model is whatever it was
            built with (the adaptive ``identifier`` or the fitted model alone).
        reference: ``(B, T, D)`` reference points [deg].
        identifier: reset for the batch and updated online after every step when given
            (:class:`~i2ris_torch.types.Identifier`); ``None`` for a non-adaptive loop.
        estimator: tip-angle estimate of ``docs/method.md`` §7, run alongside when given.
        feedback: what the controller starts from: the last valid measurement or the
            estimate; ``None`` means the estimate when an estimator is given.
        target: ``hold`` (next point over the horizon) or ``preview`` (next H points).
        identifier_input: signal the identifier learns from: the raw measurement or the
            estimate (errors-in-variables lever of ``docs/method.md`` §7; needs ``estimator``).
        theta0: ``(B, D)`` initial motor angles (zeros when ``None``).
        dropout_rate: probability that a measurement is missing (NaN).
        on_step: called with the step index after every step (progress, interruption).

    Returns:
        :class:`SimResult`.
    """
    # Protocol checks, once per episode batch: before, a None or a wrong object failed deep
    # inside with an AttributeError, an on_step after the first step. Plain getattr, not
    # isinstance(obj, Protocol), which from Python 3.12 on misses attributes a wrapper
    # forwards through __getattr__ (torch.compile's OptimizedModule does).
    for name, obj, protocol, needs in (
            ("plant", plant, "Plant", ("reset", "step")),
            ("controller", controller, "Controller", ("reset", "__call__")),
            ("identifier", identifier, "Identifier", ("reset", "update", "__call__"))):
        if obj is None and name == "identifier":
            continue
        absent = [m for m in needs if not callable(getattr(obj, m, None))]
        if name == "controller" and not isinstance(getattr(obj, "horizon", None), int):
            absent.append("horizon")
        if absent:
            raise TypeError(f"{name} must satisfy the i2ris_torch.types.{protocol} protocol, "
                            f"got {type(obj).__name__} (no {', '.join(absent)})")
    if estimator is not None and not isinstance(estimator, TipAngleEstimator):
        raise TypeError(f"estimator must be a TipAngleEstimator or None, got "
                        f"{type(estimator).__name__}")
    if on_step is not None and not callable(on_step):
        raise TypeError(f"on_step must be callable as on_step(k) or None, got "
                        f"{type(on_step).__name__}")
    real_number("dropout_rate", dropout_rate)
    if not isinstance(reference, torch.Tensor) or reference.ndim != 3:
        shape = tuple(reference.shape) if isinstance(reference, torch.Tensor) else reference
        raise ValueError(f"reference must be a tensor of shape (B, T, D), got {shape!r}")
    if reference.shape[1] < 2 or not reference.is_floating_point():
        raise ValueError(f"reference must hold >= 2 points of floating-point angles, got "
                         f"shape {tuple(reference.shape)} and dtype {reference.dtype}")
    for name, value, allowed in (("target", target, ("hold", "preview")),
                                 ("feedback", feedback, ("measurement", "estimate", None)),
                                 ("identifier_input", identifier_input,
                                  ("measurement", "estimate"))):
        if value not in allowed:
            raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")
    for name, gen in (("plant_generator", plant_generator),
                      ("identifier_generator", identifier_generator),
                      ("dropout_generator", dropout_generator)):
        require_generator(name, gen)
    check_generator_like("control_generator", control_generator)
    if not 0.0 <= dropout_rate < 1.0:
        raise ValueError(f"dropout_rate must be in [0, 1), got {dropout_rate}")
    if identifier_input == "estimate" and estimator is None:
        raise ValueError("identifier_input='estimate' needs an estimator")
    if feedback is None:
        feedback = "estimate" if estimator is not None else "measurement"
    if feedback == "estimate" and estimator is None:
        raise ValueError("feedback='estimate' needs an estimator")
    B, T, D = reference.shape
    device = reference.device
    dtype = reference.dtype
    ps = plant.reset(batch_size=B, theta0=theta0, generator=plant_generator)
    z = ps.measurement.to(dtype)
    start_state = ps.state.clone()
    theta = ps.theta.to(dtype)
    controller.reset(B)
    if identifier is not None:
        identifier.reset(B, generator=identifier_generator)
    if estimator is not None:
        estimator.reset(z)
    last_valid = z.clone()
    # The validation above makes `estimator` non-None wherever its estimate is used.
    learn_estimate = identifier_input == "estimate" and estimator is not None
    feed_estimate = feedback == "estimate" and estimator is not None
    update_in = estimator.x.clone() if learn_estimate and estimator is not None else z.clone()

    S = T - 1
    names = (
        "state", "measurement", "feedback", "target", "control", "theta",
        "noise_variance", "identifier_error", "ess",
    )
    rec = {n: torch.full((B, S, D), float("nan"), dtype=dtype, device=device) for n in names}
    solve_time = torch.zeros(S, dtype=torch.float64)
    dropped = torch.zeros(B, D, dtype=torch.long, device=device)
    skipped = torch.zeros(B, D, dtype=torch.long, device=device)
    horizon = controller.horizon

    for k in range(S):
        fb = estimator.x if feed_estimate and estimator is not None else last_valid
        tgt = preview_targets(reference, k, horizon) if target == "preview" else reference[:, k + 1]
        _sync(device)
        t0 = time.perf_counter()
        res = controller(fb, tgt, generator=control_generator, theta=theta)
        _sync(device)
        solve_time[k] = time.perf_counter() - t0
        u = res.u.detach()
        ps = plant.step(u)
        z_next = ps.measurement.to(dtype)
        theta = ps.theta.to(dtype)
        if dropout_rate > 0.0:
            drop = torch.rand(B, D, generator=dropout_generator, device=device) < dropout_rate
            z_next = z_next.masked_fill(drop, float("nan"))
        missing = ~torch.isfinite(z_next)
        # A faulty sensor's +-inf is a missing sample like a dropout: recorded as NaN.
        z_next = z_next.masked_fill(missing, float("nan"))
        dropped += missing.long()

        if estimator is not None:
            estimator.step(u, z_next)
        if identifier is not None:
            nxt = estimator.x if learn_estimate and estimator is not None else z_next
            # A missing measurement leaves no transition to learn from this step.
            nxt = nxt.masked_fill(missing, float("nan"))
            step = identifier.update(update_in, u, nxt)
            skipped += step.skipped.long()
            rec["identifier_error"][:, k] = step.prediction_error.to(dtype)
        last_valid = torch.where(missing, last_valid, z_next)
        if learn_estimate and estimator is not None:
            update_in = estimator.x.clone()
        else:
            update_in = z_next.clone()

        rec["state"][:, k] = ps.state.to(dtype)
        rec["measurement"][:, k] = z_next
        rec["feedback"][:, k] = fb
        rec["target"][:, k] = reference[:, k + 1]
        rec["control"][:, k] = u
        rec["theta"][:, k] = theta
        rec["noise_variance"][:, k] = ps.noise_variance.to(dtype)
        if res.ess is not None:
            rec["ess"][:, k] = res.ess.to(dtype)
        if on_step is not None:
            on_step(k)

    return SimResult(
        **rec,
        solve_time=solve_time,
        dropped=dropped,
        skipped_updates=skipped,
        start_state=start_state.to(dtype),
    )
