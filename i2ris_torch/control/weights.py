"""MPPI's sample weights (``docs/method.md`` §5): per-DoF softmin on ``J - min J`` and the
adaptive temperature that holds a target effective sample size.

Key symbols: ``B`` episodes, ``M`` samples, ``D`` DoFs.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["softmin_weights", "adaptive_temperature"]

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
    delta, _, valid = _cost_spread(costs)
    # Finite spreads only: two finite costs further apart than the dtype's range give an
    # inf J - min J (no weight, as a non-finite cost), which as the spread made every
    # weight NaN (inf / inf) and the control NaN.
    finite = torch.isfinite(delta)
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
