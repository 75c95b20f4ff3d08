"""Intermediate buffers on the C stack for small CPU graphs (``docs/method.md`` §5, stack
buffers).

Inductor's C++ wrapper makes every intermediate buffer of a graph an ``at::Tensor``: a heap
allocation of its storage (or a slice of a pool, with ``memory_planning``) and a
``TensorImpl`` with its sizes, strides and reference counts, created and destroyed at every
call. An MPPI step at (B, M, H) = (1, 20, 20) has ~110 such buffers around one fused kernel;
``perf`` put ~17 % of the step in glibc's ``malloc``/``free`` and most of the rest of the C++
call in the tensor API, while the kernel's arithmetic took ~13 %.

Inductor can place intermediate buffers in arrays on the C stack instead
(``aot_inductor.allow_stack_allocation``, its ``CppWrapperCpuArrayRef``), written for
AOTInductor: its graph outputs, when they are stack buffers, are copied into one
*thread-local* buffer per output and returned as tensors that alias it, so the next call
overwrites the previous call's results (MPPI feeds its ``U_next`` back as the next step's
input). :class:`StackBuffersWrapper` keeps the stack arrays for intermediates only: every
buffer whose storage an output may share (the outputs, the buffers they view or reuse) is an
ordinary tensor that the caller owns, and a graph whose output ends up on the stack anyway
fails to compile, so that :class:`~.compiled.CompiledFunction` takes its next setting.
The wrapper counts the buffers it put on the stack in
``torch._dynamo.utils.counters["inductor"]["stack_buffers"]``.

A graph whose buffers would take more than :data:`STACK_BUFFERS_MAX_BYTES` (summed over all
its allocations, before reuse), or which calls an external kernel (a GEMM, a fallback op;
inductor's own rule), keeps its buffers on the heap, pooled when ``memory_planning`` is set.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from torch._inductor.custom_graph_pass import CustomGraphPass

__all__ = ["STACK_BUFFERS_MAX_BYTES", "STACK_OPTION", "StackBuffersMarker",
           "stack_buffers_codegen", "stack_buffers_options"]

#: Most bytes of intermediate buffers one call may hold on the C stack (inductor's own limit,
#: 102,400 elements after reuse, also applies). A call runs on the caller's thread, whose
#: stack is 8 MiB by default on Linux (threads that Python starts get 16 MiB on macOS).
STACK_BUFFERS_MAX_BYTES = 512 * 1024

#: Inductor's setting that the wrapper reads (and that keys inductor's cache).
STACK_OPTION = "aot_inductor.allow_stack_allocation"


class StackBuffersMarker(CustomGraphPass):
    """A post-grad pass that changes nothing: its ``uuid`` puts this module's source into
    inductor's cache key, so that a graph made by :class:`StackBuffersWrapper` is never
    confused with one made by inductor's own stack-allocating wrapper (whose outputs alias
    thread-local buffers) under the same settings."""

    def __call__(self, graph: torch.fx.Graph) -> None:
        """Leave the graph as it is."""
        return None

    def __repr__(self) -> str:
        # Stable across processes: the kept traces' key holds the compile options' repr.
        return "StackBuffersMarker()"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, StackBuffersMarker)

    def __hash__(self) -> int:
        return hash(StackBuffersMarker)

    def uuid(self) -> str:
        """Inductor's cache key of the pass: this file's source."""
        return hashlib.sha256(Path(__file__).read_bytes()).hexdigest()


def stack_buffers_options() -> dict[str, Any]:
    """Inductor settings of a graph compiled with stack buffers: the setting the wrapper
    reads and :class:`StackBuffersMarker` after the user's own ``post_grad_custom_pre_pass``
    (kept, as the project's other passes keep the user's)."""
    from torch._inductor import config as inductor_config
    from torch._inductor.custom_graph_pass import get_custom_graph_passes

    own = get_custom_graph_passes(inductor_config.post_grad_custom_pre_pass)
    return {STACK_OPTION: True, "post_grad_custom_pre_pass": (*own, StackBuffersMarker())}


_WRAPPER: list[type] = []


def _wrapper_class() -> type:
    """:class:`StackBuffersWrapper`, defined on first use (it subclasses inductor internals,
    imported only when a graph is compiled this way)."""
    if _WRAPPER:
        return _WRAPPER[0]
    from torch._dynamo.utils import counters
    from torch._inductor import config as inductor_config
    from torch._inductor import ir
    from torch._inductor.codegen.cpp_wrapper_cpu_array_ref import CppWrapperCpuArrayRef
    from torch._inductor.codegen.wrapper import AllocateLine, EfficientPeakEstimate, ReuseLine
    from torch._inductor.virtualized import V

    class StackBuffersWrapper(CppWrapperCpuArrayRef):
        """Inductor's C++ wrapper with stack arrays for intermediate buffers only (module
        docstring)."""

        def __init__(self) -> None:
            super().__init__()
            self._owned: set[str] = set()

        @staticmethod
        def create(is_subgraph: bool, subgraph_name: Any, parent_wrapper: Any,
                   partition_signatures: Any = None) -> StackBuffersWrapper:
            return StackBuffersWrapper()

        def _stack_bytes(self) -> int:
            total = 0
            for line in self.lines:
                if isinstance(line, AllocateLine):
                    shape = self.static_shape_for_buffer_or_none(line.node)
                    if shape is not None:
                        total += math.prod(shape) * line.node.get_dtype().itemsize
            return total

        def _output_storages(self) -> set[str]:
            """Names of the buffers whose storage a graph output may share: the outputs,
            the buffers they are views of, and the buffers whose memory they reuse."""
            reused_by: dict[str, list[str]] = {}
            for line in self.lines:
                if isinstance(line, ReuseLine):
                    reused_by.setdefault(line.reused_as.get_name(), []).append(
                        line.node.get_name())
            owned: set[str] = set()
            todo = list(V.graph.get_output_names())
            while todo:
                name = todo.pop()
                if name in owned:
                    continue
                owned.add(name)
                todo.extend(reused_by.get(name, ()))
                layout = getattr(V.graph.name_to_buffer.get(name), "layout", None)
                if isinstance(layout, ir.NonOwningLayout):
                    todo.append(layout.view.get_name())
                target = getattr(layout, "target", None)  # a buffer that mutates another
                if target is not None and hasattr(target, "get_name"):
                    todo.append(target.get_name())
            return owned

        def run_wrapper_ir_passes(self, is_inference: bool) -> None:
            if (is_inference and self.allow_stack_allocation
                    and self._stack_bytes() <= STACK_BUFFERS_MAX_BYTES):
                # Inductor's reuse planning, which stack arrays need (not its pools).
                if inductor_config.allow_buffer_reuse:
                    self.estimate_peak = EfficientPeakEstimate()  # type: ignore[has-type]
                self.memory_plan_reuse()
                self._owned = self._output_storages()
            else:
                self.allow_stack_allocation = False
                super().run_wrapper_ir_passes(is_inference)

        def can_stack_allocate_buffer(self, buffer: Any) -> bool:
            return (buffer.get_name() not in self._owned
                    and super().can_stack_allocate_buffer(buffer))

        def generate_return(self, output_refs: list[str]) -> None:
            stacked = self._output_storages() & set(self.stack_allocated_buffers)
            if stacked:
                # Inductor's path would return tensors aliasing thread-local copies.
                raise RuntimeError(
                    f"stack buffers: graph outputs share stack storage {sorted(stacked)}")
            # The same in the C++ compiler, independently of the bookkeeping above: every
            # tensor output must be a tensor handle, the condition under which inductor's
            # return path releases it to the caller instead of a thread-local copy.
            for ref, node in zip(output_refs, V.graph.graph_outputs, strict=False):
                if ref == "nullptr" or isinstance(node, (ir.ShapeAsConstantBuffer,
                                                         ir.NoneAsConstantBuffer)):
                    continue
                kind = f"std::decay_t<decltype({ref})>"
                self.wrapper_call.writeline(
                    f"static_assert(std::is_same_v<{kind}, RAIIAtenTensorHandle> || "
                    f"std::is_same_v<{kind}, AtenTensorHandle> || "
                    f"std::is_same_v<{kind}, ConstantHandle>, "
                    f"\"stack buffers: a graph output on the stack\");")
            counters["inductor"]["stack_buffers"] += len(self.stack_allocated_buffers)
            super().generate_return(output_refs)

    _WRAPPER.append(StackBuffersWrapper)
    return StackBuffersWrapper


@contextlib.contextmanager
def stack_buffers_codegen() -> Iterator[None]:
    """Within the block, inductor's C++ wrapper for the CPU is :class:`StackBuffersWrapper`;
    restored on exit. It puts buffers on the stack only in graphs compiled with
    :func:`stack_buffers_options`; other graphs compiled meanwhile get inductor's
    ``CppWrapperCpuArrayRef`` without stack buffers instead of ``CppWrapperCpu`` (heap
    buffers, fewer shape asserts). The switch is process-wide, not per thread: it is meant
    for the project's own ahead-of-time trace, one graph at a time."""
    from torch._inductor.codegen import common

    common.init_backend_registration()
    old = common.device_codegens.get("cpu")
    if old is None:
        yield
        return
    common.device_codegens["cpu"] = dataclasses.replace(
        old, cpp_wrapper_codegen=_wrapper_class())
    try:
        yield
    finally:
        common.device_codegens["cpu"] = old
