"""Batched MPPI policy (``docs/method.md`` §5, paper Algorithm 1 made standard).

Key symbols: ``B`` episodes, ``M`` samples, ``H`` horizon, ``D`` DoFs.

One control step, for every episode and DoF at once (no Python loop over samples/episodes):

1. ``eps ~ N(0, I)`` of shape ``(B, M, H, D)`` from the passed generator: by default
   (``MPPIConfig.noise_source: counter``) the generator draws a key per episode and the step
   computes the noise from it inside its graph (:mod:`.counter_noise`: a keyed integer hash
   and Box-Muller, vectorised in the step's compiled code); with ``torch`` it is drawn by
   ``torch.randn`` in one call outside any compiled graph (generators do not compile; the
   compiled and the eager step then consume the same numbers);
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

Adaptive search (``MPPIConfig``; all off by default, which is the step above bit for bit).
A fixed sigma tuned on slow references starves fast ones (``docs/method.md`` §11 item 13),
so the step can adapt where and how widely it samples:

- ``feedforward``: before sampling, invert the model along the previewed targets
  (:func:`feedforward_controls`, per-step scalar Newton with a finite-difference slope) and
  sample around that sequence (``nominal``, optionally blended with the warm start), around
  it with half of the samples (``mixture``), or add it as one sample (``sample``);
- ``noise_adaptation``: a per-(episode, DoF) sigma buffer, the smoothed weighted std of the
  samples (CEM / covariance-adapting MPPI), clipped to ``[noise_std_min, noise_std_max]``;
- ``iterations``: several sample-and-reweight rounds per step, each around the previous
  weighted mean, with fresh noise drawn outside the graph as ``(B, I, M, H, D)``;
- ``noise_smoothing``: AR(1) noise along the horizon (:func:`ar1_noise`).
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
    running_sum,
    shift_warm_start,
    standard_normal,
)
from .compiled import CompiledFunction, canonical_strides
from .cost import QuadraticCost
from .counter_noise import counter_normal, draw_keys
from .search import adapt_sigma, ar1_noise, feedforward_controls
from .weights import adaptive_temperature, softmin_weights

__all__ = [
    "MPPI",
    "MEMORY_PLANNING_MAX",
    "SAMPLES_INNERMOST_MIN",
    "mppi_step",
    "samples_innermost_layout",
    "uses_memory_planning",
    "uses_samples_innermost",
    "softmin_weights",
    "adaptive_temperature",
    "ar1_noise",
    "feedforward_controls",
]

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
    feedforward_blend: float = 1.0,
    mppi_iterations: int = 1,
    noise_smoothing: float = 0.0,
    samples_innermost: bool = False,
    costs_innermost: bool = True,
    noise_samples: int = 0,
) -> dict[str, Tensor]:
    """One MPPI step as a pure function of tensors (what ``torch.compile`` compiles).

    Args:
        dynamics: ``dynamics(x, u) -> x_next`` for ``(B, M, D)`` inputs.
        cost: ``cost(states, controls, targets) -> (B, M, D)`` or ``(B, M)``.
        x: ``(B, D)`` current state.
        targets: ``(B, H, D)`` desired ``x_1 .. x_H``, or ``(B, D)`` held over the horizon.
        eps: ``(B, M, H, D)`` standard normal noise; ``(B, I, M, H, D)`` with
            ``mppi_iterations = I > 1`` (fresh noise for every iteration). With
            ``noise_samples = M > 0`` instead the ``(B, 2)`` int64 keys of
            :func:`~.counter_noise.draw_keys`, from which the step computes that noise itself
            (:func:`~.counter_noise.counter_normal`, ``MPPIConfig.noise_source: counter``).
        U: ``(B, H, D)`` warm-started nominal sequence.
        u_prev: ``(B, D)`` previously applied control.
        theta: ``(B, D)`` motor angles or ``None``.
        sigma: ``(B, D)`` per-(episode, DoF) sampling std; used (and required) only with
            ``noise_adaptation > 0``, else ``noise_std`` is used.
        limits: actuator limits.
        sampling, noise_std, include_nominal, temperature, adaptive, target_ess_fraction,
        noise_adaptation, noise_adaptation_center, noise_std_min, noise_std_max, feedforward,
        feedforward_iterations, feedforward_blend, noise_smoothing: see
        :class:`~i2ris_torch.config.MPPIConfig`.
        iterations: bisection steps of the adaptive temperature
            (``MPPIConfig.temperature_iterations``).
        mppi_iterations: MPPI iterations per step (``MPPIConfig.iterations``).
        samples_innermost: store the projected samples with ``M`` contiguous in memory
            before the rollout (``MPPIConfig.samples_innermost``, resolved).
        costs_innermost: with ``samples_innermost``, keep ``M`` contiguous after the rollout
            too: the states are stacked as ``(B, H, D, M)`` memory and the sample costs
            stored as ``(B, D, M)``, so that the cost's sum over ``H``, the softmin over
            ``M`` and the weighted mean vectorise along the samples instead of along
            ``D = 2`` (docs/method.md §5; ``False``: the layout before, for A/B runs of
            ``eval/bench_mppi.py --layout-ab``). The same values; sums over ``M`` may round
            differently.
        noise_samples: ``0``: ``eps`` is the noise; ``M > 0``: ``eps`` holds the keys of
            the noise of ``M`` samples.

    Returns:
        dict with ``u (B, D)`` (contiguous copy of ``U[:, 0]``), ``U (B, H, D)`` (new
        sequence), ``U_next (B, H, D)`` (shifted warm start), ``predicted (B, H, D)``,
        ``cost (B, D)``, ``samples (B, M, H, D)``, ``sample_costs / weights (B, M, D)``,
        ``ess / temperature (B, D)``, ``all_invalid (B, D)``, ``sigma (B, D)`` (the
        sampling std for the next step; ``noise_std`` everywhere without adaptation) and
        ``inputs_finite (2,)`` (:func:`~.base.finite_flags` of ``x`` and ``targets``, and
        ``(3,)`` with ``theta``'s flag, finite and in the motor range, when it is given; read
        back once by the caller);
        samples, costs, weights, ESS and temperature are those of the last iteration. With
        ``samples_innermost`` (and ``costs_innermost``), samples, sample costs and weights
        are permuted views of ``M``-contiguous memory.
    """
    inputs_finite = finite_flags(x, targets, theta, limits)
    if noise_samples:
        # In the graph: the hash and Box-Muller run vectorised in the step's own compiled
        # code, with no separate draw call (docs/method.md §5).
        per_episode = (noise_samples,) + U.shape[1:]
        eps = counter_normal(eps, per_episode if mppi_iterations == 1 else
                             (mppi_iterations,) + per_episode, x.dtype)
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
    centre = U
    if ff is not None and feedforward == "nominal":
        # Blend < 1 keeps part of the warm start, which low-passes the feed-forward's
        # deadbeat response to the estimate's noise (docs/method.md §11, raw feedback).
        centre = ff if feedforward_blend == 1.0 else U + feedforward_blend * (ff - U)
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
            samples = u_prev[:, None, None, :] + running_sum(scaled, 2)
        else:
            # Later iterations refine the previous iteration's mean: Gaussian around it.
            samples = centre[:, None] + scaled
        if ff is not None and feedforward == "mixture" and j == 0:
            # The second half of the samples explores around the feed-forward sequence: the
            # softmin then picks whichever cloud, warm start or inverse, tracks better.
            half = samples.shape[1] // 2
            samples = torch.cat([samples[:, :half], ff[:, None] + scaled[:, half:]], dim=1)
        if include_nominal:
            samples = torch.cat([centre[:, None], samples[:, 1:]], dim=1)
        if ff is not None and feedforward == "sample":
            samples = torch.cat([samples[:, :-1], ff[:, None]], dim=1)
        samples = project_controls(samples, limits, theta)  # (B, M, H, D), feasible
        if samples_innermost:
            # Same values, memory (B, H, D, M): the rollout's u_k is (B, M, D) with M
            # contiguous, which an elementwise model vectorises along (docs/method.md §5).
            samples = samples_innermost_layout(samples)

        innermost = samples_innermost and costs_innermost
        states = rollout(dynamics, x, samples, samples_innermost=innermost)  # (B, M, H, D)
        # A cost of another float dtype (float64 weights) would promote the weights and
        # the mean U, and the next rollout would then fail on the model's dtype.
        sample_costs = per_dof_cost(cost(states, samples, targets[:, None]),
                                    states.shape[:2] + states.shape[3:]).to(x.dtype)
        if innermost:
            # (B, M, D) values in (B, D, M) memory: the softmin's reductions over M and the
            # weights then run along contiguous samples (docs/method.md §5).
            sample_costs = sample_costs.transpose(1, 2).contiguous().transpose(1, 2)

        if adaptive:
            weights, ess, temp, valid = adaptive_temperature(
                sample_costs, target_ess_fraction, iterations
            )
        else:
            weights, ess, valid = softmin_weights(sample_costs, temperature)
            temp = torch.full_like(ess, temperature)

        U_new = (weights.unsqueeze(2) * samples).sum(dim=1)  # (B, H, D)
        # All samples of a (B, D) column non-finite: keep the centre for that DoF; in the
        # first iteration the warm start, also where the feed-forward sequence was the
        # centre (the model was not finite around it).
        U_new = torch.where(valid.unsqueeze(1), U_new, U if j == 0 else centre)
        # Limits are convex so the mean is feasible in exact arithmetic; re-project for
        # rounding.
        U_new = project_controls(U_new, limits, theta)
        if adapt:
            assert sig is not None
            sig = adapt_sigma(sig, samples, weights, U_new if noise_adaptation_center ==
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
    )[:, 0].to(x.dtype)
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


#: Fewest samples for which ``samples_innermost: auto`` lays the samples out with ``M``
#: contiguous: at M = 20 the transpose cost 5 µs more than it saved (docs/method.md §5).
SAMPLES_INNERMOST_MIN = 64


#: Most ``num_samples · horizon`` for which the compiled step first tries pooled buffers
#: (inductor's ``memory_planning``, docs/method.md §5): below it ``malloc`` was a large share
#: of a step; at (1, 4096, 20) the pool is megabytes and the step was no faster.
MEMORY_PLANNING_MAX = 4096


def uses_memory_planning(cfg: MPPIConfig) -> bool:
    """Whether the compiled step of an MPPI with ``cfg`` first tries pooled buffers:
    ``num_samples · horizon <= MEMORY_PLANNING_MAX``."""
    return cfg.num_samples * cfg.horizon <= MEMORY_PLANNING_MAX


def samples_innermost_layout(samples: Tensor) -> Tensor:
    """``samples (B, M, H, D)`` with the same values, stored as ``(B, H, D, M)`` in memory
    (a permuted view of a contiguous copy)."""
    return samples.permute(0, 2, 3, 1).contiguous().permute(0, 3, 1, 2)


def uses_samples_innermost(cfg: MPPIConfig, dynamics: nn.Module,
                           threads: int | None = None) -> bool:
    """Whether an MPPI with ``cfg`` on ``dynamics`` stores its samples with ``M`` contiguous
    when torch runs on ``threads`` threads (default: ``torch.get_num_threads()``):
    ``cfg.samples_innermost`` resolved. ``auto``: the module's ``samples_innermost``
    attribute, ``M >= SAMPLES_INNERMOST_MIN`` and one thread (with two threads the layout's
    kernels ran 2.3-2.9x slower at B = 1, docs/method.md §5)."""
    if cfg.samples_innermost != "auto":
        return cfg.samples_innermost == "always"
    n = torch.get_num_threads() if threads is None else threads
    return (bool(getattr(dynamics, "samples_innermost", False))
            and cfg.num_samples >= SAMPLES_INNERMOST_MIN and n == 1)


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
    (the projected sample sequences; with the samples-innermost layout,
    ``MPPIConfig.samples_innermost``, a permuted view of ``(B, H, D, M)`` memory, and then
    ``sample_costs`` and ``weights`` are views of ``(B, D, M)`` memory),
    ``all_invalid (B, D)`` (True where every sample cost was non-finite: the previous
    nominal is kept there, its weights and ESS are 0) and
    ``noise_std (B, D)`` (the sampling std of the next step). With ``cfg.iterations > 1``
    samples, costs, weights, ESS and temperature are the last iteration's.
    The finiteness of ``x`` and ``target`` is checked inside the step and read back once
    (:class:`~.base.ControllerBase`); nothing is updated when it fails. ``generator``: one
    generator or ``B`` of them (:func:`~.base.standard_normal`). With ``cfg.compile`` the
    step is compiled lazily per input shape, dtype and device (:mod:`.compiled`).
    """

    u_prev: Tensor
    sigma: Tensor
    _finite_in_step = True
    _EPISODE_BUFFERS = ("U", "u_prev", "sigma")

    def __init__(
        self,
        dynamics: nn.Module,
        cfg: MPPIConfig | None = None,
        cost: nn.Module | None = None,
        *,
        limits: ControlLimits | None = None,
    ) -> None:
        cfg = MPPIConfig() if cfg is None else cfg
        if not isinstance(cfg, MPPIConfig):
            raise ValueError(f"cfg must be an MPPIConfig, got {type(cfg).__name__}")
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
            feedforward_blend=cfg.feedforward_blend,
            mppi_iterations=cfg.iterations,
            noise_smoothing=cfg.noise_smoothing,
            noise_samples=cfg.num_samples if cfg.noise_source == "counter" else 0,
        )
        layout = uses_samples_innermost(cfg, dynamics, threads=1)
        self._step = CompiledFunction(mppi_step, "MPPI",
                                      settings={**settings, "samples_innermost": layout},
                                      mode=cfg.compile_mode, fast_tanh=cfg.fast_tanh,
                                      inline_matvec=cfg.inline_matvec,
                                      memory_planning=uses_memory_planning(cfg),
                                      # the same small steps: stack first, else the pool
                                      stack_buffers=uses_memory_planning(cfg),
                                      # row-major: the D DoFs innermost, scalar tails
                                      # (docs/method.md §5, tail vectorisation)
                                      tail_vectorisation=layout,
                                      enabled=cfg.compile)
        # `auto` on several threads keeps the row-major step (docs/method.md §5): chosen per
        # call, since the thread count can change after construction.
        self._step_threads = self._step
        if layout and cfg.samples_innermost == "auto":
            self._step_threads = CompiledFunction(
                mppi_step, "MPPI", settings={**settings, "samples_innermost": False},
                mode=cfg.compile_mode, tail_vectorisation=False, share_with=self._step)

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
        u_prev: Tensor = self._buffers["u_prev"]  # type: ignore[assignment]  # as in _nominal
        if u_prev.dtype != x.dtype or u_prev.device != x.device:
            u_prev = u_prev.to(x)
        # One draw per step; several MPPI iterations get one fresh block each, drawn here
        # with the rest so that per-episode generators still reproduce per-episode runs.
        iters = self.cfg.iterations
        shape = (B, self.num_samples, self.horizon, D)
        if self.cfg.noise_source == "counter":
            eps = draw_keys(generator, B, x.device)  # the step computes the noise from these
        else:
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
        # .detach() and a no-op .to() cost ~1 µs each, which M = 20 notices: only when needed
        # (a graph is specialised on requires_grad, so inputs must not carry it).
        if target.requires_grad:
            target = target.detach()
        if target.dtype != x.dtype or target.device != x.device:
            target = target.to(x)
        if x.requires_grad:
            x = x.detach()
        # Grad mode off for the step (its graph is traced without autograd). A bare toggle,
        # not `with torch.no_grad()`, whose context manager cost ~7 µs per step (measured at
        # M = 20); nothing to do under an outer no_grad / inference mode.
        grad = torch.is_grad_enabled()
        if grad:
            torch._C._set_grad_enabled(False)
        try:
            step = self._step
            if step is not self._step_threads and torch.get_num_threads() != 1:
                step = self._step_threads
            out = step(self.dynamics, self.cost, canonical_strides(x),
                       canonical_strides(target), eps, canonical_strides(U),
                       canonical_strides(u_prev), theta, sigma)
        finally:
            if grad:
                torch._C._set_grad_enabled(True)
        result = ControlResult._from_fields({
            "u": out["u"], "U": out["U"], "cost": out["cost"], "predicted": out["predicted"],
            "sample_costs": out["sample_costs"], "weights": out["weights"], "ess": out["ess"],
            "temperature": out["temperature"], "iterations": None, "grad_norm": None,
            "extras": {"samples": out["samples"], "all_invalid": out["all_invalid"],
                       "noise_std": out["sigma"]},
        })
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
