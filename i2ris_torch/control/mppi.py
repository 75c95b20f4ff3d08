"""Batched MPPI policy (``docs/method.md`` §5, paper Algorithm 1 made standard).

Key symbols: ``B`` episodes, ``M`` samples, ``H`` horizon, ``D`` DoFs.

One control step, for every episode and DoF at once (no Python loop over samples/episodes):

1. draw ``eps ~ N(0, I)`` of shape ``(B, M, H, D)`` in one call with the passed generator,
   outside any compiled graph (generators do not compile; drawing outside also makes the
   compiled and the eager step consume the same numbers);
2. sample ``M`` sequences: the paper's random walk from the previously applied control
   ``u_0 = u_prev + sigma eps_0``, ``u_k = u_{k-1} + sigma eps_k``, or Gaussian around the
   warm-started nominal ``U + sigma eps``; optionally sample 0 is the nominal itself;
3. project every sample onto the actuator limits *before* the rollout (``docs/method.md`` §1);
4. roll out ``x_{k+1} = dynamics(x_k, u_k)`` for all ``(B, M)`` at once (one loop over ``H``);
5. cost per sample and DoF ``(B, M, D)``; DoFs are decoupled, so the softmin weights are
   computed per DoF (per-DoF weights beat one joint weighting, ``docs/method.md`` §11);
6. ``rho = softmax(-(J - min J) / lambda)`` per ``(B, D)`` (never ``exp(-J / lambda)`` raw,
   which underflows to 0/0 at the paper's lambda, ``docs/method.md`` §11); non-finite costs
   get weight 0; the temperature is fixed or found by bisection so that ``ESS / M`` holds a
   target;
7. ``U = sum_i rho_i u^i`` (re-projected), apply ``U[:, 0]``, roll the model out once more
   under ``U`` to report its predicted states and cost, and shift ``U`` left for next step.

Steps 2-7 are one pure function of tensors, :func:`mppi_step`, which ``torch.compile``
compiles into one graph per input shape (``compile=True``, :mod:`.compiled`), with a
one-time fallback to the eager function and a warning where compilation fails.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

from ..config import ControlLimits, MPPIConfig
from ..types import ControlResult
from .base import (
    ControllerBase,
    GeneratorLike,
    Solution,
    finite_flags,
    per_dof_cost,
    project_controls,
    rollout,
    shift_warm_start,
    standard_normal,
)
from .compiled import CompiledFunction, canonical_strides
from .cost import QuadraticCost

__all__ = ["MPPI", "mppi_step", "softmin_weights", "adaptive_temperature"]

# Adaptive temperature search interval, relative to the largest finite cost spread per
# (B, D): at 1e-6 x spread the softmin is best-of-M, at 1e3 x spread it is uniform
# (docs/method.md §5).
_LOG_REL_TEMP_MIN = math.log(1e-6)
_LOG_REL_TEMP_MAX = math.log(1e3)


def softmin_weights(costs: Tensor, temperature: Tensor | float) -> tuple[Tensor, Tensor, Tensor]:
    """Softmin weights over the sample dimension, safe for any temperature and cost scale.

    ``rho = softmax(-(J - min J) / lambda)`` over ``M`` per ``(B, D)`` (``docs/method.md``
    §5). Non-finite costs get weight exactly 0. Where every sample of a ``(B, D)`` column is
    non-finite the weights are all 0 and ``valid`` is False there.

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
    """``1 / sum rho^2`` per ``(B, D)``, 0 where the column has no finite cost."""
    ess = weights.square().sum(dim=1, keepdim=True).reciprocal()
    return torch.where(valid, ess, torch.zeros_like(ess)).squeeze(1)


def adaptive_temperature(
    costs: Tensor, target_ess_fraction: float, iterations: int
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Temperature per ``(B, D)`` that holds ``ESS ~= target_ess_fraction * M_finite``.

    Bisection in log space (``docs/method.md`` §5) over ``lambda in [1e-6, 1e3] x spread``,
    where ``spread`` is the largest finite ``J - min J`` of the column, so the search is
    scale-free. ESS grows monotonically with lambda; the upper end of the final bracket is
    returned, so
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
        limits: actuator limits.
        sampling, noise_std, include_nominal, temperature, adaptive, target_ess_fraction,
        iterations: see :class:`~i2ris_torch.config.MPPIConfig`.

    Returns:
        dict with ``u (B, D)`` (contiguous copy of ``U[:, 0]``), ``U (B, H, D)`` (new
        sequence), ``U_next (B, H, D)`` (shifted warm start), ``predicted (B, H, D)``,
        ``cost (B, D)``, ``samples (B, M, H, D)``, ``sample_costs / weights (B, M, D)``,
        ``ess / temperature (B, D)``, ``all_invalid (B, D)`` and ``inputs_finite (2,)``
        (:func:`~.base.finite_flags` of ``x`` and ``targets``, read back once by the caller).
    """
    inputs_finite = finite_flags(x, targets)
    if targets.ndim == 2:
        targets = targets.unsqueeze(1).expand(-1, eps.shape[2], -1)
    if sampling == "random_walk":
        # Paper Algorithm 1: u_k^i = u_{k-1}^i + sigma N(0, 1), starting at u_prev.
        samples = u_prev[:, None, None, :] + noise_std * eps.cumsum(dim=2)
    else:
        samples = U[:, None] + noise_std * eps
    if include_nominal:
        samples = torch.cat([U[:, None], samples[:, 1:]], dim=1)
    samples = project_controls(samples, limits, theta)  # (B, M, H, D), feasible

    states = rollout(dynamics, x, samples)  # (B, M, H, D)
    sample_costs = per_dof_cost(cost(states, samples, targets[:, None]), states.shape[:2]
                                + states.shape[3:])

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

    predicted = rollout(dynamics, x, U_new[:, None])[:, 0]  # (B, H, D)
    result_cost = per_dof_cost(
        cost(predicted[:, None], U_new[:, None], targets[:, None]),
        (predicted.shape[0], 1, predicted.shape[-1]),
    )[:, 0]
    return {
        "u": U_new[:, 0].clone(),
        "U": U_new,
        "U_next": shift_warm_start(U_new),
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


class MPPI(ControllerBase):
    """Batched MPPI policy with per-DoF softmin weights (``docs/method.md`` §5).

    Args:
        dynamics: any module with ``dynamics(x, u) -> x_next`` for ``(B, M, D)`` inputs,
            per-episode parameters broadcast over ``M`` (the RBF identifier, a frozen copy,
            a user's model).
        cfg: :class:`~i2ris_torch.config.MPPIConfig` (defaults: the paper preset).
        cost: ``cost(states (B, M, H, D), controls (B, M, H, D), targets (B, 1, H, D))``
            returning ``(B, M, D)`` per DoF or a joint ``(B, M)`` (broadcast over ``D``);
            default :class:`QuadraticCost` with the paper weights.
        limits: actuator limits kept by every sample and the result (default
            :class:`~i2ris_torch.config.ControlLimits`; the run's ``RunConfig.limits``).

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
    The finiteness of ``x`` and ``target`` is checked inside the step and read back once
    (:class:`~.base.ControllerBase`); nothing is updated when it fails.

    ``generator`` may be one ``torch.Generator`` (one ``randn`` call for the whole batch;
    episodes get independent noise) or a sequence of ``B`` generators, one per episode, so
    that a batched run reproduces per-episode runs exactly. A generator on another device
    than ``x`` draws there and the noise is copied over.

    With ``cfg.compile`` the step is compiled lazily on the first call per input shape,
    dtype and device (``dynamic=False``: every shape gets its own specialised graph); if
    compilation fails, the eager step is used from then on, with one ``RuntimeWarning``.
    """

    u_prev: Tensor
    _finite_in_step = True

    def __init__(
        self,
        dynamics: nn.Module,
        cfg: MPPIConfig | None = None,
        cost: nn.Module | None = None,
        *,
        limits: ControlLimits | None = None,
    ) -> None:
        cfg = MPPIConfig() if cfg is None else cfg
        limits = ControlLimits() if limits is None else limits
        super().__init__(dynamics, QuadraticCost() if cost is None else cost, cfg.horizon, limits)
        self.cfg = cfg
        self.num_samples = cfg.num_samples
        self.register_buffer("u_prev", torch.zeros(0, 0))
        settings = dict(
            limits=limits,
            sampling=cfg.sampling,
            noise_std=cfg.noise_std,
            include_nominal=cfg.include_nominal,
            temperature=cfg.temperature,
            adaptive=cfg.adaptive_temperature,
            target_ess_fraction=cfg.target_ess_fraction,
            iterations=cfg.temperature_iterations,
        )
        self._step = CompiledFunction(mppi_step, "MPPI", settings=settings,
                                      mode=cfg.compile_mode, enabled=cfg.compile)

    def reset(self, batch_size: int, num_dofs: int = 2) -> None:
        """Zero the nominal sequence and the previous control for ``batch_size`` episodes.

        Args:
            batch_size: B.
            num_dofs: D (2: pitch, yaw).
        """
        super().reset(batch_size, num_dofs)
        self.u_prev = self.U.new_zeros(batch_size, num_dofs)

    @property
    def compiled(self) -> bool:
        """True unless compilation is off (``compile=False``) or has failed."""
        return self._step.compiled

    def _solve(
        self, x: Tensor, target: Tensor, generator: GeneratorLike, theta: Tensor | None
    ) -> Solution:
        """``target`` is ``(B, D)`` (held) or ``(B, H, D)`` (preview), passed as is."""
        B, D = x.shape
        U = self._nominal(x)
        u_prev = self.u_prev
        if u_prev.dtype != x.dtype or u_prev.device != x.device:
            u_prev = u_prev.to(x)
        eps = standard_normal((B, self.num_samples, self.horizon, D), generator, x)
        if theta is not None:
            theta = canonical_strides(theta.detach().to(x))
        target = target.detach()
        if target.dtype != x.dtype or target.device != x.device:  # .to() costs ~1 µs as a no-op
            target = target.to(x)
        with torch.no_grad():
            out = self._step(self.dynamics, self.cost, canonical_strides(x.detach()),
                             canonical_strides(target), eps, canonical_strides(U),
                             canonical_strides(u_prev), theta)
        result = ControlResult(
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
        return result, {"U": out["U_next"], "u_prev": out["u"]}, out["inputs_finite"]

    def extra_repr(self) -> str:
        """Sample count, horizon, sampling, temperature, noise and compile settings."""
        c = self.cfg
        return (
            f"M={c.num_samples}, H={c.horizon}, sampling={c.sampling}, "
            f"temperature={'adaptive' if c.adaptive_temperature else c.temperature}, "
            f"noise_std={c.noise_std}, compile={c.compile}"
        )
