"""The narrow-product pass (``control/narrow_products.py``): which products it rewrites, the
numbers against eager and a GEMM, its cache identity."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch._dynamo.utils import counters
from torch._functorch import config as functorch_config
from torch._inductor import config as inductor_config

from i2ris_torch.control.compiled import CompiledFunction
from i2ris_torch.control.narrow_products import MAX_COLUMNS, NarrowProducts

F64 = torch.float64


def _apply(m: nn.Module, x: torch.Tensor) -> torch.Tensor:
    return m(x)


def _compiled(model: nn.Module, x: torch.Tensor, **kw: bool) -> tuple[torch.Tensor, int]:
    fn = CompiledFunction(_apply, "NarrowToy", **kw)
    # Caches off: a graph found in inductor's cache would skip the passes and their count.
    with inductor_config.patch(fx_graph_cache=False), \
            functorch_config.patch(enable_autograd_cache=False), torch.no_grad():
        counters.clear()
        out = fn(model, x)
        found = counters["inductor"]["narrow_products"]
    assert fn.compiled
    return out, found


@pytest.mark.parametrize("outputs, rows, inner, rewritten", [
    (2, 64, 32, 1),            # a model's last layer onto D = 2 states: rewritten
    (MAX_COLUMNS, 20, 32, 1),  # the widest rewritten
    (MAX_COLUMNS + 1, 20, 32, 0),  # a hidden layer: left to the GEMM
    (2, 1, 32, 0),             # one row: left to inductor's own one-row pass
    (2, 64, 300, 0),           # a long sum: left to the GEMM
])
def test_products_with_few_output_columns_become_sums(monkeypatch, outputs, rows, inner,
                                                       rewritten):
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(inner, outputs)).double()
    x = torch.randn(rows, inner, dtype=F64)
    out, found = _compiled(model, x, inline_matvec=True)
    assert found == rewritten
    torch.testing.assert_close(out, model(x), rtol=1e-12, atol=1e-12)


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
        found = counters["inductor"]["narrow_products"]
        ref = rollout(dyn, x, U)
    assert fn.compiled and found == 8
    torch.testing.assert_close(out, ref, rtol=2e-6, atol=1e-5)


def test_identity_is_stable_and_limits_are_checked():
    a, b = NarrowProducts(), NarrowProducts()
    assert a == b and hash(a) == hash(b) and repr(a) == repr(b)
    assert a.uuid() == b.uuid() != NarrowProducts(max_columns=2).uuid()
    assert "0x" not in repr(a)  # kept traces key on the options' repr
    with pytest.raises(ValueError, match="max_columns"):
        NarrowProducts(max_columns=0)
