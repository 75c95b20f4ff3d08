"""Batched MPPI policy (SPEC §6, paper Algorithm 1 made standard).

Key symbols: ``B`` episodes, ``M`` samples, ``H`` horizon, ``D`` DoFs.

One control step, for every episode and DoF at once (no Python loop over samples/episodes):

1. draw ``eps ~ N(0, I)`` of shape ``(B, M, H, D)`` in one call with the passed generator,
   outside any compiled graph (generators do not compile; drawing outside also makes the
   compiled and the eager step consume the same numbers);
2. sample ``M`` sequences: the paper's random walk from the previously applied control
   ``u_0 = u_prev + sigma eps_0``, ``u_k = u_{k-1} + sigma eps_k``, or Gaussian around the
   warm-started nominal ``U + sigma eps``; optionally sample 0 is the nominal itself;
3. project every sample onto the actuator limits *before* the rollout (SPEC §1);
4. roll out ``x_{k+1} = dynamics(x_k, u_k)`` for all ``(B, M)`` at once (one loop over ``H``);
5. cost per sample and DoF ``(B, M, D)``; DoFs are decoupled (SPEC §1), so the softmin
   weights are computed per DoF (PITFALLS: per-DoF weights beat one joint weighting);
6. ``rho = softmax(-(J - min J) / lambda)`` per ``(B, D)`` (never ``exp(-J / lambda)`` raw,
   which underflows to 0/0 at the paper's lambda); non-finite costs get weight 0; the
   temperature is fixed or found by bisection so that ``ESS / M`` holds a target;
7. ``U = sum_i rho_i u^i`` (re-projected), apply ``U[:, 0]``, roll the model out once more
   under ``U`` to report its predicted states and cost, and shift ``U`` left for next step.

Steps 2-7 are one pure function of tensors, :func:`mppi_step`, which ``torch.compile``
compiles into one graph per input shape (``compile=True``), with a one-time fallback to the
eager function and a warning where compilation fails.
"""

from __future__ import annotations

import functools
import math
import types
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from ..config import ControlLimits, MPPIConfig
from ..types import ControlResult
from .base import Controller, project_controls
from .cost import QuadraticCost

__all__ = ["MPPI", "mppi_step", "softmin_weights", "adaptive_temperature"]

# Adaptive temperature search interval, relative to the largest finite cost spread per
# (B, D): at 1e-6 x spread the softmin is best-of-M, at 1e3 x spread it is uniform (SPEC §6).
_LOG_REL_TEMP_MIN = math.log(1e-6)
_LOG_REL_TEMP_MAX = math.log(1e3)


def softmin_weights(costs: Tensor, temperature: Tensor | float) -> tuple[Tensor, Tensor, Tensor]:
    """Softmin weights over the sample dimension, safe for any temperature and cost scale.

    ``rho = softmax(-(J - min J) / lambda)`` over ``M`` per ``(B, D)`` (SPEC §6). Non-finite
    costs get weight exactly 0. Where every sample of a ``(B, D)`` column is non-finite the
    weights are all 0 and ``valid`` is False there.

    Args:
        costs: ``(B, M, D)`` sample costs.
        temperature: scalar or ``(B, 1, D)`` positive temperature.

    Returns:
        ``weights (B, M, D)``, ``ess (B, D)`` (``1 / sum rho^2``, 0 where not valid) and
        ``valid (B, D)`` bool.
    """
    delta, finite, valid = _cost_spread(costs)
    weights = _weights_from_spread(delta, temperature, valid)
    ess = _ess(weights, valid)
    return weights, ess, valid.squeeze(1)


def _cost_spread(costs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``J - min J`` over finite samples, ``+inf`` for non-finite ones. Shapes ``(B, M, D)``,
    ``(B, M, D)`` bool and ``(B, 1, D)`` bool (some sample finite)."""
    finite = torch.isfinite(costs)
    inf = torch.full_like(costs, math.inf)
    masked = torch.where(finite, costs, inf)
    best = masked.amin(dim=1, keepdim=True)  # (B, 1, D)
    valid = torch.isfinite(best)
    best = torch.where(valid, best, torch.zeros_like(best))
    delta = torch.where(finite, costs - best, inf)  # >= 0, inf marks "no weight"
    return delta, finite, valid


def _weights_from_spread(delta: Tensor, temperature: Tensor | float, valid: Tensor) -> Tensor:
    """Softmax over ``M`` of ``-delta / lambda``. The largest logit is exactly 0 (the best
    sample has ``delta = 0``), so no max-shift is needed and nothing overflows; infinite
    ``delta`` (non-finite costs) gives exactly 0. An all-invalid column (0/0) is zeroed.

    Written out rather than ``torch.softmax(dim=1)``: ATen's softmax over a non-last dim
    always enters a parallel region, which costs milliseconds per call on a busy machine
    (measured 7 ms for a (2, 8, 2) tensor with 2 threads, 10 µs with 1).
    """
    e = torch.exp(-delta / temperature)
    w = e / e.sum(dim=1, keepdim=True)
    return torch.where(valid, w, torch.zeros_like(w))


def _ess(weights: Tensor, valid: Tensor) -> Tensor:
    ess = weights.square().sum(dim=1, keepdim=True).reciprocal()
    return torch.where(valid, ess, torch.zeros_like(ess)).squeeze(1)


def adaptive_temperature(
    costs: Tensor, target_ess_fraction: float, iterations: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Temperature per ``(B, D)`` that holds ``ESS ~= target_ess_fraction * M_finite``.

    Bisection in log space (SPEC §6) over ``lambda in [1e-6, 1e3] x spread``, where ``spread``
    is the largest finite ``J - min J`` of the column, so the search is scale-free. ESS grows
    monotonically with lambda; the upper end of the final bracket is returned, so
    ``ESS >= target`` up to the bracket width ``ln(1e9) / 2**iterations``. Fully vectorised:
    a fixed number of iterations, no data-dependent Python branching.

    Args:
        costs: ``(B, M, D)`` sample costs (non-finite entries get weight 0).
        target_ess_fraction: target ``ESS / M_finite`` in ``(0, 1]``.
        iterations: bisection steps.

    Returns:
        ``weights (B, M, D)``, ``ess (B, D)``, ``temperature (B, D)``, ``valid (B, D)``.
    """
    delta, finite, valid = _cost_spread(costs)
    spread = torch.where(finite, delta, torch.zeros_like(delta)).amax(dim=1, keepdim=True)
    tiny = torch.finfo(costs.dtype).tiny ** 0.5  # keeps spread * 1e-6 a normal number
    spread = spread.clamp_min(tiny)  # (B, 1, D); all-equal costs: any lambda is uniform
    scaled = delta / spread  # in [0, 1] or inf
    n_finite = finite.sum(dim=1, keepdim=True).to(costs.dtype)
    target = (target_ess_fraction * n_finite).clamp_min(1.0)
    lo = torch.full_like(spread, _LOG_REL_TEMP_MIN)
    hi = torch.full_like(spread, _LOG_REL_TEMP_MAX)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        e = torch.exp(-scaled * torch.exp(-mid))  # unnormalised weights, max exactly 1
        # ESS = (sum e)^2 / sum e^2, the same as 1 / sum rho^2 without normalising.
        too_peaked = e.sum(dim=1, keepdim=True).square() < target * e.square().sum(
            dim=1, keepdim=True
        )
        lo = torch.where(too_peaked, mid, lo)
        hi = torch.where(too_peaked, hi, mid)
    rel = torch.exp(hi)
    weights = _weights_from_spread(scaled, rel, valid)
    ess = _ess(weights, valid)
    return weights, ess, (rel * spread).squeeze(1), valid.squeeze(1)


def _per_dof(cost: Tensor, like: Tensor) -> Tensor:
    """A joint ``(B, M)`` cost is broadcast over ``D``; a per-DoF ``(B, M, D)`` passes."""
    if cost.shape == like.shape[:-1]:
        return cost.unsqueeze(-1).expand(like.shape)
    if cost.shape != like.shape:
        raise ValueError(
            f"cost must return shape {tuple(like.shape)} (per DoF) or "
            f"{tuple(like.shape[:-1])} (joint), got {tuple(cost.shape)}"
        )
    return cost


def _rollout(dynamics: Callable[[Tensor, Tensor], Tensor], x: Tensor, controls: Tensor) -> Tensor:
    """States ``x_1 .. x_H`` ``(B, M, H, D)`` from ``x (B, D)`` under ``controls (B, M, H, D)``."""
    xk = x.unsqueeze(1).expand(controls.shape[0], controls.shape[1], x.shape[-1])
    states = []
    for k in range(controls.shape[2]):
        xk = dynamics(xk, controls[:, :, k])
        states.append(xk)
    return torch.stack(states, dim=2)


def mppi_step(
    dynamics: Callable[[Tensor, Tensor], Tensor],
    cost: Callable[[Tensor, Tensor, Tensor], Tensor],
    x: Tensor,
    targets: Tensor,
    eps: Tensor,
    U: Tensor,
    u_prev: Tensor,
    theta: Tensor | None,
    *,
    limits: ControlLimits,
    sampling: str,
    noise_std: float,
    include_nominal: bool,
    temperature: float,
    adaptive: bool,
    target_ess_fraction: float,
    iterations: int,
) -> dict[str, Tensor]:
    """One MPPI step as a pure function of tensors (what ``torch.compile`` compiles).

    Args:
        dynamics: ``dynamics(x, u) -> x_next`` for ``(B, M, D)`` inputs.
        cost: ``cost(states, controls, targets) -> (B, M, D)`` or ``(B, M)``.
        x: ``(B, D)`` current state.
        targets: ``(B, H, D)`` desired ``x_1 .. x_H``, or ``(B, D)`` held over the horizon.
        eps: ``(B, M, H, D)`` standard normal noise.
        U: ``(B, H, D)`` warm-started nominal sequence.
        u_prev: ``(B, D)`` previously applied control.
        theta: ``(B, D)`` motor angles or ``None``.
        limits, sampling, noise_std, include_nominal, temperature, adaptive,
        target_ess_fraction, iterations: see :class:`~i2ris_torch.config.MPPIConfig`.

    Returns:
        dict with ``u (B, D)`` (contiguous copy of ``U[:, 0]``), ``U (B, H, D)`` (new
        sequence), ``U_next (B, H, D)`` (shifted warm start), ``predicted (B, H, D)``,
        ``cost (B, D)``, ``samples (B, M, H, D)``, ``sample_costs / weights (B, M, D)``,
        ``ess / temperature (B, D)``, ``all_invalid (B, D)`` and ``inputs_finite (2,)``
        (``x`` and ``targets`` finite; checked here so that the caller needs one host read).
    """
    inputs_finite = torch.stack([torch.isfinite(x).all(), torch.isfinite(targets).all()])
    if targets.ndim == 2:
        targets = targets.unsqueeze(1).expand(-1, eps.shape[2], -1)
    if sampling == "random_walk":
        # Paper Algorithm 1: u_k^i = u_{k-1}^i + sigma N(0, 1), starting at u_prev.
        samples = u_prev[:, None, None, :] + noise_std * eps.cumsum(dim=2)
    else:
        samples = U[:, None] + noise_std * eps
    if include_nominal:
        samples = torch.cat([U[:, None], samples[:, 1:]], dim=1)
    samples = project_controls(samples, limits, theta)  # (B, M, H, D), feasible (SPEC §1)

    states = _rollout(dynamics, x, samples)  # (B, M, H, D)
    sample_costs = _per_dof(cost(states, samples, targets[:, None]), states[:, :, 0])

    if adaptive:
        weights, ess, temp, valid = adaptive_temperature(
            sample_costs, target_ess_fraction, iterations
        )
    else:
        weights, ess, valid = softmin_weights(sample_costs, temperature)
        temp = torch.full_like(ess, temperature)

    U_new = (weights.unsqueeze(2) * samples).sum(dim=1)  # (B, H, D)
    # All samples of a (B, D) column non-finite: keep the previous nominal for that DoF.
    U_new = torch.where(valid.unsqueeze(1), U_new, U)
    # Limits are convex so the mean is feasible in exact arithmetic; re-project for rounding.
    U_new = project_controls(U_new, limits, theta)

    predicted = _rollout(dynamics, x, U_new[:, None])[:, 0]  # (B, H, D)
    result_cost = _per_dof(
        cost(predicted[:, None], U_new[:, None], targets[:, None]), predicted[:, None, 0]
    )[:, 0]
    # Warm start: shift left by one, repeat the last control (holds the final increment
    # rate rather than stopping abruptly; the tail is resampled anyway).
    U_next = torch.cat([U_new[:, 1:], U_new[:, -1:]], dim=1)
    return {
        "u": U_new[:, 0].clone(),
        "U": U_new,
        "U_next": U_next,
        "predicted": predicted,
        "cost": result_cost,
        "samples": samples,
        "sample_costs": sample_costs,
        "weights": weights,
        "ess": ess,
        "temperature": temp,
        "all_invalid": ~valid,
        "inputs_finite": inputs_finite,
    }


def _bind_step(settings: dict[str, Any]) -> Callable[..., dict[str, Tensor]]:
    """``mppi_step`` with its settings bound, as a function with its own code object.

    Dynamo keeps its compiled graphs (and its recompile limit, 8 by default) per code
    object, and a ``functools.partial`` is traced through one shared wrapper: with several
    MPPI instances (shapes, settings, thread counts) the limit was hit and the step silently
    ran eager. A fresh code object per instance keeps every instance's graphs apart.
    """

    def step(dynamics, cost, x, targets, eps, U, u_prev, theta):  # noqa: ANN001, ANN202
        return mppi_step(dynamics, cost, x, targets, eps, U, u_prev, theta, **settings)

    code = step.__code__.replace()  # a copy: distinct identity, same behaviour
    return types.FunctionType(code, step.__globals__, "mppi_step", None, step.__closure__)


def _compile_candidates(mode: str, device_type: str) -> list[dict[str, Any]]:
    """``torch.compile`` keyword sets to try, best first (SPEC §6: compiled by default).

    ``auto`` on CPU uses inductor's C++ wrapper: the generated graph then allocates its
    buffers in C++ instead of ~100 Python calls, about 20-30 µs less per step at M = 20
    (PITFALLS: the per-call overhead is what bounds small problems). If that fails to
    build, plain inductor is tried before giving up on compilation.
    """
    if mode == "auto":
        if device_type == "cpu":
            return [{"options": {"cpp_wrapper": True}}, {}]
        return [{}]
    return [{"mode": mode}]


def _canonical(t: Tensor) -> Tensor:
    """Row-major strides, also on size-1 dims (a view, no copy, when already contiguous).

    The compiled step is specialised on input strides (``dynamic=False``); a ``(1, D)``
    tensor counts as contiguous whatever its first stride, and graph outputs fed back as
    the next step's ``u_prev`` came with stride ``H·D`` there, which forced a recompile.
    """
    if not t.is_contiguous():
        return t.contiguous()
    shape = t.shape
    if 1 not in shape:  # contiguous without size-1 dims: strides are already row-major
        return t
    expected, acc = [], 1
    for size in reversed(shape):
        expected.append(acc)
        acc *= size
    expected.reverse()
    if t.stride() != tuple(expected):
        t = t.as_strided(shape, expected)
    return t


GeneratorLike = torch.Generator | Sequence[torch.Generator] | None


class MPPI(Controller):
    """Batched MPPI policy with per-DoF softmin weights (SPEC §6).

    Args:
        dynamics: any module with ``dynamics(x, u) -> x_next`` for ``(B, M, D)`` inputs,
            per-episode parameters broadcast over ``M`` (the RBF identifier, a frozen copy,
            a user's model).
        cfg: :class:`~i2ris_torch.config.MPPIConfig` (defaults: the paper preset).
        cost: ``cost(states (B, M, H, D), controls (B, M, H, D), targets (B, 1, H, D))``
            returning ``(B, M, D)`` per DoF or a joint ``(B, M)`` (broadcast over ``D``);
            default :class:`QuadraticCost` with the paper weights.

    Buffers:
        U: ``(B, H, D)`` warm-started nominal sequence (already shifted for the next step:
            left by one, last control repeated).
        u_prev: ``(B, D)`` control applied at the previous step (random-walk start).

    Both are empty until :meth:`reset` (or the first call, which sizes them from ``x``).
    Gaussian sampling centres on ``U``; the paper's random walk starts at ``u_prev`` and uses
    ``U`` only as sample 0 when ``include_nominal`` is set (and as the fallback below).
    ``forward(x, target, generator=None, theta=None)`` returns a
    :class:`~i2ris_torch.types.ControlResult`; ``extras`` holds ``samples (B, M, H, D)``
    (the projected sample sequences) and ``all_invalid (B, D)`` (True where every sample
    cost was non-finite: the previous nominal is kept there, its weights and ESS are 0).

    ``generator`` may be one ``torch.Generator`` (one ``randn`` call for the whole batch;
    episodes get independent noise) or a sequence of ``B`` generators, one per episode, so
    that a batched run reproduces per-episode runs exactly. A generator on another device
    than ``x`` draws there and the noise is copied over.

    With ``cfg.compile`` the step is compiled lazily on the first call per input shape,
    dtype and device (``dynamic=False``: every shape gets its own specialised graph); if
    compilation fails, the eager step is used from then on, with one ``RuntimeWarning``.
    """

    def __init__(
        self,
        dynamics: nn.Module,
        cfg: MPPIConfig | None = None,
        cost: nn.Module | None = None,
    ) -> None:
        cfg = MPPIConfig() if cfg is None else cfg
        super().__init__(
            dynamics, QuadraticCost() if cost is None else cost, cfg.horizon, cfg.limits
        )
        self.cfg = cfg
        self.num_samples = cfg.num_samples
        self.register_buffer("U", torch.zeros(0, cfg.horizon, 0))
        self.register_buffer("u_prev", torch.zeros(0, 0))
        self._eager_step = functools.partial(
            mppi_step,
            limits=cfg.limits,
            sampling=cfg.sampling,
            noise_std=cfg.noise_std,
            include_nominal=cfg.include_nominal,
            temperature=cfg.temperature,
            adaptive=cfg.adaptive_temperature,
            target_ess_fraction=cfg.target_ess_fraction,
            iterations=cfg.temperature_iterations,
        )
        # Per device type: the compiled step and the index of the torch.compile settings
        # in use (see _compile_candidates).
        self._compiled: dict[str, tuple[int, Callable[..., dict[str, Tensor]]]] = {}
        self._compile_failed = not cfg.compile

    def reset(self, batch_size: int, num_dofs: int = 2) -> None:
        """Zero the nominal sequence and the previous control for ``batch_size`` episodes.

        Args:
            batch_size: B.
            num_dofs: D (2: pitch, yaw).
        """
        self._check_reset(batch_size, num_dofs)
        like = self.U
        self.U = like.new_zeros(batch_size, self.horizon, num_dofs)
        self.u_prev = like.new_zeros(batch_size, num_dofs)

    @property
    def compiled(self) -> bool:
        """True unless compilation is off (``compile=False``) or has failed."""
        return not self._compile_failed

    # ----------------------------------------------------------------------------------
    # Compiled / eager step
    # ----------------------------------------------------------------------------------

    def _compiled_for(self, device_type: str, start: int = 0) -> Callable[..., Any] | None:
        entry = self._compiled.get(device_type)
        if entry is not None and entry[0] >= start:
            return entry[1]
        candidates = _compile_candidates(self.cfg.compile_mode, device_type)
        if start >= len(candidates):
            return None
        fn = torch.compile(
            _bind_step(dict(self._eager_step.keywords)),
            dynamic=False,
            **candidates[start],
        )
        self._compiled[device_type] = (start, fn)
        return fn

    def _step(self, *args: Tensor | None) -> dict[str, Tensor]:
        """Run the compiled step, falling back to the eager one (same numbers, SPEC §6)."""
        if self._compile_failed:
            return self._eager_step(self.dynamics, self.cost, *args)
        device_type = args[0].device.type  # type: ignore[union-attr]
        fn = self._compiled_for(device_type)
        while fn is not None:
            try:
                out = fn(self.dynamics, self.cost, *args)
            except Exception as err:  # noqa: BLE001 - decided by the eager rerun below
                # A user error (bad dynamics or cost) raises again in eager and propagates
                # with compilation left on; otherwise the compiler is at fault: try the
                # next settings, then give up on compiling with one warning.
                eager = self._eager_step(self.dynamics, self.cost, *args)
                fn = self._compiled_for(device_type, self._compiled[device_type][0] + 1)
                if fn is None:
                    self._compile_failed = True
                    self._compiled.clear()
                    warnings.warn(
                        f"MPPI: torch.compile failed ({type(err).__name__}: "
                        f"{str(err)[:300]}); using the eager step from now on",
                        RuntimeWarning,
                        stacklevel=4,
                    )
                    return eager
                continue
            if self.cfg.compile_mode == "reduce-overhead":
                # CUDA-graph outputs live in static memory that the next replay overwrites;
                # U and the result must outlive it.
                out = {k: v.clone() for k, v in out.items()}
            return out
        return self._eager_step(self.dynamics, self.cost, *args)

    def _noise(self, shape: tuple[int, ...], generator: GeneratorLike, like: Tensor) -> Tensor:
        """Standard normal ``(B, M, H, D)`` drawn outside the compiled graph."""
        if generator is None:
            return torch.randn(shape, device=like.device, dtype=like.dtype)
        if isinstance(generator, torch.Generator):
            eps = torch.randn(
                shape, generator=generator, device=generator.device, dtype=like.dtype
            )
            return eps.to(like.device)
        if len(generator) != shape[0]:
            raise ValueError(
                f"generator must be one torch.Generator or B={shape[0]} generators, "
                f"got {len(generator)}"
            )
        return torch.stack([
            torch.randn(shape[1:], generator=g, device=g.device, dtype=like.dtype)
            for g in generator
        ]).to(like.device)

    # ----------------------------------------------------------------------------------
    # Public step
    # ----------------------------------------------------------------------------------

    def forward(
        self,
        x: Tensor,
        target: Tensor,
        generator: GeneratorLike = None,
        theta: Tensor | None = None,
    ) -> ControlResult:
        """One control step; validates like :meth:`Controller.forward`.

        The shape checks are the base class's; the NaN/inf checks of ``x`` and ``target``
        run inside the step and are read back once, instead of two host syncs up front
        (each eager op costs microseconds, PITFALLS). Nothing is updated when they fail.

        Args:
            x: ``(B, D)`` current state (measurement or estimate) [deg].
            target: ``(B, D)`` held over the horizon, or ``(B, H, D)`` preview [deg].
            generator: one generator, ``B`` generators (one per episode) or ``None``.
            theta: ``(B, D)`` current motor angles [rad]; when given, the motor range is kept.

        Returns:
            :class:`~i2ris_torch.types.ControlResult` with ``u (B, D)`` to apply.
        """
        if x.ndim != 2:
            raise ValueError(f"x must have shape (B, D), got {tuple(x.shape)}")
        B, D = x.shape
        if target.shape != x.shape and target.shape != (B, self.horizon, D):
            self.expand_target(x, target)  # raises the base class's message
        if theta is not None and theta.shape != x.shape:
            raise ValueError(f"theta must have shape {tuple(x.shape)}, got {tuple(theta.shape)}")
        return self._solve(x, target, generator, theta)

    def _solve(
        self, x: Tensor, targets: Tensor, generator: GeneratorLike, theta: Tensor | None
    ) -> ControlResult:
        """``targets`` is ``(B, D)`` (held) or ``(B, H, D)`` (preview)."""
        B, D = x.shape
        U = self.U
        if U.shape != (B, self.horizon, D):
            if U.numel() != 0 or U.shape[0] not in (0, B) or U.shape[-1] not in (0, D):
                raise ValueError(
                    f"x has shape {tuple(x.shape)} but the controller holds U of shape "
                    f"{tuple(U.shape)}; call reset(batch_size={B}, num_dofs={D})"
                )
            self.reset(B, D)
            U = self.U
        u_prev = self.u_prev
        if U.dtype != x.dtype or U.device != x.device:
            U, u_prev = U.to(x), u_prev.to(x)
        eps = self._noise((B, self.num_samples, self.horizon, D), generator, x)
        if theta is not None:
            theta = _canonical(theta.detach().to(x))
        with torch.no_grad():
            out = self._step(_canonical(x.detach()), _canonical(targets.detach().to(x)), eps,
                             _canonical(U), _canonical(u_prev), theta)
        ok_x, ok_target = out["inputs_finite"].tolist()
        if not ok_x:
            raise ValueError("x contains NaN or inf; pass a finite state estimate")
        if not ok_target:
            raise ValueError("target contains NaN or inf")
        # Plain dict writes: nn.Module.__setattr__ costs microseconds per call.
        self._buffers["U"] = out["U_next"]
        self._buffers["u_prev"] = out["u"]
        return ControlResult(
            u=out["u"],
            U=out["U"],
            cost=out["cost"],
            predicted=out["predicted"],
            sample_costs=out["sample_costs"],
            weights=out["weights"],
            ess=out["ess"],
            temperature=out["temperature"],
            extras={"samples": out["samples"], "all_invalid": out["all_invalid"]},
        )

    def extra_repr(self) -> str:
        c = self.cfg
        return (
            f"M={c.num_samples}, H={c.horizon}, sampling={c.sampling}, "
            f"temperature={'adaptive' if c.adaptive_temperature else c.temperature}, "
            f"noise_std={c.noise_std}, compile={c.compile}"
        )
