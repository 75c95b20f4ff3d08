"""The narrow-product pass (``control/narrow_products.py``): which products it rewrites
(narrow and short), the numbers against eager and a GEMM, its cache identity."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch._dynamo.utils import counters
from torch._functorch import config as functorch_config
from torch._inductor import config as inductor_config

from i2ris_torch.control.compiled import CompiledFunction
from i2ris_torch.control.narrow_products import (
    MAX_COLUMNS,
    MAX_SHORT_ELEMENTS,
    MAX_SHORT_INNER,
    NarrowProducts,
)

F64 = torch.float64


def _apply(m: nn.Module, x: torch.Tensor) -> torch.Tensor:
    return m(x)


def _compiled(model: nn.Module, x: torch.Tensor, kind: str = "narrow",
              **kw: bool) -> tuple[torch.Tensor, int]:
    """Compiled ``model(x)`` and how many products of ``kind`` the pass rewrote."""
    fn = CompiledFunction(_apply, "NarrowToy", **kw)
    # Caches off: a graph found in inductor's cache would skip the passes and their count.
    with inductor_config.patch(fx_graph_cache=False), \
            functorch_config.patch(enable_autograd_cache=False), torch.no_grad():
        counters.clear()
        out = fn(model, x)
        found = counters["inductor"][f"{kind}_products"]
    assert fn.compiled
    return out, found


@pytest.mark.parametrize("outputs, rows, inner, rewritten", [
    (2, 64, 32, 1),            # a model's last layer onto D = 2 states: rewritten
    (MAX_COLUMNS, 20, 32, 1),  # the widest rewritten
    (MAX_COLUMNS + 1, 20, 32, 0),  # a hidden layer: left to the GEMM
    (2, 1, 32, 0),             # one row: left to inductor's own one-row pass (off here)
    (2, 64, 300, 0),           # a long sum: left to the GEMM
])
def test_products_with_few_output_columns_become_sums(monkeypatch, outputs, rows, inner,
                                                       rewritten):
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(inner, outputs)).double()
    x = torch.randn(rows, inner, dtype=F64)
    # The pass alone: with inline_matvec inductor's own one-row pass would take that case first.
    out, found = _compiled(model, x, inline_narrow=True)
    assert found == rewritten
    torch.testing.assert_close(out, model(x), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("inputs, rows, outputs, rewritten", [
    (4, 20, 32, 1),              # a model's first layer (state and control): rewritten
    (1, 64, 32, 1),              # one input
    (MAX_SHORT_INNER + 1, 20, 32, 0),                 # more inputs: left to the GEMM
    (4, MAX_SHORT_ELEMENTS // 32, 32, 1),             # the largest output rewritten
    (4, MAX_SHORT_ELEMENTS // 32 + 1, 32, 0),         # a larger one: left to the GEMM
    (4, 1, 32, 0),               # one row: left to inductor's own one-row pass (off here)
    (4, 20, 2, 0),               # few columns: a narrow product, not a short one
])
def test_products_with_few_summed_terms_become_broadcast_products(monkeypatch, inputs, rows,
                                                                   outputs, rewritten):
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(inputs, outputs)).double()
    x = torch.randn(rows, inputs, dtype=F64)
    out, found = _compiled(model, x, "short", inline_narrow=True)
    assert found == rewritten
    if outputs <= MAX_COLUMNS:
        assert _compiled(model, x, "narrow", inline_narrow=True)[1] == 1
    torch.testing.assert_close(out, model(x), rtol=1e-12, atol=1e-12)


def _addmm(c: torch.Tensor, a: torch.Tensor, b: torch.Tensor, beta: float) -> torch.Tensor:
    return torch.addmm(c, a, b, beta=beta)


@pytest.mark.parametrize("bias_shape, beta, dtype, rewritten", [
    ((24, 16), 1.0, F64, 1),     # a full bias
    ((1, 16), 1.0, F64, 1),      # a row
    ((24, 1), 1.0, F64, 1),      # a column
    ((16,), 1.0, torch.float32, 1),
    ((16,), 2.0, F64, 0),        # beta != 1: left to the GEMM
])
def test_short_products_of_addmm_with_any_bias_and_strided_inputs(monkeypatch, bias_shape, beta,
                                                                  dtype, rewritten):
    """``addmm`` as written by hand: a bias of every broadcastable shape, a transposed (non-
    contiguous) first operand and a float32 case, equal to torch's ``addmm``."""
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    torch.manual_seed(0)
    a = torch.randn(3, 24, dtype=dtype).t()  # (24, 3), strides (1, 24)
    b = torch.randn(3, 16, dtype=dtype)
    c = torch.randn(*bias_shape, dtype=dtype)
    fn = CompiledFunction(_addmm, "ShortAddmm", inline_narrow=True)
    with inductor_config.patch(fx_graph_cache=False), \
            functorch_config.patch(enable_autograd_cache=False), torch.no_grad():
        counters.clear()
        out = fn(c, a, b, beta)
        found = counters["inductor"]["short_products"]
    assert fn.compiled and found == rewritten
    tol = 1e-12 if dtype == F64 else 2e-6
    torch.testing.assert_close(out, torch.addmm(c, a, b, beta=beta), rtol=tol, atol=tol)


def test_inline_short_follows_the_shared_instance():
    first = CompiledFunction(_apply, "A", inline_matvec=True, inline_short=False)
    assert (first.inline_narrow, first.inline_short) == (True, False)
    assert CompiledFunction(_apply, "B", share_with=first).inline_short is False
    assert CompiledFunction(_apply, "C", inline_matvec=True).inline_short is True
    assert CompiledFunction(_apply, "D", inline_matvec=True, inline_narrow=False).inline_short \
        is False


def test_short_products_keep_a_bias_free_layer_and_their_own_switch(monkeypatch):
    """A bias-free first layer, then a tanh and a wide layer: the short products are counted
    apart from the narrow ones, ``inline_short=False`` keeps the narrow ones only, and the
    numbers are the module's in float64 either way."""
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(3, 16, bias=False), nn.Tanh(), nn.Linear(16, 8),
                          nn.Tanh(), nn.Linear(8, 2)).double()
    x = torch.randn(40, 3, dtype=F64)
    on, short_on = _compiled(model, x, "short", inline_matvec=True)
    off, short_off = _compiled(model, x, "short", inline_matvec=True, inline_short=False)
    _, narrow_off = _compiled(model, x, "narrow", inline_matvec=True, inline_short=False)
    assert (short_on, short_off, narrow_off) == (1, 0, 1)
    torch.testing.assert_close(on, model(x), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(off, model(x), rtol=1e-12, atol=1e-12)


def test_a_bias_free_product_and_the_switch(monkeypatch):
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(4, 32), nn.Tanh(), nn.Linear(32, 3, bias=False)).double()
    x = torch.randn(50, 4, dtype=F64)
    on, found_on = _compiled(model, x, inline_matvec=True)
    off, found_off = _compiled(model, x, inline_matvec=True, inline_narrow=False)
    assert (found_on, found_off) == (1, 0)
    torch.testing.assert_close(on, model(x), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(off, model(x), rtol=1e-12, atol=1e-12)


def test_a_float32_mlp_rollout_matches_the_gemm_to_rounding(monkeypatch):
    """The samples' rollout of a tanh MLP, as in MPPI: every last layer rewritten, the states
    within float32 rounding of the GEMM's."""
    from i2ris_torch.control.base import rollout

    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    torch.manual_seed(0)
    mlp = nn.Sequential(nn.Linear(4, 32), nn.Tanh(), nn.Linear(32, 2))

    class Dyn(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.mlp = mlp

        def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
            x, u = torch.broadcast_tensors(x, u)
            return x + u * (60.0 + 10.0 * self.mlp(torch.cat([x / 10.0, u * 10.0], -1)))

    dyn = Dyn()
    x = torch.randn(1, 2)
    U = 0.003 * torch.randn(1, 30, 8, 2)
    fn = CompiledFunction(rollout, "NarrowRollout", inline_matvec=True)
    with inductor_config.patch(fx_graph_cache=False), \
            functorch_config.patch(enable_autograd_cache=False), torch.no_grad():
        counters.clear()
        out = fn(dyn, x, U)
        found = counters["inductor"]["narrow_products"], counters["inductor"]["short_products"]
        ref = rollout(dyn, x, U)
    # Both layers of every horizon step: the first a short product, the last a narrow one.
    assert fn.compiled and found == (8, 8)
    torch.testing.assert_close(out, ref, rtol=2e-6, atol=1e-5)


def test_identity_is_stable_and_limits_are_checked():
    a, b = NarrowProducts(), NarrowProducts()
    assert a == b and hash(a) == hash(b) and repr(a) == repr(b)
    assert a.uuid() == b.uuid() != NarrowProducts(max_columns=2).uuid()
    assert a != NarrowProducts(max_short_inner=0)
    assert a.uuid() != NarrowProducts(max_short_elements=10).uuid()
    assert "0x" not in repr(a)  # kept traces key on the options' repr
    with pytest.raises(ValueError, match="max_columns"):
        NarrowProducts(max_columns=0)
    with pytest.raises(ValueError, match="max_short_inner"):
        NarrowProducts(max_short_inner=-1)
