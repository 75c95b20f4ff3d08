"""The code generation repairs of ``control/compile_time.py``: same code, restored, opt-out."""

from __future__ import annotations

import warnings

import sympy
import torch
from torch._inductor import config as inductor_config
from torch._inductor import dtype_propagation, sizevars, utils
from torch._inductor.codegen import cpp
from torch._inductor.utils import run_and_get_code
from torch.utils._sympy.functions import FloorDiv, ModularIndexing
from torch.utils._sympy.value_ranges import ValueRangeError, ValueRanges

from i2ris_torch.control.compile_time import FAST_CODEGEN_ENV, faster_codegen


def _rbf_rollout(x: torch.Tensor, u: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    # An RBF rollout like the controllers' graphs: reused constants, a reduction, a recursion.
    out = []
    for k in range(u.shape[1]):
        phi = torch.exp(-((x.unsqueeze(-1) * 0.5 - 0.25) ** 2 + (u[:, k, :, None] - 0.1) ** 2))
        x = x + (phi * w).sum(-1) * u[:, k]
        out.append(torch.clamp(x, -3.5, 3.5))
    return torch.stack(out, 1)


def _generated_code(fast: bool) -> list[str]:
    torch._dynamo.reset()
    g = torch.Generator().manual_seed(0)
    args = (torch.randn(4, 2, generator=g), torch.randn(4, 5, 2, generator=g),
            torch.randn(2, 10, generator=g))
    fn = torch.compile(_rbf_rollout, fullgraph=True, dynamic=False)
    with inductor_config.patch(force_disable_caches=True), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "dynamo_pgo force disabled": the point here
        if fast:
            with faster_codegen():
                _, code = run_and_get_code(fn, *args)
        else:
            _, code = run_and_get_code(fn, *args)
    torch._dynamo.reset()
    # The first line numbers the graphs of the process ("# AOT ID: ['0_inference']").
    return [c.split("\n", 1)[1] if c.startswith("# AOT ID") else c for c in code]


def test_the_generated_code_is_the_same_with_the_repairs():
    plain = _generated_code(False)
    assert plain and "exp" in plain[0]
    assert _generated_code(True) == plain


def test_the_patched_methods_are_restored_and_active_only_inside():
    init = vars(dtype_propagation.DtypePropagationOpsHandler)["__init__"]
    inter = vars(ValueRanges)["__and__"]
    stride = sizevars.stride_at_vec_range
    with faster_codegen():
        assert vars(dtype_propagation.DtypePropagationOpsHandler)["__init__"] is not init
        assert vars(ValueRanges)["__and__"] is not inter
        assert sizevars.stride_at_vec_range is not stride
        assert cpp.stride_at_vec_range is sizevars.stride_at_vec_range
    assert vars(dtype_propagation.DtypePropagationOpsHandler)["__init__"] is init
    assert vars(ValueRanges)["__and__"] is inter
    assert sizevars.stride_at_vec_range is stride and cpp.stride_at_vec_range is stride


def test_strides_are_unchanged():
    """The stride repair answers polynomial indices itself and must give torch's own result,
    of the same sympy type, for the kinds of index the C++ code generator asks about."""
    x0, x1, x2 = (sympy.Symbol(f"x{i}", integer=True, nonnegative=True) for i in range(3))
    indices = [
        x1, 15 * x0 + x1 + 3, 150 * x2 + 15 * x1 + x0, 2 * x1 - 7, sympy.Integer(4), x0 * x1,
        x1 ** 2 + x0, FloorDiv(x1, 16), FloorDiv(x1, 3) + 2 * x0, ModularIndexing(x1, 1, 32),
        ModularIndexing(x1, 1, 10) + 20 * x0, ModularIndexing(x1, 16, 4) + x0,
        FloorDiv(15 * x1 + x0, 8), sympy.Max(x1, 3) + x0,
    ]
    original = sizevars.stride_at_vec_range
    cases = [(index, var, *vec) for index in indices for var in (x0, x1, x2)
             for vec in ((), (None,), (8,), (16,))]  # () as cpp.py's two-argument call
    want = [original(*case) for case in cases]
    with faster_codegen():
        fast = sizevars.stride_at_vec_range
        assert fast is not original
        for case, expected in zip(cases, want, strict=True):
            got = fast(*case)
            assert got == expected and type(got) is type(expected), case


def test_polynomial_strides_skip_simplify(monkeypatch):
    """The repair's point: a polynomial index with a constant stride never reaches
    ``sympy.simplify`` (torch's function runs it twice per index)."""
    x0, x1 = (sympy.Symbol(f"x{i}", integer=True, nonnegative=True) for i in range(2))
    cases = [(15 * x0 + x1 + 3, x1, 16), (15 * x0 + x1 + 3, x0, 16), (2 * x1 - 7, x1, None),
             (x0, x1, 8)]
    want = [sizevars.stride_at_vec_range(*case) for case in cases]
    assert want == [1, 15, 2, 0]

    def refuse(*args, **kwargs):
        raise AssertionError("sympy.simplify was called")

    # torch's own results are cached: forget them, or its function would not simplify either.
    for cached in (sizevars.stride_at_vec_range, sizevars.simplify_index_in_vec_range,
                   sizevars.stride_at):
        cached.cache_clear()
    with faster_codegen():
        monkeypatch.setattr(sympy, "simplify", refuse)
        got = [sizevars.stride_at_vec_range(*case) for case in cases]
        monkeypatch.undo()
    assert got == want


def test_the_off_switch_leaves_torch_alone(monkeypatch):
    monkeypatch.setenv(FAST_CODEGEN_ENV, "0")
    inter = vars(ValueRanges)["__and__"]
    with faster_codegen():
        assert vars(ValueRanges)["__and__"] is inter


def test_range_intersection_is_unchanged():
    ranges = [
        ValueRanges(0, 5), ValueRanges(0, 5), ValueRanges(2, 9), ValueRanges(-3, 1),
        ValueRanges(sympy.Float(1.0), sympy.Float(2.0)),
        ValueRanges(sympy.Float(1.0), sympy.Float(2.0)),
        ValueRanges(sympy.Float(0.5), sympy.oo), ValueRanges(-sympy.oo, sympy.oo),
        ValueRanges.unknown(), ValueRanges.unknown_int(),
        ValueRanges(sympy.true, sympy.true), ValueRanges(sympy.false, sympy.true),
    ]
    original = vars(ValueRanges)["__and__"]
    expected = {}
    for i, a in enumerate(ranges):
        for j, b in enumerate(ranges):
            try:
                expected[i, j] = original(a, b)
            except (AssertionError, ValueRangeError) as err:  # mixed kinds or disjoint:
                expected[i, j] = type(err)  # torch refuses, so must the repair
    with faster_codegen():
        for (i, j), want in expected.items():
            try:
                got = ranges[i] & ranges[j]
            except (AssertionError, ValueRangeError) as err:
                got = type(err)
            assert got == want, (ranges[i], ranges[j])
            if isinstance(want, ValueRanges):
                assert type(got.lower) is type(want.lower)
                assert type(got.upper) is type(want.upper)


def test_a_late_dtype_rule_is_still_picked_up():
    # The handler reads inductor's op rules, which lowering.py registers on import, and
    # torch._inductor.codegen: as the first test of a process (run alone, or first on an
    # xdist worker) neither was loaded yet, and the handler raised.
    import torch._inductor.codegen.common  # noqa: F401
    import torch._inductor.lowering  # noqa: F401

    handler = dtype_propagation.DtypePropagationOpsHandler
    rules = utils.op_dtype_propagation_rules
    name = "i2ris_test_only_op"
    with faster_codegen():
        handler()
        assert not hasattr(handler(), name)
        rules[name] = next(iter(rules.values()))
        try:
            assert callable(getattr(handler(), name))
        finally:
            del rules[name]
            if name in vars(handler()):
                delattr(handler(), name)
