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

__all__ = [
    "MPPI",
    "mppi_step",
    "softmin_weights",
    "adaptive_temperature",
    "ar1_noise",
    "feedforward_controls",
]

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
    returned, so ``ESS >= target`` up to the bracket width ``ln(1e9) / 2**iterations``. Fully
    vectorised: a fixed number of iterations, no data-dependent Python branching.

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


def ar1_noise(eps: Tensor, beta: float) -> Tensor:
    """AR(1) noise along the horizon: ``e_0 = n_0``, ``e_k = beta e_{k-1} + sqrt(1-beta^2) n_k``.

    Every ``e_k`` keeps unit variance (``e_0`` starts stationary) and the lag-l correlation is
    ``beta^l``: smooth (coloured) samples at the same per-step exploration
    (``docs/method.md`` §5, adaptive search). ``beta = 0`` returns ``eps`` itself.

    Args:
        eps: ``(..., H, D)`` standard normal noise.
        beta: lag-1 correlation in ``[0, 1)``.

    Returns:
        ``(..., H, D)`` correlated standard normal noise.
    """
    if beta == 0.0:
        return eps
    scale = math.sqrt(1.0 - beta * beta)
    out = [eps[..., 0, :]]
    for k in range(1, eps.shape[-2]):
        out.append(beta * out[-1] + scale * eps[..., k, :])
    return torch.stack(out, dim=-2)


def feedforward_controls(
    dynamics: Callable[[Tensor, Tensor], Tensor],
    x: Tensor,
    targets: Tensor,
    U: Tensor,
    theta: Tensor | None,
    limits: ControlLimits,
    iterations: int,
) -> Tensor:
    """Controls that make the model's rollout hit the previewed targets, inside the limits.

    Step by step along the horizon, per DoF, ``iterations`` Newton steps on the scalar
    equation ``dynamics(x_k, u) = r_{k+1}`` in ``u``, starting from the warm start ``U_k``;
    the slope is a central finite difference through ``dynamics`` (any model of the protocol;
    the DoFs are decoupled, ``docs/method.md`` §1, so perturbing every DoF at once gives
    every DoF's own slope). Each Newton iterate is clipped to the increment limit and, with
    ``theta``, to the motor range left at that step. ``x_{k+1}`` is the model's state under
    the final ``u_k``, so a clipped step is caught up later. The three evaluations of one
    Newton step are one ``dynamics`` call on ``(B, 3, D)``.

    Args:
        dynamics: ``dynamics(x, u) -> x_next`` for ``(B, M, D)`` inputs.
        x: ``(B, D)`` current state.
        targets: ``(B, H, D)`` desired ``x_1 .. x_H``.
        U: ``(B, H, D)`` warm start (Newton's starting point).
        theta: ``(B, D)`` motor angles or ``None``.
        limits: actuator limits.
        iterations: Newton steps per horizon step.

    Returns:
        ``(B, H, D)`` feasible increments.
    """
    h = _FD_STEP
    a = limits.max_increment
    lo_u = torch.full_like(x, -a)
    hi_u = torch.full_like(x, a)
    angle = None if theta is None else theta.to(x.dtype)
    xk = x
    out = []
    for k in range(U.shape[1]):
        lo, hi = lo_u, hi_u
        if angle is not None:
            lo = torch.maximum(lo, limits.motor_min - angle)
            hi = torch.minimum(hi, limits.motor_max - angle)
        u = torch.minimum(torch.maximum(U[:, k], lo), hi)
        r = targets[:, k]
        x3 = xk.unsqueeze(1).expand(-1, 3, -1)  # (B, 3, D)
        for _ in range(iterations):
            u3 = torch.stack([u - h, u, u + h], dim=1)  # (B, 3, D)
            f3 = dynamics(x3, u3)
            slope = (f3[:, 2] - f3[:, 0]) / (2.0 * h)
            # A flat model (|slope| ~ 0) gives no usable Newton step: keep u there.
            flat = slope.abs() < _MIN_SLOPE
            step = (f3[:, 1] - r) / torch.where(flat, torch.ones_like(slope), slope)
            u = torch.where(flat, u, u - step)
            u = torch.minimum(torch.maximum(u, lo), hi)
        xk = dynamics(xk.unsqueeze(1), u.unsqueeze(1))[:, 0]
        if angle is not None:
            angle = angle + u
        out.append(u)
    return torch.stack(out, dim=1)


# Central-difference step of the feed-forward inversion [rad]: the identifier's slope changes
# over ~0.1 rad, and a 1e-3 rad step keeps the float32 rounding of x (~1e-6 deg) far below
# the difference (~2e-2 deg at 20 deg/rad).
_FD_STEP = 1e-3
# Slopes below this [deg/rad] are treated as zero by the feed-forward Newton step.
_MIN_SLOPE = 1e-6


def mppi_step(
    dynamics: Callable[[Tensor, Tensor], Tensor],
    cost: Callable[[Tensor, Tensor, Tensor], Tensor],
    x: Tensor,
    targets: Tensor,
    eps: Tensor,
    U: Tensor,
    u_prev: Tensor,
    theta: Tensor | None,
    sigma: Tensor | None = None,
    *,
    limits: ControlLimits,
    sampling: str,
    noise_std: float,
    include_nominal: bool,
    temperature: float,
    adaptive: bool,
    target_ess_fraction: float,
    iterations: int,
    noise_adaptation: float = 0.0,
    noise_adaptation_center: str = "new",
    noise_std_min: float = 0.0,
    noise_std_max: float = math.inf,
    feedforward: str = "off",
    feedforward_iterations: int = 2,
    mppi_iterations: int = 1,
    noise_smoothing: float = 0.0,
) -> dict[str, Tensor]:
    """One MPPI step as a pure function of tensors (what ``torch.compile`` compiles).

    Args:
        dynamics: ``dynamics(x, u) -> x_next`` for ``(B, M, D)`` inputs.
        cost: ``cost(states, controls, targets) -> (B, M, D)`` or ``(B, M)``.
        x: ``(B, D)`` current state.
        targets: ``(B, H, D)`` desired ``x_1 .. x_H``, or ``(B, D)`` held over the horizon.
        eps: ``(B, M, H, D)`` standard normal noise; ``(B, I, M, H, D)`` with
            ``mppi_iterations = I > 1`` (fresh noise for every iteration).
        U: ``(B, H, D)`` warm-started nominal sequence.
        u_prev: ``(B, D)`` previously applied control.
        theta: ``(B, D)`` motor angles or ``None``.
        sigma: ``(B, D)`` per-(episode, DoF) sampling std; used (and required) only with
            ``noise_adaptation > 0``, else ``noise_std`` is used.
        limits: actuator limits.
        sampling, noise_std, include_nominal, temperature, adaptive, target_ess_fraction,
        noise_adaptation, noise_adaptation_center, noise_std_min, noise_std_max, feedforward,
        feedforward_iterations, noise_smoothing: see :class:`~i2ris_torch.config.MPPIConfig`.
        iterations: bisection steps of the adaptive temperature
            (``MPPIConfig.temperature_iterations``).
        mppi_iterations: MPPI iterations per step (``MPPIConfig.iterations``).

    Returns:
        dict with ``u (B, D)`` (contiguous copy of ``U[:, 0]``), ``U (B, H, D)`` (new
        sequence), ``U_next (B, H, D)`` (shifted warm start), ``predicted (B, H, D)``,
        ``cost (B, D)``, ``samples (B, M, H, D)``, ``sample_costs / weights (B, M, D)``,
        ``ess / temperature (B, D)``, ``all_invalid (B, D)``, ``sigma (B, D)`` (the
        sampling std for the next step; ``noise_std`` everywhere without adaptation) and
        ``inputs_finite (2,)`` (:func:`~.base.finite_flags` of ``x`` and ``targets``, read
        back once by the caller); samples, costs, weights, ESS and temperature are those of
        the last iteration.
    """
    inputs_finite = finite_flags(x, targets)
    horizon = eps.shape[-2]
    if targets.ndim == 2:
        targets = targets.unsqueeze(1).expand(-1, horizon, -1)
    adapt = noise_adaptation > 0.0
    if adapt and sigma is None:
        raise ValueError("mppi_step: noise_adaptation > 0 needs the sigma (B, D) buffer")
    ff = None
    if feedforward != "off":
        ff = feedforward_controls(dynamics, x, targets, U, theta, limits,
                                  feedforward_iterations)  # (B, H, D)
    centre = ff if (ff is not None and feedforward == "nominal") else U
    sig = sigma
    out: dict[str, Tensor] = {}
    for j in range(mppi_iterations):
        noise = eps if mppi_iterations == 1 else eps[:, j]  # (B, M, H, D)
        noise = ar1_noise(noise, noise_smoothing)
        if adapt:
            assert sig is not None
            scaled = sig[:, None, None, :] * noise
        else:
            scaled = noise_std * noise
        if sampling == "random_walk" and j == 0:
            # Paper Algorithm 1: u_k^i = u_{k-1}^i + sigma N(0, 1), starting at u_prev.
            samples = u_prev[:, None, None, :] + scaled.cumsum(dim=2)
        else:
            # Later iterations refine the previous iteration's mean: Gaussian around it.
            samples = centre[:, None] + scaled
        if include_nominal:
            samples = torch.cat([centre[:, None], samples[:, 1:]], dim=1)
        if ff is not None and feedforward == "sample":
            samples = torch.cat([samples[:, :-1], ff[:, None]], dim=1)
        samples = project_controls(samples, limits, theta)  # (B, M, H, D), feasible

        states = rollout(dynamics, x, samples)  # (B, M, H, D)
        sample_costs = per_dof_cost(cost(states, samples, targets[:, None]),
                                    states.shape[:2] + states.shape[3:])

        if adaptive:
            weights, ess, temp, valid = adaptive_temperature(
                sample_costs, target_ess_fraction, iterations
            )
        else:
            weights, ess, valid = softmin_weights(sample_costs, temperature)
            temp = torch.full_like(ess, temperature)

        U_new = (weights.unsqueeze(2) * samples).sum(dim=1)  # (B, H, D)
        # All samples of a (B, D) column non-finite: keep the centre for that DoF.
        U_new = torch.where(valid.unsqueeze(1), U_new, centre)
        # Limits are convex so the mean is feasible in exact arithmetic; re-project for
        # rounding.
        U_new = project_controls(U_new, limits, theta)
        if adapt:
            assert sig is not None
            sig = _adapt_sigma(sig, samples, weights, U_new if noise_adaptation_center ==
                               "new" else centre, valid, noise_adaptation, noise_std_min,
                               noise_std_max)
        centre = U_new
        out = {"samples": samples, "sample_costs": sample_costs, "weights": weights,
               "ess": ess, "temperature": temp, "all_invalid": ~valid}

    U_new = centre
    predicted = rollout(dynamics, x, U_new[:, None])[:, 0]  # (B, H, D)
    result_cost = per_dof_cost(
        cost(predicted[:, None], U_new[:, None], targets[:, None]),
        (predicted.shape[0], 1, predicted.shape[-1]),
    )[:, 0]
    if sig is None:
        sig = torch.full_like(u_prev, noise_std)
    return {
        "u": U_new[:, 0].clone(),
        "U": U_new,
        "U_next": shift_warm_start(U_new),
        "predicted": predicted,
        "cost": result_cost,
        **out,
        "sigma": sig,
        "inputs_finite": inputs_finite,
    }


def _adapt_sigma(sigma: Tensor, samples: Tensor, weights: Tensor, centre: Tensor,
                 valid: Tensor, alpha: float, lo: float, hi: float) -> Tensor:
    """Smoothed weighted std of the samples about ``centre`` (``docs/method.md`` §5).

    ``s = sqrt(sum_i rho_i mean_k (u_ik - c_k)^2)`` per ``(B, D)``, then
    ``clip((1 - alpha) sigma + alpha s, lo, hi)``; a column without a finite cost keeps its
    sigma. Shapes: ``sigma (B, D)``, ``samples (B, M, H, D)``, ``weights (B, M, D)``,
    ``centre (B, H, D)``, ``valid (B, D)``.
    """
    dev2 = (samples - centre[:, None]).square().mean(dim=2)  # (B, M, D)
    s = (weights * dev2).sum(dim=1).sqrt()  # (B, D)
    new = ((1.0 - alpha) * sigma + alpha * s).clamp(lo, hi)
    return torch.where(valid, new, sigma)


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
        sigma: ``(B, D)`` per-(episode, DoF) sampling std, ``noise_std`` after :meth:`reset`;
            updated only with ``noise_adaptation > 0`` (``docs/method.md`` §5).

    All are empty until :meth:`reset` (or the first call, which sizes them from ``x``).
    Gaussian sampling centres on ``U``; the paper's random walk starts at ``u_prev`` and uses
    ``U`` only as sample 0 when ``include_nominal`` is set (and as the fallback below).
    ``forward(x, target, generator=None, theta=None)`` returns a
    :class:`~i2ris_torch.types.ControlResult`; ``extras`` holds ``samples (B, M, H, D)``
    (the projected sample sequences) and ``all_invalid (B, D)`` (True where every sample
    cost was non-finite: the previous nominal is kept there, its weights and ESS are 0).
    The finiteness of ``x`` and ``target`` is checked inside the step and read back once
    (:class:`~.base.ControllerBase`); nothing is updated when it fails. ``generator``: one
    generator or ``B`` of them (:func:`~.base.standard_normal`). With ``cfg.compile`` the
    step is compiled lazily per input shape, dtype and device (:mod:`.compiled`).
    """

    u_prev: Tensor
    sigma: Tensor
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
        self.register_buffer("sigma", torch.zeros(0, 0))
        settings = dict(
            limits=limits,
            sampling=cfg.sampling,
            noise_std=cfg.noise_std,
            include_nominal=cfg.include_nominal,
            temperature=cfg.temperature,
            adaptive=cfg.adaptive_temperature,
            target_ess_fraction=cfg.target_ess_fraction,
            iterations=cfg.temperature_iterations,
            noise_adaptation=cfg.noise_adaptation,
            noise_adaptation_center=cfg.noise_adaptation_center,
            noise_std_min=cfg.noise_std_min,
            noise_std_max=cfg.noise_std_max,
            feedforward=cfg.feedforward,
            feedforward_iterations=cfg.feedforward_iterations,
            mppi_iterations=cfg.iterations,
            noise_smoothing=cfg.noise_smoothing,
        )
        self._step = CompiledFunction(mppi_step, "MPPI", settings=settings,
                                      mode=cfg.compile_mode, enabled=cfg.compile)

    def reset(self, batch_size: int, num_dofs: int = 2) -> None:
        """Zero the nominal sequence and the previous control, and set the per-DoF sampling
        std to ``noise_std``, for ``batch_size`` episodes.

        Args:
            batch_size: B.
            num_dofs: D (2: pitch, yaw).
        """
        super().reset(batch_size, num_dofs)
        self.u_prev = self.U.new_zeros(batch_size, num_dofs)
        self.sigma = self.U.new_full((batch_size, num_dofs), self.cfg.noise_std)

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
        # One draw per step; several MPPI iterations get one fresh block each, drawn here
        # with the rest so that per-episode generators still reproduce per-episode runs.
        iters = self.cfg.iterations
        shape = (B, self.num_samples, self.horizon, D)
        eps = standard_normal(shape if iters == 1 else (B, iters) + shape[1:], generator, x)
        sigma = None
        if self.cfg.noise_adaptation > 0.0:
            sigma = self.sigma
            if sigma.shape != (B, D):  # a state dict from before the buffer existed
                sigma = x.new_full((B, D), self.cfg.noise_std)
            elif sigma.dtype != x.dtype or sigma.device != x.device:
                sigma = sigma.to(x)
            sigma = canonical_strides(sigma)
        if theta is not None:
            theta = canonical_strides(theta.detach().to(x))
        target = target.detach()
        if target.dtype != x.dtype or target.device != x.device:  # .to() costs ~1 µs as a no-op
            target = target.to(x)
        with torch.no_grad():
            out = self._step(self.dynamics, self.cost, canonical_strides(x.detach()),
                             canonical_strides(target), eps, canonical_strides(U),
                             canonical_strides(u_prev), theta, sigma)
        result = ControlResult(
            u=out["u"],
            U=out["U"],
            cost=out["cost"],
            predicted=out["predicted"],
            sample_costs=out["sample_costs"],
            weights=out["weights"],
            ess=out["ess"],
            temperature=out["temperature"],
            extras={"samples": out["samples"], "all_invalid": out["all_invalid"],
                    "noise_std": out["sigma"]},
        )
        buffers = {"U": out["U_next"], "u_prev": out["u"]}
        if sigma is not None:
            buffers["sigma"] = out["sigma"]
        return result, buffers, out["inputs_finite"]

    def extra_repr(self) -> str:
        """Sample count, horizon, sampling, temperature, noise and compile settings."""
        c = self.cfg
        return (
            f"M={c.num_samples}, H={c.horizon}, sampling={c.sampling}, "
            f"temperature={'adaptive' if c.adaptive_temperature else c.temperature}, "
            f"noise_std={c.noise_std}, noise_adaptation={c.noise_adaptation}, "
            f"feedforward={c.feedforward}, iterations={c.iterations}, "
            f"noise_smoothing={c.noise_smoothing}, compile={c.compile}"
        )
