"""Three repairs of inductor's code generation time, applied only while a controller graph is
traced (``docs/method.md`` §5, code generation time).

On an empty cache a first run is mostly inductor generating the C++ of the controllers'
graphs, and three per-operation costs of torch 2.13's code generator stood out in its profiles
(cProfile of the gradient MPC's three graphs at B = 1, ``tuned.yaml``: 345 s in all for the
first two, found first):

* ``DtypePropagationOpsHandler`` is a singleton, but Python runs ``__init__`` after every
  ``__new__``, so its meta-programming (a ``setattr`` per op rule, a ``dir()`` and a set
  difference to check coverage) reran for every generated operation: 160,479 times, 48 s.
  Here it reruns only when the registry it is built from (``op_dtype_propagation_rules``,
  the one that grows after import) has changed, so a late registration is still picked up.
  The same fix was proposed upstream (pytorch/pytorch#192820).
* ``ValueRanges.__and__`` (the bounds of a common subexpression met again) builds a sympy
  ``Max`` and ``Min`` even when both ranges are the same: 184,515 times, 43 s. The
  intersection of a range with an equal one is that range, so it is returned as is.
* ``stride_at_vec_range`` (the stride of a load's or store's index along the vectorised
  loop variable, asked while choosing a kernel's tiling and writing each load) runs
  ``sympy.simplify`` twice per index, ~7 ms without the profiler, behind a 128-entry cache
  that the C++ code generator cycles through: 44,226 calls with 344 distinct arguments made
  1,073 of those computations for the MPC's three B = 1 graphs of ``tuned.yaml`` (23.6 s of
  213 s under cProfile; a later profile). An index that is a polynomial (no ``FloorDiv``,
  ``ModularIndexing`` or other function of the loop variables, 319 of the 344) whose
  difference between ``var + 1`` and ``var``, expanded, is a number has that number as its
  stride, which is what the two simplifications return for it; any other index takes
  torch's own function. Results are kept for the duration of the block.

All three give the same objects as before, so the generated code and every cache key are
unchanged (``tests/control/test_compile_time.py`` compares the generated code with and
without).
``I2RIS_TORCH_FAST_CODEGEN=0`` switches them off; with a torch whose internals differ they
are skipped, and tracing runs as torch would run it.
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Iterator
from typing import Any

__all__ = ["FAST_CODEGEN_ENV", "faster_codegen"]

#: Environment variable: ``0`` traces without the repairs of :func:`faster_codegen`.
FAST_CODEGEN_ENV = "I2RIS_TORCH_FAST_CODEGEN"


def _dtype_handler_init(cls: Any, rules: dict[str, Any]) -> Any:
    """``__init__`` for inductor's dtype-propagation singleton that reruns the original only
    when ``rules`` differ from those it last ran with."""
    original = cls.__init__
    seen: dict[str, Any] | None = None  # the rules of the last run; None before the first

    def init(self: Any) -> None:
        nonlocal seen
        # Dict equality compares values by identity first: ~µs, not the ~0.3 ms it saves.
        if seen is not None and rules == seen:
            return
        original(self)
        seen = dict(rules)

    return init


def _ranges_and(original: Any) -> Any:
    """``ValueRanges.__and__`` that returns ``self`` for an equal range (``Max(a, a) = a``).

    Equal means equal fields and bounds of the same sympy types: ``Float(1.0)`` and
    ``Integer(1)`` are unequal in sympy, but their ``Max`` would pick one of them."""

    def intersect(self: Any, other: Any) -> Any:
        if other is self or (type(other) is type(self)
                             and type(other.lower) is type(self.lower)
                             and type(other.upper) is type(self.upper)
                             and other == self):
            return self
        return original(self, other)

    return intersect


def _stride_at_vec_range(original: Any) -> Any:
    """``stride_at_vec_range`` that answers a polynomial index with a constant stride without
    ``sympy.simplify``, and keeps every result (module docstring)."""
    import sympy
    from torch._inductor.utils import sympy_subs

    @functools.cache
    def stride(index: Any, var: Any, vec_length: int | None = None) -> Any:
        # is_polynomial() is falsy for FloorDiv, ModularIndexing and every other function of
        # a free symbol: those keep torch's rewriting of the vectorised range.
        if isinstance(index, sympy.Expr) and index.is_polynomial():
            step = sympy.expand(sympy_subs(index, {var: var + 1}) - index)
            if step.is_Number:
                return step
        return original(index, var, vec_length)

    return stride


@contextlib.contextmanager
def faster_codegen() -> Iterator[None]:
    """Apply the three repairs of the module docstring for the duration of the block (nothing
    with ``I2RIS_TORCH_FAST_CODEGEN=0`` or where torch's internals are not the expected
    ones). Not thread-safe, like inductor's own compilation."""
    if os.environ.get(FAST_CODEGEN_ENV, "1") == "0":
        yield
        return
    patches: list[tuple[Any, str, Any]] = []
    try:
        from torch._inductor import dtype_propagation, utils
        from torch.utils._sympy import value_ranges

        handler = dtype_propagation.DtypePropagationOpsHandler
        rules = utils.op_dtype_propagation_rules
        if "_instance" in vars(handler) and "__init__" in vars(handler) and isinstance(rules,
                                                                                      dict):
            patches.append((handler, "__init__", _dtype_handler_init(handler, rules)))
        ranges = value_ranges.ValueRanges
        if "__and__" in vars(ranges):
            patches.append((ranges, "__and__", _ranges_and(vars(ranges)["__and__"])))
    except Exception:  # noqa: BLE001 - another torch: trace as torch would
        patches = []
    try:  # apart from the two above: a torch without one keeps the others
        from torch._inductor import sizevars
        from torch._inductor.codegen import cpp

        strides = vars(sizevars).get("stride_at_vec_range")
        if callable(strides) and vars(cpp).get("stride_at_vec_range") is strides:
            fast = _stride_at_vec_range(strides)
            patches += [(sizevars, "stride_at_vec_range", fast),
                        (cpp, "stride_at_vec_range", fast)]
    except Exception:  # noqa: BLE001 - another torch: trace as torch would
        pass
    saved = [(owner, name, vars(owner)[name]) for owner, name, _ in patches]
    for owner, name, new in patches:
        setattr(owner, name, new)
    try:
        yield
    finally:
        for owner, name, old in saved:
            setattr(owner, name, old)
