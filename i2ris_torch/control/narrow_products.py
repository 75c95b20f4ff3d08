"""An inductor pass that writes matrix products with few output columns as fused sums
(``docs/method.md`` §5, narrow products).

A user's dynamics module usually ends in an ``nn.Linear`` onto the ``D`` state dims: in
MPPI's rollout that is a GEMM of ``(M·B, K)`` by ``(K, D)`` per horizon step, and oneMKL is
slow at so few output columns: 99-120 µs for ``(4096, 32) @ (32, 2)`` on the project's VM,
against ~20 µs of arithmetic, and a fixed ~3 µs per call at M = 20. Written as
``(A[:, None, :] * B.T[None]).sum(-1)``, the product becomes a reduction over the ``K``
contiguous inputs of each row, which inductor vectorises and fuses with the code before and
after it (the ``tanh`` of the hidden layer, the state update): the rollout of a ``2D -> 32 ->
D`` ``tanh`` MLP took 0.69x the time at (1, 20, 20) and 0.73x at (1, 4096, 20).

Products of one row are left to inductor's own ``decompose_mm_pass``
(:data:`~.compiled.MATVEC_PASS`), wide products (more than :data:`MAX_COLUMNS` columns) and
long ones (more than :data:`MAX_INNER` summed terms) to the GEMM. The sum runs in another
order than the GEMM's, so results agree to rounding.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import torch
from torch._inductor.custom_graph_pass import CustomGraphPass

__all__ = ["MAX_COLUMNS", "MAX_INNER", "NarrowProducts"]

#: At most this many output columns (``D`` of a state, not a hidden layer).
MAX_COLUMNS = 4
#: At most this many summed terms per output (``K``): longer sums stay GEMMs.
MAX_INNER = 256

_aten = torch.ops.aten


def _static(shape: Any) -> tuple[int, ...] | None:
    try:
        return tuple(int(s) for s in shape)
    except (TypeError, ValueError):  # symbolic sizes: leave the product alone
        return None


class NarrowProducts(CustomGraphPass):
    """Post-grad pass: ``mm(A, B)`` and ``addmm(c, A, B)`` (``alpha = beta = 1``) with ``A``
    of ``(M, K)``, ``M >= 2``, ``K <= max_inner``, ``B`` of ``(K, N)``, ``N <= max_columns``,
    static shapes and a float dtype, as ``sum(A[:, None, :] * B.T[None], -1) (+ c)``.

    Args:
        max_columns: largest ``N`` rewritten.
        max_inner: largest ``K`` rewritten.
    """

    def __init__(self, max_columns: int = MAX_COLUMNS, max_inner: int = MAX_INNER) -> None:
        if max_columns < 1 or max_inner < 1:
            raise ValueError("NarrowProducts: max_columns and max_inner must be at least 1, "
                             f"got {max_columns} and {max_inner}")
        self.max_columns = int(max_columns)
        self.max_inner = int(max_inner)

    def __repr__(self) -> str:
        # Stable across processes: the kept traces' key holds the compile options' repr.
        return f"NarrowProducts(max_columns={self.max_columns}, max_inner={self.max_inner})"

    def __eq__(self, other: object) -> bool:
        return (isinstance(other, NarrowProducts) and other.max_columns == self.max_columns
                and other.max_inner == self.max_inner)

    def __hash__(self) -> int:
        return hash((NarrowProducts, self.max_columns, self.max_inner))

    def uuid(self) -> str:
        """Inductor's cache key of the pass: this file's source and the limits."""
        h = hashlib.sha256(Path(__file__).read_bytes())
        h.update(repr(self).encode())
        return h.hexdigest()

    def _operands(self, node: torch.fx.Node) -> tuple[Any, Any, Any] | None:
        """``(bias or None, A, B)`` of a product this pass rewrites, else None."""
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
        if sa[0] < 2 or not 1 <= sb[1] <= self.max_columns or sa[1] > self.max_inner:
            return None
        if bias is not None and (vals[2].dtype != va.dtype or _static(vals[2].shape) is None):
            return None
        return bias, a, b

    def __call__(self, graph: torch.fx.Graph) -> None:
        """Rewrite every matching product of ``graph`` in place (each counted in
        ``torch._dynamo.utils.counters["inductor"]["narrow_products"]``)."""
        from torch._dynamo.utils import counters
        from torch._guards import detect_fake_mode

        for node in list(graph.nodes):
            found = self._operands(node)
            if found is None:
                continue
            bias, a, b = found
            fake = detect_fake_mode([a.meta["val"], b.meta["val"]])
            if fake is None:
                continue
            with graph.inserting_before(node), fake:

                def call(target: Any, *args: Any) -> torch.fx.Node:
                    made = graph.call_function(target, args)
                    made.meta["val"] = target(*[x.meta["val"] if isinstance(x, torch.fx.Node)
                                                else x for x in args])
                    return made

                rows = call(_aten.unsqueeze.default, a, 1)  # (M, 1, K)
                cols = call(_aten.unsqueeze.default, call(_aten.permute.default, b, [1, 0]),
                            0)  # (1, N, K)
                out = call(_aten.sum.dim_IntList, call(_aten.mul.Tensor, rows, cols),
                           [2])  # (M, N); a bias broadcasts to it, as in addmm
                if bias is not None:
                    out = call(_aten.add.Tensor, out, bias)
            node.replace_all_uses_with(out)
            graph.erase_node(node)
            counters["inductor"]["narrow_products"] += 1
