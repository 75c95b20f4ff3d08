"""Tracking metrics, the noise floor, timing statistics and significance tests
(``docs/method.md`` §2, §8)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .noise import noise_floor
from .types import require_tensor, whole_number

__all__ = [
    "rmse",
    "noise_floor",
    "MeanStd",
    "mean_std",
    "paired_test",
    "PairedTest",
    "timing_summary",
]


def rmse(error: Tensor, dim: int = -2) -> Tensor:
    """Root mean square over ``dim`` ignoring NaN entries.

    Args:
        error: e.g. ``(B, T, D)`` tracking errors [deg].
        dim: the time dimension.

    Returns:
        ``error`` reduced over ``dim`` (e.g. ``(B, D)``); NaN only where every entry is NaN.

    Raises:
        TypeError: ``error`` is not a tensor or ``dim`` not an integer.
        ValueError: ``error`` is 0-d or ``dim`` is not one of its dimensions.
    """
    require_tensor("error", error)
    dim = whole_number("dim", dim)
    # Checked here: torch's IndexError ("Dimension out of range") named neither argument.
    if error.ndim == 0:
        raise ValueError("error must have a time dimension, got a 0-d tensor")
    if not -error.ndim <= dim < error.ndim:
        raise ValueError(f"dim must be in [{-error.ndim}, {error.ndim - 1}] for error of "
                         f"shape {tuple(error.shape)}, got {dim}")
    if not error.is_floating_point():  # an integer square overflowed into a silent NaN
        error = error.double()
    finite = torch.isfinite(error)
    sq = torch.where(finite, error, torch.zeros_like(error)).square()
    count = finite.sum(dim)
    return torch.sqrt(sq.sum(dim) / count.clamp_min(1)).masked_fill(count == 0, float("nan"))


@dataclass(frozen=True)
class MeanStd:
    """Mean and sample standard deviation (ddof = 1; 0 for a single value)."""

    mean: float
    std: float
    n: int
    #: Values left out because they were not finite (a diverged episode's inf RMSE).
    nonfinite: int = 0

    def format(self, digits: int = 3) -> str:
        """``mean ± std`` with ``digits`` decimals (``n/a`` when the mean is not finite)."""
        if not math.isfinite(self.mean):
            return "n/a"
        return f"{self.mean:.{digits}f} ± {self.std:.{digits}f}"


def _floats(name: str, values: object) -> np.ndarray:
    """``values`` as a float64 array, or an error naming ``name``: numpy's own ("could not
    convert string to float", "inhomogeneous shape") named no argument, and None became a
    NaN that was then dropped as missing (``n = 0`` without a word)."""
    if values is None or isinstance(values, (str, bytes)):
        raise TypeError(f"{name} must be a sequence of numbers, got {type(values).__name__}")
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as err:
        first = (str(err).splitlines() or [""])[0]
        raise ValueError(f"{name} must be a sequence of numbers of one shape ({first})") from None


def mean_std(values: Sequence[float] | np.ndarray) -> MeanStd:
    """Mean ± std of finite values (``nonfinite`` counts the others).

    Raises:
        TypeError, ValueError: ``values`` is None, a string, ragged or not numbers.
    """
    arr = _floats("values", values)
    finite = np.isfinite(arr)
    dropped = int(arr.size - finite.sum())
    arr = arr[finite]
    if arr.size == 0:
        return MeanStd(float("nan"), float("nan"), 0, dropped)
    std = float(arr.std(ddof=1)) if arr.size > 1 else 0.0
    return MeanStd(float(arr.mean()), std, int(arr.size), dropped)


@dataclass(frozen=True)
class PairedTest:
    """Paired comparison of two controllers on the same episodes.

    ``t_pvalue``: two-sided paired t-test; ``w_pvalue``: two-sided Wilcoxon signed-rank
    (exact; with 5 pairs its smallest possible value is 0.0625). NaN when undefined.
    """

    n: int
    mean_difference: float
    t_pvalue: float
    w_pvalue: float


def paired_test(a: Sequence[float] | np.ndarray, b: Sequence[float] | np.ndarray) -> PairedTest:
    """Paired tests of ``a`` vs ``b`` (same episodes, same order).

    Raises:
        TypeError, ValueError: ``a`` or ``b`` is None, a string, ragged or not numbers, or
            their shapes differ.
    """
    from scipy import stats

    x = _floats("a", a)
    y = _floats("b", b)
    if x.shape != y.shape:
        raise ValueError(f"paired samples need equal shapes, got {x.shape} and {y.shape}")
    keep = np.isfinite(x) & np.isfinite(y)
    x, y = x[keep], y[keep]
    n = int(x.size)
    if n < 2:
        # One pair has a difference but no test; none has neither.
        diff = float(x[0] - y[0]) if n == 1 else float("nan")
        return PairedTest(n, diff, float("nan"), float("nan"))
    d = x - y
    # Equal up to rounding at the data's own scale (an absolute tolerance called a real
    # difference of 1e-9 in small units "none", and gave p = 1).
    if np.all(np.abs(d) <= 1e-12 * np.maximum(np.abs(x), np.abs(y))):
        return PairedTest(n, 0.0, 1.0, 1.0)
    t_p = float(stats.ttest_rel(x, y).pvalue)
    try:
        w_p = float(stats.wilcoxon(x, y).pvalue)
    except ValueError:
        w_p = float("nan")
    return PairedTest(n, float(d.mean()), t_p, w_p)


def timing_summary(seconds: Sequence[float] | np.ndarray) -> dict[str, float]:
    """Median, mean, std and 95th percentile of per-step times, in milliseconds.

    Raises:
        TypeError, ValueError: ``seconds`` is None, a string, ragged or not numbers.
    """
    arr = _floats("seconds", seconds) * 1e3
    arr = arr[np.isfinite(arr)]
    if arr.size == 0:
        nan = float("nan")
        return {"median_ms": nan, "mean_ms": nan, "std_ms": nan, "p95_ms": nan}
    return {
        "median_ms": float(np.median(arr)),
        "mean_ms": float(arr.mean()),
        "std_ms": float(arr.std(ddof=1)) if arr.size > 1 else 0.0,
        "p95_ms": float(np.percentile(arr, 95)),
    }
