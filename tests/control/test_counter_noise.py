"""Tests of the counter-based noise (``control/counter_noise.py``, docs/method.md §5).

The integer hash against an independent pure-Python ``uint32`` implementation, the normals'
distribution against scipy's (moments, Kolmogorov-Smirnov distance), independence between
neighbours, the cosine and sine halves and keys, eager against compiled, the
generators' contract (one per batch or one per episode), the one structure of the keying, and
the errors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from i2ris_torch.config import ConfigError, MPPIConfig
from i2ris_torch.control.counter_noise import (
    MAX_COUNT,
    counter_normal,
    draw_keys,
    hash_words,
)
from i2ris_torch.control.mppi import MPPI
from tests.helpers import LinearModel

CPU = torch.device("cpu")


def _mix_reference(x: int) -> int:
    """The mixer on a Python int, with uint32 wrap-around written out (independent of the
    int64 formulation in the library)."""
    x ^= x >> 16
    x = (x * 0x21F0AAAD) % 2**32
    x ^= x >> 15
    x = (x * 0x735A2D97) % 2**32
    return x ^ (x >> 15)


def _keys(*pairs: tuple[int, int]) -> torch.Tensor:
    return torch.tensor(pairs, dtype=torch.int64)


def test_hash_matches_a_pure_python_uint32_reference():
    keys = _keys((0, 0), (2**32 - 1, 12345), (0xDEADBEEF, 0x01234567))
    got = hash_words(keys, 300)
    for b, (k0, k1) in enumerate(keys.tolist()):
        want = [_mix_reference(_mix_reference(c ^ k0) ^ k1) for c in range(300)]
        assert got[b].tolist() == want
    assert got.dtype == torch.int64 and got.min() >= 0 and got.max() < 2**32


def test_words_of_one_call_never_repeat_and_every_bit_is_fair():
    words = hash_words(_keys((7, 99)), 1 << 16)[0]
    assert words.unique().numel() == words.numel()  # a bijection of the index
    bits = ((words[:, None] >> torch.arange(32)) & 1).double().mean(0)
    # 65,536 fair bits: standard error 0.002; 5 of them.
    assert (bits - 0.5).abs().max() < 0.01, bits


def _ks_distance(z: np.ndarray) -> float:
    from scipy import stats

    return float(stats.kstest(z, "norm").statistic)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_normals_have_the_standard_normal_distribution(dtype):
    n = 1 << 20
    z = counter_normal(_keys((1, 2)), (n,), dtype)[0].double().numpy()
    se = 1.0 / math.sqrt(n)
    assert abs(z.mean()) < 5 * se
    assert abs(z.var() - 1.0) < 5 * math.sqrt(2.0) * se
    assert abs(np.mean(z**3)) < 5 * math.sqrt(15.0) * se  # skewness, E z^6 = 15
    assert abs(np.mean(z**4) - 3.0) < 5 * math.sqrt(96.0) * se  # E z^8 - 9 = 96
    # Kolmogorov-Smirnov: 1.63 / sqrt(n) is the 1% critical value.
    assert _ks_distance(z) < 1.63 * se
    tail = 5.77 if dtype == torch.float32 else 8.58
    assert np.abs(z).max() <= tail


def test_neighbours_halves_and_other_keys_are_uncorrelated():
    n = 1 << 18
    limit = 5.0 / math.sqrt(n)  # 5 standard errors of a correlation of n pairs
    # Two steps' keys as the step draws them, and a key with the same k0 and k1 one bit off
    # (a change in k0 alone only permutes the words: see the module docstring).
    drawn = draw_keys(torch.Generator().manual_seed(21), 2, CPU)
    keys = torch.cat([drawn, drawn[:1] ^ torch.tensor([[0, 1]])])
    z = counter_normal(keys, (n,), torch.float32).double()
    a = z[0]
    for lag in (1, 2, 40):
        assert abs(torch.corrcoef(torch.stack([a[:-lag], a[lag:]]))[0, 1]) < limit, lag
    half = n // 2  # the cosines and the sines of the same pairs
    assert abs(torch.corrcoef(torch.stack([a[:half], a[half:]]))[0, 1]) < limit
    assert abs(torch.corrcoef(torch.stack([a[:half].square(), a[half:].square()]))[0, 1]) \
        < limit
    for other in (z[1], z[2]):
        assert abs(torch.corrcoef(torch.stack([a, other]))[0, 1]) < limit
        assert abs(torch.corrcoef(torch.stack([a.square(), other.square()]))[0, 1]) < limit


def test_a_key_differing_in_k0_alone_permutes_the_words():
    """The XOR keying's one structure, documented: ``k0 ^ d`` with the same ``k1`` gives the
    words of ``k0`` at indices ``c ^ d``. Keys are drawn at random, so two keys share ``k1``
    with probability 2^-32 and then overlap only for ``d`` below the count."""
    a, b = hash_words(_keys((5, 6), (5 ^ 3, 6)), 64)
    assert torch.equal(b, a[torch.arange(64) ^ 3])


def test_float64_uses_more_than_float32_resolution():
    keys = _keys((3, 4))
    z64 = counter_normal(keys, (4096,), torch.float64)
    z32 = counter_normal(keys, (4096,), torch.float32)
    # Different bits per uniform (53 against 24), so not the float32 numbers widened.
    assert not torch.allclose(z64, z32.double(), atol=1e-3)
    assert torch.isfinite(z64).all() and z64.dtype == torch.float64


@pytest.mark.parametrize("shape", [(5,), (3, 7, 2), (1,)])
def test_shapes_odd_counts_and_other_dtypes(shape):
    keys = _keys((1, 1), (2, 2))
    z = counter_normal(keys, shape, torch.float32)
    assert z.shape == (2, *shape) and torch.isfinite(z).all()
    half = counter_normal(keys, shape, torch.float16)
    assert half.dtype == torch.float16
    torch.testing.assert_close(half.float(), z, atol=2e-3, rtol=1e-3)
    # The count is the episode's block: a prefix shape draws a prefix of the same numbers
    # only in the cosine half, so shapes are not nested; but one key gives one block.
    torch.testing.assert_close(counter_normal(keys[1:], shape, torch.float32), z[1:])


def test_compiled_equals_eager():
    keys = draw_keys(torch.Generator().manual_seed(3), 3, CPU)

    def both(k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return hash_words(k, 999), counter_normal(k, (37, 20, 2), torch.float32)

    words, z = both(keys)
    cwords, cz = torch.compile(both, fullgraph=True)(keys)
    assert torch.equal(words, cwords)
    torch.testing.assert_close(cz, z, rtol=1e-5, atol=1e-5)


def test_keys_from_one_or_per_episode_generators():
    keys = draw_keys(torch.Generator().manual_seed(8), 4, CPU)
    assert keys.shape == (4, 2) and keys.dtype == torch.int64
    assert keys.min() >= 0 and keys.max() < 2**32
    assert torch.equal(keys, draw_keys(torch.Generator().manual_seed(8), 4, CPU))
    gens = [torch.Generator().manual_seed(10 + b) for b in range(3)]
    per = draw_keys(gens, 3, CPU)
    for b in range(3):
        assert torch.equal(per[b], draw_keys(torch.Generator().manual_seed(10 + b), 1, CPU)[0])
    assert draw_keys(None, 2, CPU).shape == (2, 2)
    with pytest.raises(ValueError, match="B=3 generators"):
        draw_keys(gens[:2], 3, CPU)


def test_bad_keys_dtype_and_count_are_refused():
    with pytest.raises(ValueError, match="keys must be"):
        counter_normal(torch.zeros(2, 3, dtype=torch.int64), (4,), torch.float32)
    with pytest.raises(ValueError, match="keys must be"):
        counter_normal(torch.zeros(2, 2), (4,), torch.float32)
    with pytest.raises(ValueError, match="floating dtype"):
        counter_normal(_keys((1, 1)), (4,), torch.int32)
    with pytest.raises(ValueError, match="fewer than 2"):
        counter_normal(_keys((1, 1)), (MAX_COUNT,), torch.float32)


def test_mppi_noise_sources_sample_alike_and_the_setting_is_checked():
    """Both sources give the MPPI step standard normal noise: the samples' spread around
    the nominal is ``noise_std`` either way (Gaussian sampling, no limits reached)."""
    stds = {}
    for source in ("counter", "torch"):
        cfg = MPPIConfig(num_samples=4096, horizon=5, noise_std=0.01, sampling="gaussian",
                         compile=False, noise_source=source)
        ctrl = MPPI(LinearModel(gain=(1.0, 1.0)), cfg)
        res = ctrl(torch.zeros(2, 2), torch.zeros(2, 2),
                   generator=torch.Generator().manual_seed(0))
        stds[source] = res.extras["samples"].std().item()
    for source, std in stds.items():
        assert abs(std / 0.01 - 1.0) < 0.02, (source, std)
    with pytest.raises(ConfigError, match="noise_source"):
        MPPIConfig(noise_source="philox")
