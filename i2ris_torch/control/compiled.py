"""``torch.compile`` with a one-time eager fallback, shared by MPPI and the gradient MPC.

A controller wraps each hot pure function in :class:`CompiledFunction`: the function is
compiled lazily per device type (``dynamic=False``: one specialised graph per input shape,
dtype and stride) and, if the compiler fails, the eager function is used from then on, with
one ``RuntimeWarning``. Compiled and eager runs give the same numbers up to rounding
(``docs/method.md`` §5, compile).
"""

from __future__ import annotations

import types
import warnings
from collections.abc import Callable, Mapping
from typing import Any

import torch
from torch import Tensor

__all__ = ["CompiledFunction", "compile_candidates", "canonical_strides", "with_own_code"]


def compile_candidates(mode: str | None, device_type: str) -> list[dict[str, Any]]:
    """``torch.compile`` keyword sets to try, best first.

    ``auto`` on CPU uses inductor's C++ wrapper: the generated graph then allocates its
    buffers in C++ instead of ~100 Python calls, about 20-30 µs less per step at M = 20 (the
    per-call overhead is what bounds small problems, ``docs/method.md`` §11). If that fails to
    build, plain inductor is tried before giving up on compilation. ``None`` is plain
    ``torch.compile`` with its defaults.

    Args:
        mode: ``"auto"``, ``None`` or a ``torch.compile`` mode (e.g. ``"reduce-overhead"``).
        device_type: ``"cpu"``, ``"cuda"``, ...

    Returns:
        keyword dicts for ``torch.compile`` (besides ``dynamic=False``).
    """
    if mode is None:
        return [{}]
    if mode == "auto":
        if device_type == "cpu":
            return [{"options": {"cpp_wrapper": True}}, {}]
        return [{}]
    return [{"mode": mode}]


def canonical_strides(t: Tensor) -> Tensor:
    """Row-major strides, also on size-1 dims (a view, no copy, when already contiguous).

    A graph compiled with ``dynamic=False`` is specialised on input strides; a ``(1, D)``
    tensor counts as contiguous whatever its first stride, and graph outputs fed back as the
    next step's input (MPPI's ``u_prev``) came with stride ``H·D`` there, which forced a
    recompile at every second step.
    """
    if not t.is_contiguous():
        return t.contiguous()
    shape = t.shape
    if 1 not in shape:  # contiguous without size-1 dims: strides are already row-major
        return t
    expected, acc = [], 1
    for size in reversed(shape):
        expected.append(acc)
        acc *= size
    expected.reverse()
    if t.stride() != tuple(expected):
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
        enabled: bool = True,
        share_with: CompiledFunction | None = None,
    ) -> None:
        self.fn = fn
        self.name = name
        self.settings = dict(settings or {})
        self.mode: str | None = (share_with.mode if share_with is not None and mode is None
                                 else mode)
        # One mutable flag, shared with ``share_with``: True once compilation is off.
        self._off: list[bool] = share_with._off if share_with is not None else [not enabled]
        # Per device type: index of the torch.compile settings in use and the compiled fn.
        self._compiled: dict[str, tuple[int, Callable[..., Any]]] = {}
        self._device_arg = 0  # position of the first tensor argument (found on first use)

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
        candidates = compile_candidates(self.mode, device_type)
        if start >= len(candidates):
            return None
        own = with_own_code(self.fn, getattr(self.fn, "__name__", self.name), self.settings)
        fn = torch.compile(own, dynamic=False, **candidates[start])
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
        fn = self._compiled_for(args[i].device.type)
        while fn is not None:
            try:
                out = fn(*args)
            except Exception as err:  # noqa: BLE001 - decided by the eager rerun below
                eager = self.fn(*args, **self.settings)
                device_type = args[i].device.type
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
