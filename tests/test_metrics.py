"""Metrics against closed forms and scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats

from i2ris_torch.metrics import mean_std, noise_floor, paired_test, rmse, timing_summary


def test_rmse_closed_form_and_nan():
    e = torch.tensor([[[3.0, 1.0], [4.0, float("nan")]]], dtype=torch.float64)  # (1, 2, 2)
    out = rmse(e)
    assert out[0, 0] == pytest.approx(math.sqrt(12.5))
    assert out[0, 1] == pytest.approx(1.0)
    assert torch.isnan(rmse(torch.full((1, 3, 1), float("nan"))))[0, 0]


def test_noise_floor():
    q = torch.tensor([[[1.0], [3.0]]], dtype=torch.float64)
    assert noise_floor(q)[0, 0] == pytest.approx(math.sqrt(2.0))


def test_mean_std_and_paired_test_match_scipy():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=8), rng.normal(size=8) + 0.5
    ms = mean_std(a)
    assert ms.mean == pytest.approx(a.mean()) and ms.std == pytest.approx(a.std(ddof=1))
    t = paired_test(a, b)
    assert t.t_pvalue == pytest.approx(stats.ttest_rel(a, b).pvalue)
    assert t.w_pvalue == pytest.approx(stats.wilcoxon(a, b).pvalue)
    assert t.mean_difference == pytest.approx((a - b).mean())
    assert paired_test(a, a).t_pvalue == 1.0
    one = paired_test([1.0], [2.5])
    assert math.isnan(one.t_pvalue) and math.isnan(one.w_pvalue) and one.mean_difference == -1.5
    assert math.isnan(paired_test([float("nan")], [1.0]).mean_difference)
    with pytest.raises(ValueError, match="equal shapes"):
        paired_test([1.0, 2.0], [1.0])


def test_timing_summary():
    s = timing_summary([0.001, 0.002, 0.003])
    assert s["median_ms"] == pytest.approx(2.0) and s["mean_ms"] == pytest.approx(2.0)


BAD_METRIC_CALLS = [
    # (id, call, exception, message start)
    ("rmse dim out of range", lambda: rmse(torch.zeros(3, 2), dim=5), ValueError,
     r"dim must be in \[-2, 1\] for error of shape \(3, 2\), got 5"),
    ("rmse dim str", lambda: rmse(torch.zeros(3, 2), dim="a"), TypeError,
     "dim must be an integer"),
    ("rmse 0-d", lambda: rmse(torch.tensor(1.0)), ValueError,
     "error must have a time dimension"),
    ("mean_std str entry", lambda: mean_std(["a"]), ValueError,
     "values must be a sequence of numbers"),
    ("mean_std ragged", lambda: mean_std([[1.0], [2.0, 3.0]]), ValueError,
     "values must be a sequence of numbers of one shape"),
    ("mean_std None", lambda: mean_std(None), TypeError, "values must be a sequence of numbers"),
    ("timing str entry", lambda: timing_summary(["a"]), ValueError,
     "seconds must be a sequence of numbers"),
    ("timing None", lambda: timing_summary(None), TypeError,
     "seconds must be a sequence of numbers"),
    ("paired str entries", lambda: paired_test(["a", "b"], [1, 2]), ValueError,
     "a must be a sequence of numbers"),
    ("paired ragged", lambda: paired_test([1, 2], [[1], [2, 3]]), ValueError,
     "b must be a sequence of numbers of one shape"),
    ("paired None", lambda: paired_test([1, 2], None), TypeError,
     "b must be a sequence of numbers"),
]


@pytest.mark.parametrize("call,exc,msg", [c[1:] for c in BAD_METRIC_CALLS],
                         ids=[c[0] for c in BAD_METRIC_CALLS])
def test_bad_metric_arguments_are_named(call, exc, msg):
    with pytest.raises(exc, match=f"^{msg}"):
        call()


def test_metric_inputs_that_stay_valid():
    # Negative dims, numpy integers, empty sequences and NaN entries keep their results.
    e = torch.tensor([[3.0, 4.0]])
    assert rmse(e, dim=np.int64(-1))[0] == pytest.approx(math.sqrt(12.5))
    assert mean_std([]).n == 0 and mean_std([math.nan, 1.0]).n == 1
    assert math.isnan(timing_summary(())["median_ms"])


def test_timing_summary_matches_numpy():
    """p95 is the 95th percentile and std the sample std (ddof 1), in ms."""
    rng = np.random.default_rng(3)
    t = rng.exponential(1e-3, size=41)
    s = timing_summary(t)
    ms = t * 1e3
    assert s["median_ms"] == pytest.approx(np.median(ms), rel=1e-12)
    assert s["mean_ms"] == pytest.approx(ms.mean(), rel=1e-12)
    assert s["std_ms"] == pytest.approx(ms.std(ddof=1), rel=1e-12)
    assert s["p95_ms"] == pytest.approx(np.percentile(ms, 95), rel=1e-12)
    assert timing_summary([0.004])["std_ms"] == 0.0


def test_paired_test_drops_pairs_with_a_missing_value():
    """A NaN on either side drops that pair (the same episodes, docs/method.md §8): the test
    equals scipy's on the complete pairs."""
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=9), rng.normal(size=9) + 0.4
    a[2], b[6] = float("nan"), float("nan")
    keep = np.isfinite(a) & np.isfinite(b)
    t = paired_test(a, b)
    assert t.n == 7
    assert t.mean_difference == pytest.approx((a[keep] - b[keep]).mean())
    assert t.t_pvalue == pytest.approx(stats.ttest_rel(a[keep], b[keep]).pvalue)
    assert t.w_pvalue == pytest.approx(stats.wilcoxon(a[keep], b[keep]).pvalue)


def test_degenerate_inputs_give_numbers_or_name_the_problem():
    """An integer error's square overflowed into NaN; a real difference of 1e-9 in small
    units was called none (p = 1); a NaN variance gave a NaN floor without a word."""
    assert rmse(torch.full((1, 4, 1), 50000, dtype=torch.int32)).item() == 50000.0
    small = paired_test(np.arange(1, 6) * 1e-9, np.zeros(5))
    large = paired_test(np.arange(1, 6) * 1.0, np.zeros(5))
    assert small.mean_difference == pytest.approx(3e-9, rel=1e-9)
    assert small.t_pvalue == pytest.approx(large.t_pvalue, rel=1e-9)
    assert paired_test([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]).t_pvalue == 1.0  # equal: no test
    with pytest.raises(ValueError, match="noise_variance must be >= 0 .*got NaN"):
        noise_floor(torch.tensor([[[float("nan")], [1.0]]]))
