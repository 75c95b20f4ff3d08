"""An inductor pass that writes matrix products with few output columns, or few summed terms,
as fused code (``docs/method.md`` §5, narrow and short products).

A user's dynamics module usually ends in an ``nn.Linear`` onto the ``D`` state dims: in
MPPI's rollout that is a GEMM of ``(M·B, K)`` by ``(K, D)`` per horizon step, and oneMKL is
slow at so few output columns: 99-120 µs for ``(4096, 32) @ (32, 2)`` on the project's VM,
against ~20 µs of arithmetic, and a fixed ~3 µs per call at M = 20. Written as
``(A[:, None, :] * B.T[None]).sum(-1)``, the product becomes a reduction over the ``K``
contiguous inputs of each row, which inductor vectorises and fuses with the code before and
after it (the ``tanh`` of the hidden layer, the state update): the rollout of a ``2D -> 32 ->
D`` ``tanh`` MLP took 0.69x the time at (1, 20, 20) and 0.73x at (1, 4096, 20).

The model's first ``nn.Linear`` maps the few inputs (state and control, ``K = 2D``) onto
the hidden units: a GEMM of ``(M·B, K)`` by ``(K, 32)``. With at most
:data:`MAX_SHORT_INNER` summed terms and at most :data:`MAX_SHORT_ELEMENTS` outputs it becomes
``K`` broadcast products ``A[:, k:k+1] * B[k]`` added in order, pointwise code along the hidden
units that inductor fuses with the ``tanh`` after it (short products; the MPPI step at
(1, 20, 20) took 0.84x and 0.93x the time in two runs). Larger outputs stay GEMMs: inductor
then fuses the rewritten layers of a whole rollout into one kernel whose buffers all exist at
once, and at (4096, 32) per layer those were fresh pages at every call.

Products of one row are left to inductor's own ``decompose_mm_pass``
(:data:`~.compiled.MATVEC_PASS`), wide and long products to the GEMM. The sums run in
another order than the GEMM's, so results agree to rounding.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch
from torch._inductor.custom_graph_pass import CustomGraphPass

__all__ = ["MAX_COLUMNS", "MAX_INNER", "MAX_SHORT_ELEMENTS", "MAX_SHORT_INNER", "NarrowProducts"]

#: At most this many output columns (``D`` of a state, not a hidden layer).
MAX_COLUMNS = 4
#: At most this many summed terms per output (``K``): longer sums stay GEMMs.
MAX_INNER = 256

#: Short products: at most this many summed terms (``K``, a first layer's inputs).
MAX_SHORT_INNER = 4
#: Short products: at most this many outputs ``M·N``. One product's output is then at most
#: 64 KiB in float32; inductor fuses the rewritten layers of a rollout into one kernel, whose
#: buffers all exist at once, and at (4096, 32) per layer those were fresh pages at every
#: call (the (1, 4096, 20) rollout took 1.6x the GEMMs' time).
MAX_SHORT_ELEMENTS = 16384

_aten = torch.ops.aten


def _static(shape: Any) -> tuple[int, ...] | None:
    try:
        return tuple(int(s) for s in shape)
    except (TypeError, ValueError):  # symbolic sizes: leave the product alone
        return None


class NarrowProducts(CustomGraphPass):
    """Post-grad pass over ``mm(A, B)`` and ``addmm(c, A, B)`` (``alpha = beta = 1``) with
    ``A`` of ``(M, K)``, ``M >= 2``, ``B`` of ``(K, N)``, static shapes, a float dtype, on
    the CPU:

    - narrow (``N <= max_columns``, ``K <= max_inner``): ``sum(A[:, None, :] * B.T[None],
      -1) (+ c)``;
    - otherwise short (``K <= max_short_inner``, ``M·N <= max_short_elements``):
      ``A[:, 0:1] * B[0] + ... + A[:, K-1:K] * B[K-1] (+ c)``, with ``B`` stored row-major.

    Args:
        max_columns: largest ``N`` of a narrow product.
        max_inner: largest ``K`` of a narrow product.
        max_short_inner: largest ``K`` of a short product (0: none).
        max_short_elements: largest ``M·N`` of a short product.
    """

    def __init__(self, max_columns: int = MAX_COLUMNS, max_inner: int = MAX_INNER,
                 max_short_inner: int = MAX_SHORT_INNER,
                 max_short_elements: int = MAX_SHORT_ELEMENTS) -> None:
        if max_columns < 1 or max_inner < 1:
            raise ValueError("NarrowProducts: max_columns and max_inner must be at least 1, "
                             f"got {max_columns} and {max_inner}")
        if max_short_inner < 0 or max_short_elements < 0:
            raise ValueError("NarrowProducts: max_short_inner and max_short_elements must be "
                             f"at least 0, got {max_short_inner} and {max_short_elements}")
        self.max_columns = int(max_columns)
        self.max_inner = int(max_inner)
        self.max_short_inner = int(max_short_inner)
        self.max_short_elements = int(max_short_elements)

    def _key(self) -> tuple[int, int, int, int]:
        return (self.max_columns, self.max_inner, self.max_short_inner, self.max_short_elements)

    def __repr__(self) -> str:
        # Stable across processes: the kept traces' key holds the compile options' repr.
        return (f"NarrowProducts(max_columns={self.max_columns}, max_inner={self.max_inner}, "
                f"max_short_inner={self.max_short_inner}, "
                f"max_short_elements={self.max_short_elements})")

    def __eq__(self, other: object) -> bool:
        return isinstance(other, NarrowProducts) and other._key() == self._key()

    def __hash__(self) -> int:
        return hash((NarrowProducts, *self._key()))

    def uuid(self) -> str:
        """Inductor's cache key of the pass: this file's source and the limits."""
        h = hashlib.sha256(Path(__file__).read_bytes())
        h.update(repr(self).encode())
        return h.hexdigest()

    def _operands(self, node: torch.fx.Node) -> tuple[str, Any, Any, Any] | None:
        """``(kind, bias or None, A, B)`` of a product this pass rewrites, else None;
        ``kind`` is ``"narrow"`` (few output columns) or ``"short"`` (few summed terms)."""
        if node.op != "call_function":
            return None
        if node.target is _aten.mm.default and len(node.args) == 2 and not node.kwargs:
            bias, a, b = None, *node.args
        elif node.target is _aten.addmm.default and len(node.args) == 3:
            if any(node.kwargs.get(k, 1) != 1 for k in ("alpha", "beta")):
                return None
            bias, a, b = node.args
        else:
            return None
        vals: list[torch.Tensor] = []
        for x in (a, b) if bias is None else (a, b, bias):
            v = x.meta.get("val") if isinstance(x, torch.fx.Node) else None
            if not isinstance(v, torch.Tensor):
                return None
            vals.append(v)
        va, vb = vals[0], vals[1]
        sa, sb = _static(va.shape), _static(vb.shape)
        if sa is None or sb is None or len(sa) != 2 or len(sb) != 2:
            return None
        if (va.dtype not in (torch.float32, torch.float64) or vb.dtype != va.dtype
                or va.device.type != "cpu" or vb.device.type != "cpu"):
            return None
        if bias is not None and (vals[2].dtype != va.dtype or _static(vals[2].shape) is None):
            return None
        (m, k), n = sa, sb[1]
        if m < 2 or n < 1:
            return None
        if n <= self.max_columns and k <= self.max_inner:
            return "narrow", bias, a, b
        if 1 <= k <= self.max_short_inner and m * n <= self.max_short_elements:
            return "short", bias, a, b
        return None

    def __call__(self, graph: torch.fx.Graph) -> None:
        """Rewrite every matching product of ``graph`` in place (each counted in
        ``torch._dynamo.utils.counters["inductor"]["narrow_products"]`` or
        ``["short_products"]``)."""
        from torch._dynamo.utils import counters
        from torch._guards import detect_fake_mode

        rows_of: dict[torch.fx.Node, torch.fx.Node] = {}  # one row-major copy per weight
        for node in list(graph.nodes):
            found = self._operands(node)
            if found is None:
                continue
            kind, bias, a, b = found
            fake = detect_fake_mode([a.meta["val"], b.meta["val"]])
            if fake is None:
                continue
            with graph.inserting_before(node), fake:

                def call(target: Any, *args: Any) -> torch.fx.Node:
                    made = graph.call_function(target, args)
                    made.meta["val"] = target(*[x.meta["val"] if isinstance(x, torch.fx.Node)
                                                else x for x in args])
                    return made

                if kind == "narrow":
                    rows = call(_aten.unsqueeze.default, a, 1)  # (M, 1, K)
                    cols = call(_aten.unsqueeze.default,
                                call(_aten.permute.default, b, [1, 0]), 0)  # (1, N, K)
                    out = call(_aten.sum.dim_IntList, call(_aten.mul.Tensor, rows, cols),
                               [2])  # (M, N)
                else:
                    if b not in rows_of:
                        rows_of[b] = _row_major(call, b)
                    out = _short_sum(call, a, rows_of[b])
                if bias is not None:  # broadcasts to (M, N), as in addmm
                    out = call(_aten.add.Tensor, out, bias)
            node.replace_all_uses_with(out)
            graph.erase_node(node)
            counters["inductor"][f"{kind}_products"] += 1


def _row_major(call: Any, b: torch.fx.Node) -> torch.fx.Node:
    """``B (K, N)`` stored row-major once. ``B`` is an ``nn.Linear``'s transposed weight,
    strides ``(1, K)``: read through them, inductor compiled the loop along ``N`` as scalar
    code."""
    from torch._inductor import inductor_prims

    n = int(b.meta["val"].shape[1])
    return call(inductor_prims.force_stride_order, b, [n, 1])


def _short_sum(call: Any, a: torch.fx.Node, rows: torch.fx.Node) -> torch.fx.Node:
    """``A @ B`` for ``A (M, K)`` and row-major ``B (K, N)`` (``rows``) with small ``K`` as
    ``K`` broadcast products ``A[:, k:k+1] * B[k]`` added in order: pointwise code along
    ``N`` per row, fused with the code around it."""
    out: torch.fx.Node | None = None
    for j in range(int(rows.meta["val"].shape[0])):
        term = call(_aten.mul.Tensor, call(_aten.slice.Tensor, a, 1, j, j + 1),
                    call(_aten.select.int, rows, 0, j))  # (M, 1) * (N,) -> (M, N)
        out = term if out is None else call(_aten.add.Tensor, out, term)
    assert out is not None
    return out
