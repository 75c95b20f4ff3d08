"""Batched linear Kalman step with a scalar measurement (docs/method.md §4).

One call runs, for every batch element independently,

* predict (random walk, docs/method.md §4 / paper eq. ``P_{k+1|k} = P_k + Q'``): ``P <- P + Q``;
* measurement ``z = H^T w + v``, ``v ~ N(0, R)`` with a scalar ``z``:
  ``S = H^T P H + R``, ``K = P H / S``, ``w <- w + K (z - H^T w)``;
* Joseph-form covariance ``P <- (I - K H^T) P (I - K H^T)^T + R K K^T``, then symmetrised.

Batch elements whose measurement is unusable (``mask`` False, a non-finite ``z``/``H``/``R``, or
a non-positive innovation variance) keep the predict and skip the measurement update. This is
done without Python branching (the gain is zeroed there), so the step never produces NaN from
bad data and stays ``torch.compile``-friendly.

The function is generic (it imports no model): the RBF identifier uses it with state dimension
N = 10 (``w`` = RBF weights, ``H = u·phi``), the tip-angle estimator (docs/method.md §7) with N = 1.

Key symbols: ``...`` arbitrary batch dims (e.g. ``(B, D)``), ``N`` state dimension.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from ..types import require_tensor

__all__ = ["KalmanDiagnostics", "kalman_update"]


class KalmanDiagnostics(NamedTuple):
    """Per-batch-element diagnostics of :func:`kalman_update`, all of shape ``(...)``.

    Attributes:
        innovation: ``z - H^T w`` with the predicted state (0 where skipped).
        innovation_variance: ``H^T P H + R`` with the predicted covariance (finite everywhere;
            computed from sanitised inputs where skipped).
        gain_norm: Euclidean norm of the Kalman gain (0 where skipped).
        skipped: bool, True where the measurement update was skipped (predict still ran).
    """

    innovation: Tensor
    innovation_variance: Tensor
    gain_norm: Tensor
    skipped: Tensor


def _predict(P: Tensor, Q: Tensor | float | None) -> Tensor:
    """``P + Q`` for ``P (..., N, N)``; a scalar ``Q`` means ``q·I`` (added to the diagonal)."""
    if Q is None:
        return P
    n = P.shape[-1]
    if isinstance(Q, Tensor):
        if Q.dim() != 0 and (Q.dim() < 2 or Q.shape[-2:] != (n, n)):
            raise ValueError(
                f"Q must be a scalar (meaning q*I) or have trailing shape ({n}, {n}), "
                f"got shape {tuple(Q.shape)}"
            )
        # One host read, for a tensor Q only (RBFIdentifier.update passes a float): a NaN or
        # a negative variance would enter every later covariance. A matrix with a
        # non-negative diagonal that is still not PSD is not detected (an eigendecomposition
        # per step).
        diag = Q if Q.dim() == 0 else Q.diagonal(dim1=-2, dim2=-1)
        if not bool(torch.isfinite(Q).all() & (diag >= 0).all()):
            raise ValueError("Q must be finite with a diagonal >= 0 (a covariance)")
    if not isinstance(Q, Tensor) or Q.dim() == 0:
        out = P.clone()
        out.diagonal(dim1=-2, dim2=-1).add_(Q if not isinstance(Q, Tensor) else Q.to(P))
        return out
    return P + Q.to(P)


def kalman_update(
    w: Tensor,
    P: Tensor,
    H: Tensor,
    z: Tensor,
    R: Tensor | float,
    Q: Tensor | float | None = None,
    mask: Tensor | None = None,
    *,
    store_dtype: torch.dtype | None = None,
) -> tuple[Tensor, Tensor, KalmanDiagnostics]:
    """One batched predict + scalar-measurement update (see the module docstring).

    All arithmetic runs in ``P.dtype`` (keep ``P`` in float64 for long runs in float32 models);
    the returned state has ``w.dtype``, the returned covariance ``P.dtype``. An update whose
    new state or covariance would not be finite (in ``store_dtype``, default ``w.dtype``,
    where the caller keeps the state) is skipped like a missing measurement.

    Args:
        w: ``(..., N)`` state mean before the predict.
        P: ``(..., N, N)`` state covariance before the predict (symmetric PSD).
        H: ``(..., N)`` measurement vector (``z = H^T w + v``).
        z: ``(...)`` scalar measurements.
        R: ``(...)`` (or broadcastable, or a float) measurement-noise variance, ``>= 0``
            (0: an exact measurement; only a non-positive innovation variance skips the
            update, docs/method.md §4).
        Q: process noise added in the predict: ``None`` (no predict), a scalar ``q`` meaning
            ``q·I``, or a tensor broadcastable to ``(..., N, N)``.
        mask: ``(...)`` bool, True where the measurement may be used; ``None`` means all.

    Returns:
        ``(w, P, diagnostics)``: the updated ``(..., N)`` mean, ``(..., N, N)`` covariance and
        :class:`KalmanDiagnostics`.

    Raises:
        ValueError: inconsistent shapes (the message names the argument and its shape), a
            float ``Q`` or ``R`` that is negative or not finite, or a tensor ``Q`` with a
            non-finite entry or a negative diagonal entry.
        TypeError: ``w``, ``P``, ``H``, ``z`` or ``mask`` is not a tensor.
    """
    for name, value in (("w", w), ("P", P), ("H", H), ("z", z)):
        require_tensor(name, value)
    if mask is not None:
        require_tensor("mask", mask)
    for name, noise in (("Q", Q), ("R", R)):
        # A float is checked here (no host read), a tensor Q in _predict; a tensor R gates
        # the update per entry below.
        if isinstance(noise, float | int) and not (0.0 <= noise < math.inf):
            raise ValueError(f"{name} must be a finite variance >= 0, got {noise!r}")
    if w.dim() < 1:
        raise ValueError(f"w must have shape (..., N), got {tuple(w.shape)}")
    batch, n = w.shape[:-1], w.shape[-1]
    if P.shape != (*batch, n, n):
        raise ValueError(
            f"P must have shape {(*batch, n, n)} to match w {tuple(w.shape)}, "
            f"got {tuple(P.shape)}"
        )
    if H.shape != w.shape:
        raise ValueError(f"H must have shape {tuple(w.shape)} like w, got {tuple(H.shape)}")
    if z.shape != batch:
        raise ValueError(f"z must have shape {tuple(batch)}, got {tuple(z.shape)}")
    if mask is not None and mask.shape != batch:
        raise ValueError(f"mask must have shape {tuple(batch)}, got {tuple(mask.shape)}")
    dt = P.dtype
    R_t = torch.as_tensor(R, dtype=dt, device=P.device)
    try:
        R_t = R_t.expand(batch)
    except RuntimeError:
        raise ValueError(
            f"R must be a float or broadcastable to {tuple(batch)}, got {tuple(R_t.shape)}"
        ) from None

    # Predict: random-walk state, P <- P + Q (paper eq. P_{k+1|k} = P_k + Q').
    P_pred = _predict(P, Q)  # (..., N, N)

    w_d, H_d, z_d = w.to(dt), H.to(dt), z.to(dt)
    # One finiteness test for z, every entry of H and R (a NaN or inf anywhere propagates).
    # (|t| < inf is isfinite in two kernels: False for NaN and +-inf.)
    valid = ((z_d + H_d.sum(-1) + R_t).abs() < math.inf) & (R_t >= 0)
    if mask is not None:
        valid = valid & mask
    # Sanitise so that skipped elements compute finite numbers that are then discarded.
    H_s = torch.where(valid.unsqueeze(-1), H_d, 0.0)
    z_s = torch.where(valid, z_d, 0.0)
    R_s = torch.where(valid, R_t, 1.0)

    PH = (P_pred @ H_s.unsqueeze(-1)).squeeze(-1)  # (..., N)
    S = (H_s * PH).sum(-1) + R_s  # (...)
    valid = valid & (S > 0)
    S_safe = torch.where(valid, S, 1.0)
    K = torch.where(valid.unsqueeze(-1), PH / S_safe.unsqueeze(-1), 0.0)  # (..., N)
    innovation = torch.where(valid, z_s - (H_s * w_d).sum(-1), 0.0)  # (...)
    w_new = torch.addcmul(w_d, K, innovation.unsqueeze(-1))

    # Joseph form (I - K H^T) P (I - K H^T)^T + R K K^T, evaluated through the rank-1 factors
    # in O(N^2): AP = P - K (P H)^T (P symmetric), then (AP) A^T = AP - (AP H) K^T. First-order
    # errors in K cancel (the Joseph property); with K = 0 it returns P_pred exactly.
    AP = P_pred - K.unsqueeze(-1) * PH.unsqueeze(-2)  # (..., N, N)
    APH = (AP @ H_s.unsqueeze(-1)).squeeze(-1)  # (..., N)
    v = APH - R_s.unsqueeze(-1) * K
    P_new = AP - v.unsqueeze(-1) * K.unsqueeze(-2)
    P_new = 0.5 * (P_new + P_new.transpose(-1, -2))

    # A finite but absurd measurement (a corrupt 3e38 frame) can overflow the new weights or
    # covariance, in this dtype or in the weights' own, and they never recovered: such an
    # update is skipped like a missing one (the predict kept).
    w_out = w_new.to(w.dtype)
    stored = w_new.to(store_dtype) if store_dtype is not None else w_out
    ok = (stored.abs() < math.inf).all(-1) & (P_new.abs() < math.inf).all(-1).all(-1)
    valid = valid & ok
    w_out = torch.where(ok.unsqueeze(-1), w_out, w)
    P_new = torch.where(ok[..., None, None], P_new, P_pred)
    K = torch.where(ok.unsqueeze(-1), K, 0.0)
    innovation = torch.where(ok, innovation, 0.0)

    diag = KalmanDiagnostics(
        innovation=innovation,
        innovation_variance=torch.where(valid, S, S_safe),
        gain_norm=torch.linalg.vector_norm(K, dim=-1),
        skipped=~valid,
    )
    return w_out, P_new, diag
