"""``torch.compile`` with a one-time eager fallback, shared by MPPI and the gradient MPC.

A controller wraps each hot pure function in :class:`CompiledFunction`: the function is
compiled lazily per device type (``dynamic=False``: one specialised graph per input shape,
dtype and stride) and, if the compiler fails, the eager function is used from then on, with
one ``RuntimeWarning``. Compiled and eager runs give the same numbers up to rounding
(``docs/method.md`` §5, compile).

By default every graph is traced ahead of time (:class:`Precompiled`, Dynamo's
``aot_compile``) and the trace is kept on disk next to inductor's cache, so that a later
process loads the graph in milliseconds instead of retracing it, and each call skips
Dynamo's frame evaluation (``docs/method.md`` §5, compile cache).
"""

from __future__ import annotations

import builtins
import enum
import functools
import hashlib
import importlib
import inspect
import io
import json
import operator
import os
import platform
import sys
import types
import warnings
from collections.abc import Callable, Mapping
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import torch
import torch.autograd.profiler as _profiler
from torch import Tensor, nn

from .compile_time import faster_codegen
from .direct_call import closure_vars, direct_function
from .stack_buffers import stack_buffers_codegen, stack_buffers_options

__all__ = [
    "CompiledFunction",
    "Precompiled",
    "compile_candidates",
    "canonical_strides",
    "precompile_cache_dir",
    "with_own_code",
]

#: Environment variable: ``0`` turns ahead-of-time tracing off (plain ``torch.compile``).
PRECOMPILE_ENV = "I2RIS_TORCH_PRECOMPILE"
#: Environment variable: folder for the kept traces (default: inductor's cache folder).
CACHE_DIR_ENV = "I2RIS_TORCH_CACHE_DIR"


#: Inductor setting of ``fast_tanh`` (:class:`~i2ris_torch.config.MPPIConfig`): ``tanh`` as
#: ``2 / (1 + exp(-2x)) - 1`` in vectorised CPU code instead of Sleef's 1-ULP ``tanh``.
FAST_TANH_OPTION = "cpp.use_decompose_tanh"

#: Inductor setting that ``tail_vectorisation=False`` turns off
#: (:func:`compile_candidates`): a loop shorter than one vector, or the rest of one, then runs
#: as scalar code instead of masked vector loads and stores.
TAIL_VEC_OPTION = "cpp.enable_loop_tail_vec"

#: Inductor's post-grad pass that writes a matrix product of one row (CPU: ``mm``/``addmm``
#: with a first operand of one row, ``bmm`` of batch one; inductor's own thresholds) as a
#: product and a sum, which fuse with the code around them instead of a GEMM call
#: (``inline_matvec`` of :func:`compile_candidates`).
MATVEC_PASS = "decompose_mm_pass"


def _matvec_options() -> dict[str, Any]:
    """The inductor setting that turns :data:`MATVEC_PASS` on, beside the user's own
    ``post_grad_fusion_options`` (a setting in ``torch.compile``'s options replaces the
    global one for that graph, so the global passes are carried over)."""
    from torch._inductor import config as inductor_config

    passes = dict(inductor_config.post_grad_fusion_options)
    passes.setdefault(MATVEC_PASS, {})
    return {"post_grad_fusion_options": passes}


def _narrow_options(short: bool = True) -> dict[str, Any]:
    """The inductor setting that adds :class:`~.narrow_products.NarrowProducts` after the
    user's own ``post_grad_custom_post_pass`` (kept, as in :func:`_matvec_options`);
    ``short=False``: without its short products (``max_short_inner=0``)."""
    from torch._inductor import config as inductor_config
    from torch._inductor.custom_graph_pass import get_custom_graph_passes

    from .narrow_products import NarrowProducts

    own = get_custom_graph_passes(inductor_config.post_grad_custom_post_pass)
    mine = NarrowProducts() if short else NarrowProducts(max_short_inner=0)
    return {"post_grad_custom_post_pass": (*own, mine)}


def _with_inductor_options(candidate: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """``candidate`` with inductor settings added; a ``mode`` becomes its options (torch.compile
    takes a mode or options, not both)."""
    out = dict(candidate)
    options = dict(out.pop("options", {}))
    mode = out.pop("mode", None)
    if mode is not None:
        from torch._inductor import list_mode_options

        options = {**list_mode_options(mode), **options}
    out["options"] = {**options, **extra}
    return out


def compile_candidates(mode: str | None, device_type: str, fast_tanh: bool = False,
                       inline_matvec: bool = False,
                       inline_narrow: bool | None = None,
                       inline_short: bool | None = None,
                       memory_planning: bool = False,
                       stack_buffers: bool = False,
                       tail_vectorisation: bool = True) -> list[dict[str, Any]]:
    """``torch.compile`` keyword sets to try, best first.

    ``auto`` on CPU uses inductor's C++ wrapper: the generated graph then allocates its
    buffers in C++ instead of ~100 Python calls, about 20-30 µs less per step at M = 20 (the
    per-call overhead is what bounds small problems, ``docs/method.md`` §11). If that fails to
    build, plain inductor is tried before giving up on compilation. ``None`` is plain
    ``torch.compile`` with its defaults.

    Except with ``reduce-overhead`` (CUDA graphs are recorded per process) or with
    ``I2RIS_TORCH_PRECOMPILE=0``, each setting is first tried ahead of time
    (``"precompile": True``, :class:`Precompiled`), then as plain ``torch.compile``.

    ``fast_tanh`` on CPU adds inductor's decomposed ``tanh`` (:data:`FAST_TANH_OPTION`) to
    every setting: a vector ``exp`` and a division instead of Sleef's ``tanh``, which took most
    of a ``tanh`` MLP's rollout (``docs/method.md`` §5). Other devices ignore it.

    ``inline_matvec`` on CPU adds inductor's pass :data:`MATVEC_PASS` to every setting: a
    product of one row by a matrix (an ``nn.Linear`` on one sample, as in MPPI's rollout of
    the returned sequence) is then fused into the loops around it instead of a GEMM call of
    ~2-3 µs fixed cost (``docs/method.md`` §5, one-row products). Other devices ignore it.

    ``inline_narrow`` (default: as ``inline_matvec``) on CPU adds the project's post-grad
    pass :class:`~.narrow_products.NarrowProducts` after any the user set globally: a
    product of several rows with at most four output columns (a model's last
    ``nn.Linear`` onto the state) becomes a vectorised sum fused with the code around it
    (``docs/method.md`` §5, narrow products). Other devices ignore it.

    ``inline_short`` (default: as ``inline_narrow``; only with that pass) keeps the pass's
    short products: a product with at most four summed terms and at most 16,384 outputs (a
    model's first ``nn.Linear`` on the state and control) becomes broadcast products fused
    with the code around it (``docs/method.md`` §5, short products).

    ``tail_vectorisation=False`` on CPU adds :data:`TAIL_VEC_OPTION` off to every setting:
    loops shorter than one vector (the ``D = 2`` DoFs innermost of a row-major ``(B, M, H,
    D)`` rollout) and the remainders of longer ones run as scalar code instead of masked
    vector loads and stores. Masked stores are slow on AMD's cores (microcoded ``vmaskmovps``
    on AVX2); a row-major MPPI step on a user's MLP took 0.85x the time on an AVX2 EPYC
    (``docs/method.md`` §5, tail vectorisation). Other devices ignore it.

    ``memory_planning`` on CPU first tries the first setting with inductor's
    ``memory_planning``: the graph's intermediate buffers carved from one pool per call
    instead of one ``malloc`` each, the same kernels and numbers. On small problems glibc's
    ``malloc`` took ~30 % of an MPPI step (``docs/method.md`` §5, memory planning). If that
    setting fails, the settings without it follow. Other devices ignore it.

    ``stack_buffers`` on CPU with the C++ wrapper first tries the first setting traced ahead
    of time with the graph's intermediate buffers in arrays on the C stack
    (:mod:`.stack_buffers`): no heap allocation and no tensor object per buffer, which set
    most of a small MPPI step's time (``docs/method.md`` §5, stack buffers). A graph too
    large for the stack, or with external kernels, keeps heap buffers there (pooled with
    ``memory_planning``). Without ahead-of-time tracing it is not tried.

    Args:
        mode: ``"auto"``, ``None`` or a ``torch.compile`` mode (e.g. ``"reduce-overhead"``).
        device_type: ``"cpu"``, ``"cuda"``, ...
        fast_tanh: decomposed ``tanh`` on CPU.
        inline_matvec: one-row matrix products inlined on CPU.
        inline_narrow: products with few output columns inlined on CPU (``None``: as
            ``inline_matvec``).
        inline_short: products with few summed terms inlined too (``None``: as
            ``inline_narrow``).
        memory_planning: try inductor's pooled buffers first on CPU.
        stack_buffers: try stack arrays for intermediate buffers first on CPU.
        tail_vectorisation: False: scalar loop tails on CPU.

    Returns:
        keyword dicts for ``torch.compile`` (besides ``dynamic=False``).
    """
    if mode is None:
        plain: list[dict[str, Any]] = [{}]
    elif mode == "auto":
        plain = [{"options": {"cpp_wrapper": True}}, {}] if device_type == "cpu" else [{}]
    else:
        plain = [{"mode": mode}]
    extra: dict[str, Any] = {}
    if device_type == "cpu":
        if fast_tanh:
            extra[FAST_TANH_OPTION] = True
        if not tail_vectorisation:
            extra[TAIL_VEC_OPTION] = False
        if inline_matvec:
            extra.update(_matvec_options())
        narrow = inline_matvec if inline_narrow is None else inline_narrow
        if narrow:
            extra.update(_narrow_options(short=inline_short is not False))
    if extra:
        plain = [_with_inductor_options(c, extra) for c in plain]
    if memory_planning and device_type == "cpu":
        plain = [_with_inductor_options(plain[0], {"memory_planning": True}), *plain]
    if mode == "reduce-overhead" or os.environ.get(PRECOMPILE_ENV, "1").strip() == "0":
        return plain
    first = [{**plain[0], "precompile": True}]
    if (stack_buffers and device_type == "cpu"
            and plain[0].get("options", {}).get("cpp_wrapper")):
        # The wrapper is swapped in around the ahead-of-time trace only (Precompiled).
        first.insert(0, {**_with_inductor_options(plain[0], stack_buffers_options()),
                         "precompile": True, "stack_buffers": True})
    return [*first, *plain]


@functools.lru_cache(maxsize=256)
def _row_major(shape: tuple[int, ...]) -> tuple[int, ...]:
    strides, acc = [], 1
    for size in reversed(shape):
        strides.append(acc)
        acc *= size
    return tuple(reversed(strides))


def canonical_strides(t: Tensor) -> Tensor:
    """Row-major strides, also on size-1 dims (a view, no copy, when already contiguous).

    A graph compiled with ``dynamic=False`` is specialised on input strides; a ``(1, D)``
    tensor counts as contiguous whatever its first stride, and graph outputs fed back as the
    next step's input (MPPI's ``u_prev``) came with stride ``H·D`` there, which forced a
    recompile at every second step. Called on every input of every step, hence the cached
    stride tuples (~0.5 µs per call).
    """
    if not t.is_contiguous():
        return t.contiguous()
    shape = t.shape
    if 1 not in shape:  # contiguous without size-1 dims: strides are already row-major
        return t
    expected = _row_major(tuple(shape))
    if t.stride() != expected:
        t = t.as_strided(shape, expected)
    return t


def with_own_code(
    fn: Callable[..., Any], name: str, settings: Mapping[str, Any] | None = None
) -> Callable[..., Any]:
    """``fn(*args, **settings)`` as a function with a code object of its own.

    Dynamo keeps its compiled graphs (and its recompile limit, 8 by default) per code
    object, and a ``functools.partial`` or a shared method is traced through one shared code
    object: with several controller instances (shapes, settings, thread counts) the limit was
    hit and the function silently ran eager. A fresh code object per wrapper keeps every
    instance's graphs apart.
    """
    kwargs = dict(settings or {})

    def call(*args: Any) -> Any:
        return fn(*args, **kwargs)

    code = call.__code__.replace()  # a copy: distinct identity, same behaviour
    return types.FunctionType(code, call.__globals__, name, None, call.__closure__)


def precompile_cache_dir() -> Path:
    """Folder of the kept ahead-of-time traces: ``$I2RIS_TORCH_CACHE_DIR`` if set, else
    ``i2ris_torch/`` inside inductor's cache folder (``$TORCHINDUCTOR_CACHE_DIR``, by default
    ``/tmp/torchinductor_$USER``), so that keeping or clearing one keeps or clears both."""
    env = os.environ.get(CACHE_DIR_ENV, "").strip()
    if env:
        return Path(env).expanduser()
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    return Path(cache_dir()) / "i2ris_torch"


_PACKAGE_HASH: list[str] = []


def _package_hash() -> str:
    """sha256 of every source file of the package (once per process): any edit to the
    library invalidates every kept trace, whatever the traced code read from where."""
    if not _PACKAGE_HASH:
        root = Path(__file__).resolve().parents[1]
        h = hashlib.sha256()
        for path in sorted(root.rglob("*.py")):
            h.update(str(path.relative_to(root)).encode())
            h.update(path.read_bytes())
        _PACKAGE_HASH.append(h.hexdigest())
    return _PACKAGE_HASH[0]


#: Graphs traced per kind in this process (see ``Precompiled._trace``).
_GRAPH_NAMES: dict[str, int] = {}


def _describe(value: Any) -> str:
    """What a traced graph is specialised on, for the file name of its kept trace (the
    guards loaded with the trace check the rest)."""
    if isinstance(value, Tensor):
        return (f"T{tuple(value.shape)}{value.stride()}{value.dtype}{value.device.type}"
                f"{value.requires_grad}")
    if isinstance(value, nn.Module):
        parts = [type(value).__module__, type(value).__qualname__, str(value.training)]
        for name, t in [*value.named_parameters(), *value.named_buffers()]:
            parts.append(f"{name}:{_describe(t)}")
        parts += _hooks(value)
        return "M(" + ",".join(parts) + ")"
    if isinstance(value, types.MethodType):
        return f"B({value.__func__.__qualname__},{_describe(value.__self__)})"
    if isinstance(value, (types.FunctionType, type)):
        return f"F({value.__module__}.{value.__qualname__})"
    if isinstance(value, (tuple, list)):
        return "(" + ",".join(_describe(v) for v in value) + ")"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k!r}:{_describe(v)}" for k, v in sorted(value.items())) + "}"
    return repr(value)


#: A module's hook dictionaries (torch's default ``skip_nnmodule_hook_guards`` installs no
#: guard on them: a trace made without a hook ran without it where one had been added).
_HOOK_DICTS = ("_forward_pre_hooks", "_forward_hooks", "_backward_pre_hooks", "_backward_hooks")
#: The same for every module (``torch.nn.modules.module.register_module_forward_hook`` etc.).
_GLOBAL_HOOK_DICTS = ("_global_forward_pre_hooks", "_global_forward_hooks",
                      "_global_backward_pre_hooks", "_global_backward_hooks")


def _hook_names(hooks: Any) -> str:
    return "[" + ";".join(str(_fingerprint(h) or type(h).__qualname__)
                          for h in getattr(hooks, "values", dict)()) + "]"


def _hooks(module: nn.Module) -> list[str]:
    """What :func:`_describe` adds for the hooks of ``module`` and its submodules, and the
    global module hooks: nothing where there are none (the key is then as before)."""
    from torch.nn.modules import module as module_mod

    out = []
    for name, sub in module.named_modules():
        for attr in _HOOK_DICTS:
            hooks = getattr(sub, attr, None)
            if hooks:
                out.append(f"hook:{name}.{attr}{_hook_names(hooks)}")
    for attr in _GLOBAL_HOOK_DICTS:
        hooks = getattr(module_mod, attr, None)
        if hooks:
            out.append(f"hook:*.{attr}{_hook_names(hooks)}")
    return out


def _sources_unchanged(sources: Any) -> bool:
    """True when every module a kept trace inlined code from still has the same source."""
    for src in sources:
        module = sys.modules.get(src.module) or importlib.import_module(src.module)
        if inspect.getsource(module) != src.content:
            return False
    return True


#: Guards that a serialised trace cannot hold (torch drops them from ahead-of-time traces).
_UNSERIALISABLE_GUARDS = ("DICT_VERSION", "NN_MODULE", "ID_MATCH", "FUNCTION_MATCH",
                          "CLASS_MATCH", "MODULE_MATCH", "CLOSURE_MATCH", "WEAKREF_ALIVE")
#: Code values: a pin compares them by module and qualified name (:func:`_fingerprint`).
_CODE_TYPES = (types.FunctionType, types.BuiltinFunctionType, types.MethodType, type)
#: Other callables a pin names the same way (numpy's ufuncs, C methods and slots).
_CODE_TYPE_NAMES = frozenset({"ufunc", "method-wrapper", "wrapper_descriptor",
                              "method_descriptor", "builtin_function_or_method"})
#: Values a pin compares by type and ``repr``: what a guard on a constant checks.
_PLAIN_TYPES = (type(None), bool, int, float, complex, str, bytes, torch.dtype, torch.device)
#: Guards on a constant. A loaded trace rebuilds them from live objects (from a class: the
#: value at load time), so each is pinned (docs/method.md §5, pins).
_CONSTANT_GUARDS = ("CONSTANT_MATCH", "EQUALS_MATCH")
#: The first bytes of a kept trace's file, before its pins (``Precompiled._save``).
_PIN_MAGIC = b"i2ris_torch pins 1\n"


#: The package's top-level name.
_PACKAGE = __name__.partition(".")[0]


def _own_module(name: str) -> bool:
    """Whether a module is torch's, the package's or the standard library's: its globals are
    settings and constants, not a user's state."""
    root = name.partition(".")[0]
    return root in ("torch", _PACKAGE) or root in sys.stdlib_module_names


def _owner_root(value: Any) -> str:
    """The top-level package of the module that defines ``value`` (or its type)."""
    return str(getattr(value, "__module__", None) or type(value).__module__).partition(".")[0]


def _modules_on_path(base: Any, source: Any) -> list[types.ModuleType]:
    """The modules met from a global's value ``base`` along the attribute reads of a guard's
    ``source`` (``G['__import_mymodel'].math.pi``: ``mymodel``, ``math``)."""
    from torch._dynamo.source import AttrSource

    names = []
    while isinstance(source, AttrSource):
        names.append(source.member)
        source = source.base
    out, value = [], base
    for name in [None, *reversed(names)]:
        if name is not None:
            value = getattr(value, name, None)
        if isinstance(value, types.ModuleType):
            out.append(value)
    return out


def _fingerprint(value: Any) -> str | None:
    """What a pin compares of a value a guard read (docs/method.md §5, compile cache): a
    constant by type and ``repr``, an enum member by class and name, code (a function, class,
    builtin or method) by module and qualified name, a tuple by its items; ``None`` for
    anything else (a tensor, a list, a module instance: state a later process cannot
    compare)."""
    if isinstance(value, enum.Enum):
        t = type(value)
        return f"enum:{t.__module__}.{t.__qualname__}.{value.name}"
    if isinstance(value, _PLAIN_TYPES):
        return f"{type(value).__name__}:{value!r}"
    if isinstance(value, tuple):
        items = [_fingerprint(v) for v in value]
        return None if None in items else f"tuple({','.join(items)})"  # type: ignore[arg-type]
    if isinstance(value, _CODE_TYPES) or type(value).__name__ in _CODE_TYPE_NAMES:
        name = getattr(value, "__qualname__", None) or getattr(value, "__name__", None)
        owner = getattr(value, "__module__", None) or type(getattr(value, "__self__", None))
        # Two functions of one name (lambdas, a factory's) differ in their code, if at all.
        code = getattr(getattr(value, "__func__", value), "__code__", None)
        digest = _code_digest(code) if isinstance(code, types.CodeType) else ""
        return None if name is None else f"code:{type(value).__name__}:{owner}:{name}:{digest}"
    return None


def _code_digest(code: types.CodeType) -> str:
    """A short digest of a code object's bytecode, names and constants (nested code too)."""
    h = hashlib.sha256(code.co_code)
    h.update(repr(code.co_names).encode())
    for c in code.co_consts:
        if isinstance(c, types.CodeType):
            part = _code_digest(c)
        elif isinstance(c, frozenset):  # a set literal: its order follows the hash seed
            part = repr(sorted(map(repr, c)))
        else:
            part = repr(c)
        h.update(part.encode())
    return h.hexdigest()[:16]


#: How deep :func:`_method_pins` follows attributes from an argument or closure variable.
_METHOD_PIN_DEPTH = 6
#: How many objects it looks at before it gives up (the trace is then not kept on disk).
_METHOD_PIN_OBJECTS = 20000
#: ``nn.Module`` internals that hold no user objects (parameters, buffers and hooks).
_MODULE_INTERNALS = frozenset({"_parameters", "_buffers", "_non_persistent_buffers_set",
                               "_backward_pre_hooks", "_backward_hooks", "_forward_hooks",
                               "_forward_hooks_with_kwargs", "_forward_hooks_always_called",
                               "_forward_pre_hooks", "_forward_pre_hooks_with_kwargs",
                               "_state_dict_hooks", "_state_dict_pre_hooks",
                               "_load_state_dict_pre_hooks", "_load_state_dict_post_hooks",
                               "_is_full_backward_hook", "training"})


def _method_pins(roots: Mapping[str, Any], inlined: Any) -> tuple[list[Pin], bool]:
    """Per-call pins on the methods of a user's classes that a trace inlined.

    Dynamo's guard on which function a method name resolves to (``type(model).forward``)
    does not serialise, and the source pins compare a module's text, which is the same when
    a class's method is assigned at run time (``Model.forward = f2 if flag else f1``): a
    kept trace of ``f1`` then ran for ``f2``, in the same process and in later ones. So for
    every object reachable from the call's arguments and the traced function's closure
    (``roots``: expression -> value; items of tuples, lists and dicts, a bound method's
    object, a module's submodules and attributes) whose class is a user's (not torch's, the
    package's or the standard library's), each attribute of its class and base classes that
    is a function whose code the trace inlined (``inlined``: code objects) is pinned as
    ``type(obj).__mro__[i].name``, checked on every call (by identity; by fingerprint when
    the object is another one). Returns the pins and whether every reachable object was
    looked at (at most :data:`_METHOD_PIN_OBJECTS`, :data:`_METHOD_PIN_DEPTH` deep).
    """
    pins: list[Pin] = []
    visited: set[int] = set()
    complete = True

    def class_pins(obj: Any, expr: str) -> None:
        for i, cls in enumerate(type(obj).__mro__):
            if _own_module(str(getattr(cls, "__module__", ""))):
                continue
            for name, attr in vars(cls).items():
                func = attr.__func__ if isinstance(attr, (staticmethod, classmethod)) else attr
                if (not name.isidentifier() or not isinstance(func, types.FunctionType)
                        or func.__code__ not in inlined):
                    continue
                at = f"type({expr}).__mro__[{i}].{name}"
                if isinstance(attr, classmethod):
                    at += ".__func__"  # a bound method is a new object at every access
                fp = _fingerprint(func)
                if fp is not None:
                    pins.append((at, fp, True))

    def visit(value: Any, expr: str, depth: int) -> None:
        nonlocal complete
        if isinstance(value, (Tensor, *_PLAIN_TYPES, type, types.ModuleType, enum.Enum)):
            return
        if id(value) in visited:
            return
        if depth > _METHOD_PIN_DEPTH or len(visited) >= _METHOD_PIN_OBJECTS:
            complete = False
            return
        visited.add(id(value))
        if isinstance(value, types.FunctionType):
            # A held function's closure can hold a user's object (a helper it calls).
            for i, cell in enumerate(value.__closure__ or ()):
                try:
                    item = cell.cell_contents
                except ValueError:  # an empty cell
                    continue
                visit(item, f"{expr}.__closure__[{i}].cell_contents", depth + 1)
            return
        if isinstance(value, (tuple, list)):
            for i, item in enumerate(value):
                visit(item, f"{expr}[{i}]", depth + 1)
            return
        if isinstance(value, dict):
            for key, item in value.items():
                if isinstance(key, (str, int)):
                    visit(item, f"{expr}[{key!r}]", depth + 1)
            return
        if isinstance(value, types.MethodType):
            visit(value.__self__, f"{expr}.__self__", depth + 1)
            return
        owner = _owner_root(type(value))
        user = not _own_module(owner)
        if user:
            class_pins(value, expr)
        if isinstance(value, nn.Module):
            for name, sub in value._modules.items():
                if sub is not None:
                    visit(sub, f"{expr}._modules[{name!r}]", depth + 1)
        elif not user:
            return  # torch's, the standard library's or the package's own objects
        if owner == "torch" or owner in sys.stdlib_module_names:
            return  # a torch container module: its submodules only
        attrs = getattr(value, "__dict__", None)
        if isinstance(attrs, dict):
            for name, item in attrs.items():
                if (isinstance(name, str) and name.isidentifier()
                        and name not in _MODULE_INTERNALS and name != "_modules"):
                    visit(item, f"{expr}.{name}", depth + 1)
        for cls in type(value).__mro__:  # attributes kept in __slots__
            slots = vars(cls).get("__slots__", ())
            for name in (slots,) if isinstance(slots, str) else slots:
                if isinstance(name, str) and name.isidentifier() and name != "__dict__":
                    try:
                        item = getattr(value, name)
                    except AttributeError:  # an empty slot
                        continue
                    visit(item, f"{expr}.{name}", depth + 1)

    for expr, value in roots.items():
        visit(value, expr, 0)
    return list(dict.fromkeys(pins)), complete


class _Scope:
    """The ``G`` of a guard's expression: the traced function's globals, where Dynamo puts its
    module aliases (``__import_mymodel``); an alias not there (a trace loaded in another
    process) is the module it names."""

    __slots__ = ("globals",)

    def __init__(self, scope: Mapping[str, Any]) -> None:
        self.globals = scope

    def __getitem__(self, key: str) -> Any:
        try:
            return self.globals[key]
        except KeyError:
            if not key.startswith("__import_"):
                raise
            return importlib.import_module(key[len("__import_"):].replace("_dot_", "."))


#: A pin: a guard's expression (over ``G``, the call's ``args`` and the closure), the
#: fingerprint of its value when traced, and whether it is checked on every call (its guard
#: is one torch drops from ahead-of-time traces) or only when a kept trace is loaded.
Pin = tuple[str, str, bool]


class _Reads:
    """What :func:`_filter_guards` found while one trace was made: what a kept trace could
    not check (``unchecked``), what it compares (``pins``), and whether the filter ran at all
    (a torch that ignores ``guard_filter_fn`` says nothing of what the trace read)."""

    __slots__ = ("pins", "ran", "unchecked")

    def __init__(self) -> None:
        self.unchecked: list[str] = []
        self.pins: list[Pin] = []
        self.ran = False

    def clear(self) -> None:
        """Forget a trace that was restarted."""
        self.unchecked.clear()
        self.pins.clear()
        self.ran = False


def _eval(expression: Any, scope: _Scope, local: Mapping[str, Any]) -> Any:
    """A guard expression's value now (an error where what the trace read is gone)."""
    return eval(expression, {"G": scope, "__builtins__": builtins}, local)  # noqa: S307 - Dynamo's


def _holding(pins: list[Pin], scope: _Scope, local: Mapping[str, Any]) -> list[Pin]:
    """The pins whose expression still has its traced value; one that cannot be evaluated
    does not hold."""
    out = []
    for pin in pins:
        try:
            value = _eval(pin[0], scope, local)
        except Exception:  # noqa: BLE001 - what the trace read is gone
            continue
        if _fingerprint(value) == pin[1]:
            out.append(pin)
    return out


def _filter_entry(scope: Mapping[str, Any], e: Any, reads: _Reads) -> bool:
    """One guard of :func:`_filter_guards`: whether it is kept; what a kept trace could not
    check goes to ``reads.unchecked``, what it compares to ``reads.pins``."""
    from torch._dynamo.source import NumpyTensorSource, get_global_source_name

    serialisable = not any(t in _UNSERIALISABLE_GUARDS
                           for t in (e.guard_type, *e.derived_guard_types))
    if not e.is_global:
        kept = e.guard_type not in _UNSERIALISABLE_GUARDS  # torch's default
        fp = _fingerprint(e.value) if e.has_value else None
        if fp is not None and kept and (e.guard_type in _CONSTANT_GUARDS
                                        or fp.startswith(("code:", "enum:"))):
            # A loaded trace reads the value again from the live object: from a class, the
            # value at load time (a class attribute, ``self.cfg = SomeClass``).
            reads.pins.append((e.name, fp, False))
        elif (fp is not None and not kept and not e.name.isidentifier()
              and fp.startswith(("code:", "enum:"))
              and _owner_root(e.value) != _PACKAGE):
            # Dropped by torch: an enum member, function or class held by an argument or its
            # class (``self.mode = Mode.A``, ``self.act = f``, ``ACT = torch.tanh``), torch's
            # and the standard library's too (``self.act = F.gelu``, ``self.act_cls =
            # nn.Tanh``, ``nn.TransformerEncoderLayer(activation=...)``); not the package's
            # own (the controllers' methods: fixed by the package's sources, in every kept
            # trace's key), nor the traced function's closure itself (``fn``, pinned at load
            # in Precompiled._trace).
            reads.pins.append((e.name, fp, True))
        return kept
    source = e.orig_guard.originating_source
    base = scope.get(get_global_source_name(source) or "")
    if ((base is not None and not isinstance(base, types.ModuleType))
            or any(_own_module(m.__name__) for m in _modules_on_path(base, source))
            or (e.has_value and isinstance(e.value, types.ModuleType))):
        return False  # torch's default: settings, constants and modules
    fp = _fingerprint(e.value) if e.has_value else None
    # Code keeps torch's default (its guards may not pickle); its pin checks it on every call.
    # A numpy array global is a graph input like a tensor, but torch 2.13 fails to build the
    # guard of its conversion twice (the trace would fall back to plain torch.compile).
    kept = (serialisable and not isinstance(source, NumpyTensorSource)
            and not (fp or "").startswith("code:"))
    if fp is None:
        if e.has_value or kept:
            reads.unchecked.append(e.name)
    else:
        reads.pins.append((e.name, fp, not kept))
    return kept


def _filter_guards(scope: Mapping[str, Any], reads: _Reads, entries: Any) -> list[bool]:
    """Dynamo's ``guard_filter_fn`` for an ahead-of-time trace (``Precompiled._trace``).

    torch's default drops every guard on a global, and a loaded trace rebuilds the rest from
    live objects: a trace that read a user's module-level value (``GAIN = 2.0`` beside the
    model), a global naming a function (``ACT = torch.tanh``) or an attribute of a model's
    class ran with what it had read when traced after that changed, in the same process and
    in every later one. Here a guard on a user's global is kept where it serialises, and each
    such read, and each constant, function or enum member an argument or its class holds,
    is *pinned*: its expression and the fingerprint of its value (:func:`_fingerprint`) are
    kept with the trace and compared when it is loaded, and on every call where torch keeps
    no guard (a user's functions, classes and enum members). A value without a fingerprint
    (a tensor, a list, a module instance) goes to ``reads.unchecked``: such a trace is never kept
    on disk. The rest is torch's default: no guard of a type that does not serialise, none
    on torch's, the package's or the standard library's globals or on modules. A guard this
    cannot read (another torch) keeps torch's default and marks the trace unchecked.

    Args:
        scope: the traced function's globals, where Dynamo puts its module aliases.
        reads: added to: what a kept trace could not check, and the pins
            ``(expression, fingerprint, every call)``.
        entries: Dynamo's ``GuardFilterEntry`` records.
    """
    keep = []
    reads.ran = True
    for e in entries:
        try:
            keep.append(_filter_entry(scope, e, reads))
        except Exception as err:  # noqa: BLE001 - another torch: its default, not kept
            reads.unchecked.append(f"guard filter: {type(err).__name__}")
            keep.append(not getattr(e, "is_global", True)
                        and getattr(e, "guard_type", None) not in _UNSERIALISABLE_GUARDS)
    return keep


class _Entry:
    """One ahead-of-time traced graph: its guards, closure locals and forward callables:
    ``fn`` (Dynamo's function) and, after the first call, ``direct``
    (:func:`.direct_call.direct_function`'s version of it) where that applies."""

    __slots__ = ("aot", "check", "closure", "direct", "fn", "fresh", "keep", "live",
                 "live_fingerprints", "live_values", "pins", "scope")

    def __init__(self, aot: Any, closure: dict[str, Any], scope: Mapping[str, Any],
                 keep: bool = True, pins: list[Pin] | tuple[Pin, ...] = ()) -> None:
        self.aot = aot
        # False: the trace depends on what a kept trace cannot check in a later process
        # (``Precompiled._trace``), so it is used in this process only and never saved.
        self.keep = keep
        # What the trace read that its guards do not check after a load (_filter_guards).
        self.pins = list(pins)
        self.scope = _Scope(scope)
        # The per-call pins as one function of the call's arguments (the closure bound as
        # defaults: an eval with fresh dicts per call cost ~1 us), and the objects it must
        # give (set by bind()).
        every = [e for e, _, live in self.pins if live]
        self.live: Callable[[tuple[Any, ...]], tuple[Any, ...]] | None = None
        if every:
            names = [n for n in closure if n.isidentifier() and n != "args"]
            params = "".join(f", {n}=__closure[{n!r}]" for n in names)
            self.live = eval(  # noqa: S307 - Dynamo's guard expressions, as in _eval
                f"lambda args{params}: ({', '.join(every)},)",
                {"G": self.scope, "__builtins__": builtins, "__closure": closure})
        self.live_values: tuple[Any, ...] = ()
        self.live_fingerprints = [fp for _, fp, live in self.pins if live]
        manager = aot._artifacts.guard_manager
        # The root's own check: the wrapper's method is one more Python call per step.
        root = getattr(manager, "root", None)
        self.check = getattr(root, "check", None) or manager.check
        self.closure = closure
        self.fn = aot.fn
        self.direct: Callable[..., Any] | None = None
        self.fresh = True  # not called yet

    def matches(self, args: tuple[Any, ...]) -> bool:
        local = dict(self.closure)
        local["args"] = args
        if not self.check(local):
            return False
        if self.live is None:
            return True
        try:  # the same objects as when traced or loaded: identity
            now = self.live(args)
        except Exception:  # noqa: BLE001 - what the trace read is gone
            return False
        if len(now) == len(self.live_values) and all(map(operator.is_, now, self.live_values)):
            return True
        # Another object (a model built again each step): the same fingerprint (a function
        # of the same code; its closure's values are guarded on their own) is the same read.
        if [_fingerprint(v) for v in now] != self.live_fingerprints:
            return False
        self.live_values = tuple(now)
        return True

    def holding(self, args: tuple[Any, ...]) -> list[Pin]:
        """The pins that still hold on ``args`` (all of them: the trace may be used)."""
        return _holding(self.pins, self.scope, {**self.closure, "args": args})

    def bind(self, args: tuple[Any, ...]) -> None:
        """Take the per-call pins' objects from ``args`` (after :meth:`holding` said they
        have their traced fingerprints)."""
        if self.live is not None:
            self.live_values = tuple(self.live(args))


def _inductor_settings() -> str:
    """Digest of inductor's global settings: a kept trace holds code generated under them, so
    a changed setting (``TORCHINDUCTOR_*`` variables, ``torch._inductor.config``) must trace
    again rather than load code made without it (seen: ``TORCHINDUCTOR_CPP_USE_DECOMPOSE_TANH``
    had no effect on a graph traced before)."""
    from torch._inductor import config as inductor_config

    try:
        settings = inductor_config.save_config_portable()
    except Exception:  # noqa: BLE001 - an unreadable setting: never reuse a trace
        return os.urandom(16).hex()
    return hashlib.sha256(repr(sorted(settings.items())).encode()).hexdigest()


class Precompiled:
    """``own(*args)`` traced ahead of time per call signature, the traces kept on disk.

    Each new signature (input shapes, dtypes, strides, grad mode, thread count, the modules'
    types and attributes: whatever Dynamo's guards check) is traced once with
    ``torch.compile(own, fullgraph=True, dynamic=False, **options).aot_compile`` and saved
    under :func:`precompile_cache_dir`; a later process loads that file (tens of
    milliseconds) instead of retracing (seconds per graph on small machines). A call checks
    the guards of the graphs traced so far (~3 µs each, most recent first) and runs the
    first that matches, without Dynamo's frame evaluation (~30-50 µs less per call) and,
    after that graph's first call, straight into inductor's code where that is the same call
    (``direct``; ~16 µs less again at the smallest MPPI step).

    A kept trace is used only when its torch and Python versions and CPU capability match,
    the package's sources and those of every module it inlined code from are unchanged, and
    its guards pass on the call's inputs; otherwise the function is traced again and the file
    replaced. Failures to trace (graph breaks, unsupported code) raise, so that
    :class:`CompiledFunction` falls back to plain ``torch.compile``; failures to read or
    write the cache folder only cost the retrace.

    Args:
        own: a function ``own(*args)`` with its own code object (:func:`with_own_code`),
            whose closure holds ``fn`` and ``kwargs``.
        options: ``torch.compile`` keyword arguments (``options``, ``mode``), and
            ``stack_buffers: True`` to trace with :func:`.stack_buffers.stack_buffers_codegen`.
        name: used in the file names.
        max_entries: traces per instance before giving up (raises, like a recompile limit).
        direct: after a graph's first call, call it straight into inductor's code where
            :func:`.direct_call.direct_function` applies (the same graph and outputs,
            ``docs/method.md`` §5, direct calls); ``False``: always through Dynamo's function
            (for A/B runs of ``eval/bench_mppi.py --direct-ab``).
    """

    def __init__(self, own: Callable[..., Any], options: Mapping[str, Any], name: str,
                 max_entries: int = 16, direct: bool = True) -> None:
        self.own = own
        self.direct = direct
        self.options = dict(options)
        # Stack buffers (compile_candidates): inductor's wrapper swapped for the trace.
        self.stack_buffers = bool(self.options.pop("stack_buffers", False))
        self.name = "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
        self.max_entries = max_entries
        self._closure = closure_vars(own)
        self.entries: list[_Entry] = []
        self.loaded = 0  # traces read from disk (for tests and benchmarks)
        self._paths: set[Path] = set()  # the files this instance's graphs are kept in
        self.traced = 0  # traces made in this process

    def __getstate__(self) -> dict[str, Any]:
        """Without the traced graphs (guard managers do not pickle): what a pickled owner
        (a controller in a saved trace's guard state) needs is the function, not its graphs."""
        return {**self.__dict__, "entries": [], "_paths": set()}

    def __call__(self, *args: Any) -> Any:
        """Run the first traced graph whose guards pass, tracing (or loading) a new one."""
        entries = self.entries
        for i, entry in enumerate(entries):
            if entry.matches(args):
                if i:
                    entries.insert(0, entries.pop(i))
                direct = entry.direct
                if direct is not None and not _profiler._is_profiler_enabled:
                    try:
                        return direct(*args)
                    except Exception:  # noqa: BLE001 - never expected: Dynamo's path decides
                        entry.direct = None
                return self._run(entry, args)
        entry = self._entry(args)
        entries.insert(0, entry)
        return self._run(entry, args)

    def _run(self, entry: _Entry, args: tuple[Any, ...]) -> Any:
        """Dynamo's function (with the profiler on, and for the first call, after which the
        direct call is made where it applies: ``docs/method.md`` §5, direct calls). A direct
        call that raises is never made again for that graph; the call is rerun this way,
        which raises the error if it is the caller's (a graph that draws random numbers
        would then draw twice; the controllers' graphs draw none)."""
        out = entry.fn(*args)
        if entry.fresh:
            entry.fresh = False
            if self.direct:
                try:
                    entry.direct = direct_function(entry.fn)
                except Exception:  # noqa: BLE001 - an unreadable wrapper: the full path
                    entry.direct = None
        return out

    def _key(self, args: tuple[Any, ...], package: bool = True) -> str:
        """What the trace is specialised on; ``package=False`` leaves out the package's
        sources (the name of the graph in inductor's caches, see :meth:`_trace`)."""
        from torch.backends import cpu as backends_cpu

        h = hashlib.sha256()
        for part in (
            torch.__version__, sys.version, platform.machine(),
            backends_cpu.get_cpu_capability(), str(torch.get_num_threads()),
            str(torch.is_grad_enabled()), str(torch.is_inference_mode_enabled()),
            _package_hash() if package else "", self.name,
            repr(sorted(self.options.items())), _inductor_settings(),
            _describe(self._closure), _describe(args),
        ):
            h.update(part.encode())
            h.update(b"\0")
        return h.hexdigest()[:40]

    def _entry(self, args: tuple[Any, ...]) -> _Entry:
        if len(self.entries) >= self.max_entries:
            raise RuntimeError(f"{self.name}: more than {self.max_entries} traced signatures")
        try:
            folder: Path | None = precompile_cache_dir()
            name = f"{self.name}-{_package_hash()[:12]}-{self._key(args)}.bin"
            path = folder / name  # type: ignore[operator]
        except Exception:  # noqa: BLE001 - no cache folder: trace without keeping it
            folder = path = None
        if folder is not None:
            _prime_vec_isa(folder)
        # A file this instance already holds a graph from is not read again: that graph's
        # guards have just failed, and the file's, rebuilt from live objects, could pass on
        # what changed (a class attribute) and run the old graph.
        if path is not None and path not in self._paths and path.is_file():
            entry = self._load(path, args)
            if entry is not None:
                self.loaded += 1
                self._paths.add(path)
                return entry
        entry = self._trace(args)
        self.traced += 1
        if path is not None:
            self._paths.add(path)
            if entry.keep:
                self._save(entry, path)
        return entry

    def _trace(self, args: tuple[Any, ...]) -> _Entry:
        from unittest import mock

        from torch._dynamo import output_graph
        from torch._dynamo.symbolic_convert import TensorifyState

        try:
            from torch._dynamo import package as dynamo_package

            source_info: Any = dynamo_package.SourceInfo
        except (ImportError, AttributeError):  # another torch: no way to see what has no source
            source_info = None

        # Dynamo names each graph "__compiled_fn_<process counter>_<uuid4>", and AOTAutograd's
        # cache key holds that name: every ahead-of-time trace missed inductor's cache, which
        # lowered and generated the code of all kernels again (~37 s per controller graph on
        # the 2-core VM, ~5 min for tuned.yaml after any edit of the package). A name fixed by
        # what the graph is specialised on, and by how many graphs of that kind this process
        # made before (names must stay unique in a process), lets an unchanged graph hit.
        # The graph itself is part of the key, so a changed graph never does.
        kind = self._key(args, package=False)[:24]
        unique_id = output_graph.unique_id

        def stable_unique_id(name: str, with_uuid: bool = False) -> str:
            if name != "__compiled_fn":
                return unique_id(name, with_uuid)
            # Dynamo installs the graph under this name in this module's globals (the traced
            # wrapper's): a retried trace, or another graph of the same kind, takes the next.
            n = _GRAPH_NAMES.get(kind, 0)
            while f"__compiled_fn_{kind}_{n}" in globals():
                n += 1
            _GRAPH_NAMES[kind] = n + 1
            return f"__compiled_fn_{kind}_{n}"

        # What a kept trace could not check in a later process (docs/method.md §5, compile
        # cache): code with no source module to compare, and the user's globals.
        reads = _Reads()
        options = dict(self.options)
        guards = {"guard_filter_fn": functools.partial(_filter_guards, self.own.__globals__,
                                                       reads)}
        if "mode" in options:  # torch.compile takes a mode or options, not both
            options = _with_inductor_options(options, guards)
        else:
            options["options"] = {**options.get("options", {}), **guards}
        compiled: Any = torch.compile(self.own, fullgraph=True, dynamic=False, **options)
        add_code = getattr(source_info, "add_code", None)
        seen: dict[types.CodeType, bool] = {}  # code -> has a module

        def add_checked_code(info: Any, code: types.CodeType) -> None:
            # Dynamo records the source of a module for each code a trace inlined, and skips
            # code with no module (a class made by exec(), a notebook cell; the methods that
            # dataclasses and namedtuple generate): nothing would then tell a later process's
            # redefinition from this one.
            if code not in seen:
                seen[code] = inspect.getmodule(code) is not None
            add_code(info, code)  # type: ignore[misc]

        try:
            # faster_codegen: inductor's per-operation code generation costs, repaired for
            # the trace (compile_time.py; the same generated code).
            with warnings.catch_warnings(), faster_codegen(), \
                    mock.patch.object(output_graph, "unique_id", stable_unique_id), \
                    (mock.patch.object(source_info, "add_code", add_checked_code)
                     if add_code is not None else nullcontext()), \
                    (stack_buffers_codegen() if self.stack_buffers else nullcontext()):
                # torch 2.13's ahead-of-time path imports a module that uses the deprecated
                # torch.jit.script_method: not the caller's concern.
                warnings.filterwarnings("ignore", category=DeprecationWarning,
                                        module=r"torch\.jit")
                # A 0-d float64 buffer (a cost weight) is first traced as a symbolic float;
                # plain torch.compile then restarts with it specialised, aot_compile raises
                # the restart instead: trace again with the specialisation it recorded.
                for attempt in range(4):
                    reads.clear()
                    try:
                        aot = compiled.aot_compile((args, {}))
                        break
                    except Exception as err:
                        if (type(err).__name__ != "TensorifyScalarRestartAnalysis"
                                or attempt == 3):
                            raise
        finally:
            TensorifyState.clear()
        unchecked = list(reads.unchecked)
        if not reads.ran:  # a torch that ignores guard_filter_fn: what the trace read is unknown
            unchecked.append("guards unfiltered")
        if add_code is None:
            unchecked.append("inlined sources")
        unchecked.extend(f"source of {c.co_qualname}" for c, has in seen.items() if not has)
        # The methods of a user's classes that the trace inlined (_method_pins).
        roots = {**{k: v for k, v in self._closure.items() if k.isidentifier()}, "args": args}
        methods, complete = _method_pins(roots, seen)
        if not complete:
            unchecked.append("too many objects to look up their methods")
        # The traced function itself: its name is in the file's key, its code is not (two
        # lambdas of one name, a factory's functions), and its guard does not serialise.
        own = [(name, fp, False) for name, fp in
               ((n, _fingerprint(v)) for n, v in self._closure.items() if n.isidentifier())
               if fp is not None and fp.startswith("code:")]
        pins = list(dict.fromkeys(reads.pins + own + methods))
        entry: _Entry | None
        try:
            entry = _Entry(aot, self._closure, self.own.__globals__, pins=pins)
            holding = entry.holding(args)
        except Exception:  # noqa: BLE001 - an expression that does not compile
            entry, holding = None, []
        if entry is None or len(holding) < len(pins):
            # A pin that does not hold on the very call it was traced for (an expression this
            # cannot evaluate) would fail every call: the trace goes without it, never kept.
            unchecked.append("a pin that does not hold")
            entry = _Entry(aot, self._closure, self.own.__globals__, pins=holding)
        entry.bind(args)
        entry.keep = not unchecked
        return entry

    def _load(self, path: Path, args: tuple[Any, ...]) -> _Entry | None:
        try:
            from torch._guards import TracingContext, tracing

            # Unpickling a guard state that names an imported module installs a guard into
            # the current trace (torch 2.13); a throwaway context takes it (the same guard
            # is rebuilt from the state).
            data = path.read_bytes()
            if not data.startswith(_PIN_MAGIC):
                return None
            head, _, data = data[len(_PIN_MAGIC):].partition(b"\n")
            pins = [(str(e), str(fp), bool(every)) for e, fp, every in json.loads(head)]
            with io.BytesIO(data) as fh, tracing(TracingContext(None)):
                aot: Any = torch.compiler.load_compiled_function(
                    fh, external_data=self._closure)
            if not _sources_unchanged(aot.source_info().inlined_sources):
                return None
            entry = _Entry(aot, self._closure, self.own.__globals__, pins=pins)
            if len(entry.holding(args)) < len(pins):
                return None
            entry.bind(args)
            return entry if entry.matches(args) else None
        except Exception:  # noqa: BLE001 - a stale or unreadable trace is traced again
            return None

    def _save(self, entry: _Entry, path: Path) -> None:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            data = type(entry.aot).serialize(entry.aot, self._closure).serialized_data
            # The pins first (one JSON line): what the guards of the loaded trace do not check.
            head = _PIN_MAGIC + json.dumps(entry.pins).encode() + b"\n"
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            tmp.write_bytes(head + data)
            os.replace(tmp, path)
        except Exception:  # noqa: BLE001 - not kept: the next process traces again
            return
        self._prune(path)

    def _prune(self, path: Path) -> None:
        """Delete this function's traces made from other package sources: an edit of the
        package invalidates them all, and each is ~1 MB."""
        current = _package_hash()[:12]
        try:
            for old in path.parent.glob(f"{self.name}-*.bin"):
                parts = old.stem.rsplit("-", 2)
                if len(parts) == 3 and parts[0] == self.name and parts[1] != current:
                    old.unlink(missing_ok=True)
        except OSError:
            return


def _clone(out: Any) -> Any:
    """Copies of the tensors of an output (a tensor, or a dict/tuple of tensors)."""
    if isinstance(out, Tensor):
        return out.clone()
    if isinstance(out, dict):
        return {k: _clone(v) for k, v in out.items()}
    if isinstance(out, tuple):
        return tuple(_clone(v) for v in out)
    return out


class CompiledFunction:
    """``fn(*args, **settings)``, run through ``torch.compile`` unless that fails.

    Compilation is per device type (that of the first tensor argument) with the settings of
    :func:`compile_candidates`, tried in order. A call that raises in the compiled function is
    rerun eagerly: if the eager run raises too, the error is the caller's (a bad model or
    cost) and propagates with compilation left on; otherwise the compiler is at fault, the
    next settings are tried and, when none is left, the eager function is used from then on
    with one ``RuntimeWarning``.

    Args:
        fn: the pure function of tensors to compile.
        name: owner's name, used in the warning and as the compiled function's name.
        settings: keyword arguments bound to every call (constants of the graph).
        mode: see :func:`compile_candidates`; with ``share_with`` and no mode, that
            instance's.
        fast_tanh: see :func:`compile_candidates`; ``None``: ``share_with``'s, else False.
        inline_matvec: see :func:`compile_candidates`; ``None``: ``share_with``'s, else
            False.
        inline_narrow: see :func:`compile_candidates`; ``None``: ``share_with``'s, else
            ``inline_matvec``.
        inline_short: see :func:`compile_candidates`; ``None``: ``share_with``'s (also when
            ``inline_narrow`` is given), else ``inline_narrow``.
        memory_planning: see :func:`compile_candidates`; ``None``: ``share_with``'s, else
            False.
        stack_buffers: see :func:`compile_candidates`; ``None``: ``share_with``'s, else
            False.
        tail_vectorisation: see :func:`compile_candidates`; ``None``: ``share_with``'s,
            else True.
        enabled: False runs eagerly and never compiles.
        share_with: another instance whose on/off state this one shares, so that the
            functions of one controller fall back together, with one warning.
    """

    def __init__(
        self,
        fn: Callable[..., Any],
        name: str,
        *,
        settings: Mapping[str, Any] | None = None,
        mode: str | None = None,
        fast_tanh: bool | None = None,
        inline_matvec: bool | None = None,
        inline_narrow: bool | None = None,
        inline_short: bool | None = None,
        memory_planning: bool | None = None,
        stack_buffers: bool | None = None,
        tail_vectorisation: bool | None = None,
        enabled: bool = True,
        share_with: CompiledFunction | None = None,
    ) -> None:
        self.fn = fn
        self.name = name
        self.settings = dict(settings or {})
        self.mode: str | None = (share_with.mode if share_with is not None and mode is None
                                 else mode)
        self.fast_tanh: bool = (bool(fast_tanh) if fast_tanh is not None
                                else share_with.fast_tanh if share_with is not None else False)
        self.inline_matvec: bool = (
            bool(inline_matvec) if inline_matvec is not None
            else share_with.inline_matvec if share_with is not None else False)
        self.inline_narrow: bool = (
            bool(inline_narrow) if inline_narrow is not None
            else share_with.inline_narrow if share_with is not None else self.inline_matvec)
        self.inline_short: bool = (
            bool(inline_short) if inline_short is not None
            else share_with.inline_short if share_with is not None else self.inline_narrow)
        self.memory_planning: bool = (
            bool(memory_planning) if memory_planning is not None
            else share_with.memory_planning if share_with is not None else False)
        self.stack_buffers: bool = (
            bool(stack_buffers) if stack_buffers is not None
            else share_with.stack_buffers if share_with is not None else False)
        self.tail_vectorisation: bool = (
            bool(tail_vectorisation) if tail_vectorisation is not None
            else share_with.tail_vectorisation if share_with is not None else True)
        # One mutable flag, shared with ``share_with``: True once compilation is off.
        self._off: list[bool] = share_with._off if share_with is not None else [not enabled]
        # Per device type: index of the torch.compile settings in use and the compiled fn.
        self._compiled: dict[str, tuple[int, Callable[..., Any]]] = {}
        self._device_arg = 0  # position of the first tensor argument (found on first use)

    def __getstate__(self) -> dict[str, Any]:
        """Without the compiled functions (they do not pickle; a copy compiles its own)."""
        return {**self.__dict__, "_compiled": {}}

    @property
    def failed(self) -> bool:
        """True when compilation is disabled or has failed (here or in a shared instance)."""
        return self._off[0]

    @property
    def compiled(self) -> bool:
        """True unless compilation is disabled or has failed."""
        return not self.failed

    def _compiled_for(self, device_type: str, start: int = 0) -> Callable[..., Any] | None:
        entry = self._compiled.get(device_type)
        if entry is not None and entry[0] >= start:
            return entry[1]
        candidates = compile_candidates(self.mode, device_type, self.fast_tanh,
                                        self.inline_matvec, self.inline_narrow,
                                        self.inline_short, self.memory_planning,
                                        self.stack_buffers, self.tail_vectorisation)
        if start >= len(candidates):
            return None
        own = with_own_code(self.fn, getattr(self.fn, "__name__", self.name), self.settings)
        options = dict(candidates[start])
        fn: Callable[..., Any]
        if options.pop("precompile", False):
            fn = Precompiled(own, options, f"{self.name}-{own.__name__}")
        else:
            fn = torch.compile(own, dynamic=False, **options)
        self._compiled[device_type] = (start, fn)
        return fn

    def __call__(self, *args: Any) -> Any:
        """``fn(*args, **settings)``, compiled where possible (see the class docstring)."""
        if self._off[0]:
            return self.fn(*args, **self.settings)
        # The first tensor argument gives the device; its position is remembered because a
        # search costs about a microsecond per call, which small problems notice.
        i = self._device_arg
        if i >= len(args) or not isinstance(args[i], Tensor):
            i = self._device_arg = next(j for j, a in enumerate(args) if isinstance(a, Tensor))
        device_type = args[i].device.type
        compiled = self._compiled.get(device_type)  # inline: a method call costs ~0.3 µs
        fn = compiled[1] if compiled is not None else self._compiled_for(device_type)
        while fn is not None:
            try:
                out = fn(*args)
            except Exception as err:  # noqa: BLE001 - decided by the eager rerun below
                eager = self.fn(*args, **self.settings)
                fn = self._compiled_for(device_type, self._compiled[device_type][0] + 1)
                if fn is None:
                    self._off[0] = True
                    self._compiled.clear()
                    warnings.warn(
                        f"{self.name}: torch.compile failed ({type(err).__name__}: "
                        f"{str(err)[:300]}); using the eager function from now on",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                    return eager
                continue
            if self.mode == "reduce-overhead":
                # CUDA-graph outputs live in static memory that the next replay overwrites;
                # the caller's results must outlive it.
                out = _clone(out)
            return out
        return self.fn(*args, **self.settings)


def _prime_vec_isa(folder: Path) -> None:
    """Replay inductor's SIMD checks from an earlier process instead of running them again.

    Before it loads or builds a CPU kernel, inductor checks each SIMD instruction set the
    CPU reports (and extensions such as AVX-512 bf16 or AMX): it compiles a test library and
    ``dlopen``s it in a child Python, ~140 ms per check, 1.4 s of every process on the
    project's 2-core VM. The verdict of every check is kept beside the traces, in a file
    keyed by the torch build, the Python, the C++ compiler and the CPU's flags; a later
    process fills torch's once-per-process list of usable instruction sets with those
    verdicts, and a check without a kept verdict runs as usual. A user's own
    ``cpp.vec_isa_ok``, a list already filled in this process, another architecture or any
    error leave torch to check as it always does.
    """
    import json

    try:
        from torch._inductor import config as inductor_config
        from torch._inductor import cpu_vec_isa

        if (inductor_config.cpp.vec_isa_ok is not None
                or platform.machine() not in ("x86_64", "AMD64")
                or cpu_vec_isa.valid_vec_isa_list.cache_info().currsize):
            return
        flags = sorted(cpu_vec_isa.x86_isa_checker())
        h = hashlib.sha256()
        for part in (torch.__version__, str(Path(torch.__file__).resolve()), sys.executable,
                     sys.version, os.environ.get("CXX", ""), repr(inductor_config.cpp.cxx),
                     repr(flags)):
            h.update(part.encode())
            h.update(b"\0")
        marker = folder / f"vec_isa-{h.hexdigest()[:16]}.json"
        kept: dict[str, bool] = {}
        if marker.is_file():
            kept = {str(k): bool(v) for k, v in json.loads(marker.read_text()).items()}
        new: dict[str, bool] = {}
        check = cpu_vec_isa.VecISA.check_build

        def replay(isa: Any, code: str) -> bool:
            key = (f"{isa}|{isa.build_arch_flags()}|"
                   f"{hashlib.sha256(code.encode()).hexdigest()[:16]}")
            if key in kept:
                return kept[key]
            new[key] = ok = bool(check(isa, code))
            return ok

        cpu_vec_isa.VecISA.check_build = replay  # type: ignore[method-assign,assignment]
        try:
            cpu_vec_isa.valid_vec_isa_list()
        finally:
            cpu_vec_isa.VecISA.check_build = check  # type: ignore[method-assign]
        if new:
            folder.mkdir(parents=True, exist_ok=True)
            tmp = marker.with_name(f"{marker.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps({**kept, **new}, indent=0, sort_keys=True))
            os.replace(tmp, marker)
    except Exception:  # noqa: BLE001 - torch checks as it always does
        return
