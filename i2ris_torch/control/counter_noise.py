"""Counter-based ``N(0, 1)`` noise for the MPPI step (``docs/method.md`` §5, noise draw).

``torch.randn`` on CPU draws every number from one Mersenne Twister, one after the other; at
``(B, M, H) = (1, 4096, 20)`` with a small model that serial draw was a sixth of the whole
step. Here the ``torch.Generator`` draws only a key of two 32-bit words per episode and step
(:func:`draw_keys`); the noise is a pure function of the key and of each number's index
(:func:`counter_normal`): a keyed integer hash of the index, turned into normals by
Box-Muller. Being a pure function of tensors it compiles into the step's graph (vectorised,
in the step's own compiled code, on any device), the eager step computes the same integers, and an
episode's noise depends only on its own key, so ``B`` per-episode generators still
reproduce ``B`` single runs.

The hash is two rounds of a 32-bit xorshift-multiply mixer, ``x ^= x >> 16; x *= a;
x ^= x >> 15; x *= b; x ^= x >> 15`` with ``a = 0x21F0AAAD``, ``b = 0x735A2D97`` (a
constant pair of C. Wellons' *hash prospector* search, both below ``2^31``), keyed as
``h = mix(mix(c ^ k0) ^ k1)`` for the index ``c`` and the key ``(k0, k1)``. Every value is
held in ``int64`` below ``2^32`` and every product is below ``2^63``: no signed overflow on
any backend, so the integers are the same eagerly, in inductor's C++ and in Triton. Within
one call ``c -> h`` is a bijection (the numbers of one step never repeat a 32-bit word);
across keys the words are uncorrelated (tested: moments, the Kolmogorov-Smirnov distance,
correlations between neighbours, pairs and keys in ``tests/control/test_counter_noise.py``).
The keying has one structure: key ``(k0 ^ d, k1)`` gives at index ``c`` the word that key
``(k0, k1)`` gives at ``c ^ d``, so two such steps share every word whose index ``c ^ d``
falls inside the count (all of them, permuted, for a power-of-two count and ``d`` below it).
This is not a block cipher. Keys are drawn at random from the generator, so two of them share
``k1`` with probability 2^-32, and then they also share words only for ``d`` below the count,
probability about count / 2^32.

Eagerly (``compile=False``, or a step that fell back to eager) the hash is some thirty
separate ``int64`` kernels: at ``(1, 4096, 20, 2)`` 1.6-2.5 ms against 0.42 ms for
``torch.randn`` (70 against 3.6 µs at ``(1, 20, 20, 2)``), so an eager step is faster with
``MPPIConfig.noise_source: torch``.

Box-Muller: float32 takes 24 bits of each of two words, ``u1 in (0, 1]``, ``u2 in [0, 1)``,
``z = sqrt(-2 log u1) (cos, sin)(2 pi u2)``, so ``|z| <= sqrt(48 log 2) = 5.77`` (as aten's own
float32 normal); float64 takes 53 bits from two words each (``|z| <= 8.57``); other floating
dtypes are drawn in float32 and rounded. The cosines fill the first half of an episode's
block of numbers and the sines the second: the two are independent normals.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .base import GeneratorLike, draw_per_episode, standard_normal

__all__ = ["counter_normal", "draw_keys", "hash_words", "mppi_noise", "MAX_COUNT"]

_MASK32 = 0xFFFFFFFF
_MIX_A = 0x21F0AAAD
_MIX_B = 0x735A2D97

#: Numbers per episode and call must stay below this: the index ``c`` is one 32-bit word
#: (float64 hashes two words per number).
MAX_COUNT = 1 << 31


def _mix_(x: Tensor) -> Tensor:
    """One round of the 32-bit mixer on ``int64`` values in ``[0, 2^32)`` (products < 2^63),
    in place on ``x``, a fresh tensor of the caller's. In place, the eager noise reuses its
    buffers (1.5x faster at ``(1, 4096, 20, 2)``, 2.5 against 3.9 ms, interleaved); a
    compiled graph generates the same kernels either way."""
    x ^= x >> 16
    x.mul_(_MIX_A).bitwise_and_(_MASK32)
    x ^= x >> 15
    x.mul_(_MIX_B).bitwise_and_(_MASK32)
    x ^= x >> 15
    return x


def hash_words(keys: Tensor, count: int) -> Tensor:
    """``(B, count)`` int64 words in ``[0, 2^32)``: ``mix(mix(c ^ k0) ^ k1)`` for the index
    ``c = 0 .. count - 1`` and each row's key ``keys (B, 2)`` (int64 in ``[0, 2^32)``)."""
    c = torch.arange(count, dtype=torch.int64, device=keys.device)
    x = _mix_(c ^ keys[:, :1])
    x ^= keys[:, 1:]
    return _mix_(x)


def draw_keys(generator: GeneratorLike, batch: int, device: torch.device) -> Tensor:
    """``(batch, 2)`` int64 keys in ``[0, 2^32)`` on ``device``: one call of the generator
    for the batch, or one per episode for ``batch`` generators (then episode ``b``'s key, and
    so its noise, comes from generator ``b`` alone); the global generator for ``None``
    (:func:`~.base.draw_per_episode`)."""
    return draw_per_episode(
        generator, batch, device,
        lambda g, dev, n: torch.randint(0, 1 << 32, (n, 2), generator=g, dtype=torch.int64,
                                        device=dev))


def _uniform24(words: Tensor, open_at_zero: bool) -> Tensor:
    """float32 uniforms from the top 24 bits: ``(0, 1]`` or ``[0, 1)``."""
    top = (words >> 8).to(torch.float32)  # a new tensor: the ops below work in place
    if open_at_zero:
        top.add_(1.0)
    return top.mul_(2.0 ** -24)


def _uniform53(hi: Tensor, lo: Tensor, open_at_zero: bool) -> Tensor:
    """float64 uniforms from 27 + 26 bits of two words (an exact integer below 2^53)."""
    top = (((hi >> 5) << 26) | (lo >> 6)).to(torch.float64)
    if open_at_zero:
        top.add_(1.0)
    return top.mul_(2.0 ** -53)


def counter_normal(keys: Tensor, shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    """``(B, *shape)`` standard normal numbers of ``dtype``, a pure function of the keys.

    Args:
        keys: ``(B, 2)`` int64 in ``[0, 2^32)`` (:func:`draw_keys`).
        shape: the numbers of one episode, e.g. ``(M, H, D)``; fewer than ``2^31`` in all.
        dtype: a floating dtype (float64 is drawn with 53-bit uniforms).

    Returns:
        ``(B, *shape)`` on ``keys``' device.
    """
    if keys.ndim != 2 or keys.shape[1] != 2 or keys.dtype != torch.int64:
        raise ValueError(f"keys must be (B, 2) int64, got {tuple(keys.shape)} {keys.dtype}")
    if not dtype.is_floating_point:
        raise ValueError(f"dtype must be a floating dtype, got {dtype}")
    n = math.prod(shape)
    if n >= MAX_COUNT:  # float64 hashes 2n words, whose indices must stay below 2^32
        raise ValueError(f"counter_normal draws fewer than 2^31 numbers per episode and call, "
                         f"got shape {tuple(shape)}")
    pairs = (n + 1) // 2
    wide = dtype == torch.float64
    B = keys.shape[0]
    if wide:
        w = hash_words(keys, 4 * pairs).view(B, 4, pairs)
        u1 = _uniform53(w[:, 0], w[:, 1], True)
        u2 = _uniform53(w[:, 2], w[:, 3], False)
    else:
        w = hash_words(keys, 2 * pairs).view(B, 2, pairs)
        u1 = _uniform24(w[:, 0], True)
        u2 = _uniform24(w[:, 1], False)
    r = torch.log(u1).mul_(-2.0).sqrt_()
    theta = u2.mul_(2.0 * math.pi)
    z = torch.cat([r * torch.cos(theta), r * torch.sin(theta)], dim=1)  # (B, 2 * pairs)
    if 2 * pairs != n:
        z = z[:, :n]
    z = z.reshape((B, *shape))
    return z if z.dtype == dtype else z.to(dtype)


def mppi_noise(shape: tuple[int, ...], generator: GeneratorLike, like: Tensor,
               source: str = "counter") -> Tensor:
    """The ``N(0, 1)`` noise of ``shape = (B, ...)`` that an MPPI step with
    ``MPPIConfig.noise_source = source`` consumes from ``generator`` (one or ``B``), in
    ``like``'s dtype and on its device: to reproduce or inspect a step's samples.

    ``counter``: :func:`counter_normal` of :func:`draw_keys` (the step computes it inside its
    graph; eagerly here, equal to rounding); ``torch``: ``torch.randn``
    (:func:`~.base.standard_normal`).
    """
    if source == "torch":
        return standard_normal(shape, generator, like)
    if source != "counter":
        raise ValueError(f"source must be 'counter' or 'torch', got {source!r}")
    return counter_normal(draw_keys(generator, shape[0], like.device), tuple(shape[1:]),
                          like.dtype)
