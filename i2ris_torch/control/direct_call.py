"""A kept trace's graph called straight into inductor's code (``docs/method.md`` §5, direct
calls).

A call of a graph traced ahead of time (:class:`~.compiled.Precompiled`) runs Dynamo's
bytecode, which gathers the graph's inputs (the call's tensors and the modules' buffers)
and rebuilds the output dict, around a call of the graph through layers that the
controllers' graphs never use:

- two ``torch._disable_dynamo`` functions that open and close a profiler record
  ("Pregraph bytecode"), each through Dynamo's frame switch;
- AOTAutograd's runtime wrapper, generated per graph, whose work is input mutations,
  outputs that alias inputs, autograd and subclasses; for an inference graph with none of
  them it only turns grad mode off around the call and counts the outputs;
- inductor's ``CompiledFxGraph.__call__``: debug records, the autotune cache's first-call
  context and a profiler record;
- for a graph traced in this process (not loaded from disk), Dynamo's ``disable`` frame
  switch and AOTAutograd's list of lifted parameters (empty when Dynamo inlines modules).

At (B, M, H) = (1, 20, 20) these layers took ~16 µs of an MPPI step of ~122 µs on the 2-core
AVX2 VM (``eval/bench_mppi.py --direct-ab``, interleaved in one process), and 0.96x the
MPC's B = 1 solve (``eval/bench_mpc.py``). :func:`direct_function` returns the traced function
with the same bytecode whose graph call goes straight to inductor's code, or ``None``
where the graph's wrappers are not the plain inference wrappers recognised here: their
generated code loads only what grad mode and the output count need, as often as the plain
wrapper does (a graph that leaves grad mode changed has one more load), the graph mutates no
input and runs on the CPU only (GPU graphs keep the full path: they have not been run this
way). The caller keeps using the full path while torch's profiler
is on (its records then appear as before) and for a graph's first call (AOTAutograd's
first-call analysis of custom operators).
"""

from __future__ import annotations

import dis
import types
from collections import Counter
from collections.abc import Callable
from typing import Any

import torch

__all__ = ["closure_vars", "direct_function"]

#: How often the generated runtime wrapper of a plain inference graph loads each global or
#: attribute (torch 2.13: grad mode off around the call, the output count checked). Any
#: other name or count means the wrapper does work that a direct call would skip: input
#: mutations, aliased outputs, autocast, subclasses, or grad mode left changed by the graph
#: (one more ``torch._C._set_grad_enabled`` at its end).
_PLAIN_WRAPPER_LOADS = Counter({
    "torch": 4, "_C": 3, "_set_grad_enabled": 3, "is_grad_enabled": 1, "isinstance": 2,
    "tuple": 1, "list": 2, "len": 2, "AssertionError": 1,
})
_LOADS = frozenset({"LOAD_GLOBAL", "LOAD_ATTR", "LOAD_METHOD", "LOAD_NAME", "LOAD_DEREF"})


def _plain_wrapper(codegen: Any) -> bool:
    """Whether AOTAutograd's generated wrapper is the plain inference one: the same loads
    as :data:`_PLAIN_WRAPPER_LOADS` and no constants but flags, the output count and its
    error message."""
    code = getattr(codegen, "__code__", None)
    if code is None:
        return False
    instructions = list(dis.get_instructions(code))
    loads = Counter(i.argval for i in instructions if i.opname in _LOADS)
    consts = [i.argval for i in instructions if i.opname == "LOAD_CONST"]
    return loads == _PLAIN_WRAPPER_LOADS and all(
        c is None or isinstance(c, bool | int) or (isinstance(c, str) and "outputs" in c)
        for c in consts)

#: The global of Dynamo's bytecode that holds ``torch._dynamo.utils`` (profiler records).
_DYNAMO_UTILS = "__import_torch_dot__dynamo_dot_utils"


def closure_vars(fn: Any) -> dict[str, Any]:
    """A function's closure variables by name (empty for anything else)."""
    code = getattr(fn, "__code__", None)
    cells = getattr(fn, "__closure__", None)
    if code is None or cells is None:
        return {}
    try:
        return {n: c.cell_contents for n, c in zip(code.co_freevars, cells, strict=True)}
    except ValueError:  # an empty cell
        return {}


def _inductor_graph(graph: Any) -> Any | None:
    """The ``CompiledFxGraph`` behind a kept trace's graph callable, where every layer in
    between is a plain inference wrapper; else ``None``."""
    from torch._functorch._aot_autograd.runtime_wrappers import SerializableCompiledFunction
    from torch._inductor.output_code import CompiledFxGraph

    forward = getattr(graph, "compiled_fn", None)
    names = getattr(getattr(forward, "__code__", None), "co_names", None)
    if names == ("list",):
        # A trace loaded from disk: forward(*args) is compiled_fn(list(args)).
        serializable = closure_vars(forward).get("compiled_fn")
    else:
        # A trace made in this process: Dynamo's disable() around AOTAutograd's forward,
        # which puts the module's lifted parameters (none when Dynamo inlines modules, its
        # default) before the arguments.
        inner_forward = getattr(forward, "__wrapped__", None)
        cells = closure_vars(inner_forward)
        lifted = cells.get("params_buffers_flat")
        if (getattr(getattr(inner_forward, "__code__", None), "co_names", None)
                != ("extend", "AssertionError")
                or not isinstance(lifted, list | tuple) or len(lifted) != 0):
            return None
        serializable = cells.get("compiled_fn")
    # AOTAutograd's runtime wrapper, held as it is or in a SerializableCompiledFunction.
    runtime = (serializable if isinstance(serializable, types.FunctionType)
               else getattr(serializable, "compiled_fn", None))
    cells = closure_vars(runtime)
    inner = cells.get("_inner_compiled_fn")
    if isinstance(inner, SerializableCompiledFunction):
        # A graph compiled in this process on an AOTAutograd cache miss: the serializable
        # holder only forwards the call.
        inner = inner.compiled_fn
    if not isinstance(inner, CompiledFxGraph) or inner.current_callable is None:
        return None
    if not _plain_wrapper(cells.get("_codegen_runtime_wrapper")):
        return None
    if inner.mutated_inputs or inner.cudagraph_info is not None or not inner._boxed_call:
        return None
    # CPU graphs only: the layers skipped here were read for inductor's C++ code; a GPU
    # graph (its streams, CUDA graphs, autotuning on first calls) has not been run this way.
    if set(getattr(inner, "device_types", ())) != {"cpu"}:
        return None
    return inner


def _graph_call(graph: Any) -> Callable[..., Any]:
    """``graph``'s inductor code called with the inputs as one list (its boxed convention),
    grad mode off as the runtime wrapper has it."""
    run = graph.current_callable
    grad_enabled = torch.is_grad_enabled
    set_grad = torch._C._set_grad_enabled

    def call(*inputs: Any) -> Any:
        if not grad_enabled():
            return run(list(inputs))
        set_grad(False)
        try:
            return run(list(inputs))
        finally:
            set_grad(True)

    return call


class _NoRecords:
    """``torch._dynamo.utils`` for Dynamo's bytecode, without its profiler records (used only
    while the profiler is off, when they record nothing)."""

    def __init__(self, utils: Any) -> None:
        self._utils = utils

    def __getattr__(self, name: str) -> Any:
        return getattr(self._utils, name)

    @staticmethod
    def record_pregraph_bytecode_enter() -> None:
        """No record: the profiler is off."""
        return None

    @staticmethod
    def record_pregraph_bytecode_exit(cm: Any) -> None:
        """No record to close."""
        return None


def direct_function(fn: Any) -> Callable[..., Any] | None:
    """``fn`` (a kept trace's function, ``AOTCompiledFunction.fn``) with its graph called
    straight into inductor's code, or ``None`` where that is not known to be the same call.

    The returned function has ``fn``'s bytecode, closure and defaults and a copy of its
    globals in which the graph and ``torch._dynamo.utils`` are replaced; ``fn`` is unchanged.
    Call it only while the profiler is off (``torch.autograd.profiler._is_profiler_enabled``).
    """
    if not isinstance(fn, types.FunctionType):
        return None
    graphs = [n for n in fn.__code__.co_names if n.startswith("__compiled_fn")]
    if len(graphs) != 1:
        return None
    inner = _inductor_graph(fn.__globals__.get(graphs[0]))
    if inner is None:
        return None
    scope = dict(fn.__globals__)
    scope[graphs[0]] = _graph_call(inner)
    if _DYNAMO_UTILS in scope:
        scope[_DYNAMO_UTILS] = _NoRecords(scope[_DYNAMO_UTILS])
    direct = types.FunctionType(fn.__code__, scope, fn.__name__, fn.__defaults__,
                                fn.__closure__)
    direct.__kwdefaults__ = fn.__kwdefaults__
    return direct
