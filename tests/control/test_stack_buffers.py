"""Stack buffers (``control/stack_buffers.py``): which settings try them, that the compiled
graph puts its intermediates on the stack, and that its outputs stay the caller's (inductor's
own stack wrapper returns outputs aliasing thread-local copies that the next call
overwrites)."""

from __future__ import annotations

import threading

import pytest
import torch
from torch._dynamo.utils import counters
from torch._functorch import config as functorch_config
from torch._inductor import config as inductor_config

from i2ris_torch.control import stack_buffers
from i2ris_torch.control.base import running_sum
from i2ris_torch.control.compiled import CompiledFunction, compile_candidates
from i2ris_torch.control.stack_buffers import (
    STACK_OPTION,
    StackBuffersMarker,
    stack_buffers_codegen,
)

F64 = torch.float64


def _several_outputs(x: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """A short rollout: intermediates reused step to step, and outputs of every kind (a
    view of an intermediate, a reduction, a stack of the states, a transposed product)."""
    states = []
    for k in range(w.shape[0]):
        # Normalisations along both dims: reductions whose results are intermediate buffers.
        a = torch.softmax(x * w[k], dim=0)
        x = x + torch.softmax(a * x, dim=1) * torch.exp(-x * x)
        states.append(x)
    y = torch.tanh(x) * 2.0
    return y[:, 1:], y.sum(-1), torch.stack(states, 1), (y * x).t()


def _compile(monkeypatch, tmp_path, stack: bool = True) -> CompiledFunction:
    monkeypatch.setenv("I2RIS_TORCH_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    return CompiledFunction(_several_outputs, "StackToy", mode="auto", stack_buffers=stack)


def _call(fn: CompiledFunction, *args: torch.Tensor) -> tuple[tuple[torch.Tensor, ...], int]:
    # Caches off: a graph found in inductor's caches skips the wrapper and its count.
    with inductor_config.patch(fx_graph_cache=False), \
            functorch_config.patch(enable_autograd_cache=False), torch.no_grad():
        counters.clear()
        out = fn(*args)
        found = counters["inductor"]["stack_buffers"]
    assert fn.compiled
    return out, found


def _inputs(seed: int, rows: int = 4, cols: int = 5) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(rows, cols, generator=g, dtype=F64), torch.randn(6, cols, generator=g,
                                                                         dtype=F64)


def test_candidates_try_stack_buffers_first_only_traced_ahead_on_the_cpp_wrapper(monkeypatch):
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    first, *rest = compile_candidates("auto", "cpu", memory_planning=True, stack_buffers=True)
    assert first["stack_buffers"] and first["precompile"]
    options = first["options"]
    assert options[STACK_OPTION] and options["cpp_wrapper"] and options["memory_planning"]
    assert StackBuffersMarker() in options["post_grad_custom_pre_pass"]
    assert not any(c.get("stack_buffers") for c in rest)
    assert rest == compile_candidates("auto", "cpu", memory_planning=True)
    assert not any(c.get("stack_buffers") for c in compile_candidates(
        "auto", "cuda", stack_buffers=True))
    assert not any(c.get("stack_buffers") for c in compile_candidates(
        None, "cpu", stack_buffers=True))  # Python wrapper: no C stack
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    assert not any(c.get("stack_buffers") for c in compile_candidates(
        "auto", "cpu", stack_buffers=True))


def test_intermediates_on_the_stack_outputs_owned_by_the_caller(monkeypatch, tmp_path):
    fn = _compile(monkeypatch, tmp_path)
    x, w = _inputs(0)
    first, found = _call(fn, x, w)
    assert found > 0  # intermediates went on the stack
    assert fn._compiled["cpu"][0] == 0  # and the stack setting compiled
    kept = [t.clone() for t in first]
    for a, b in zip(first, _several_outputs(x, w), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    # A second call with other inputs (the traced graph, nothing compiled) must leave the
    # first call's outputs alone: they own their memory.
    x2, w2 = _inputs(1)
    second, _ = _call(fn, x2, w2)
    for a, b in zip(first, kept, strict=True):
        assert torch.equal(a, b)
    for a, b in zip(second, _several_outputs(x2, w2), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
        assert not any(a.data_ptr() == f.data_ptr() for f in first)


def test_same_numbers_as_without_stack_buffers(monkeypatch, tmp_path):
    x, w = _inputs(2)
    on, found = _call(_compile(monkeypatch, tmp_path / "on"), x, w)
    off, none = _call(_compile(monkeypatch, tmp_path / "off", stack=False), x, w)
    assert found > 0 and none == 0
    for a, b in zip(on, off, strict=True):
        assert torch.equal(a, b)


def test_too_large_for_the_stack_keeps_heap_buffers(monkeypatch, tmp_path):
    fn = _compile(monkeypatch, tmp_path)
    x, w = _inputs(3, rows=256, cols=256)  # 512 KiB per intermediate in float64
    out, found = _call(fn, x, w)
    assert found == 0 and fn._compiled["cpu"][0] == 0
    for a, b in zip(out, _several_outputs(x, w), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_threads_each_get_their_own_buffers(monkeypatch, tmp_path):
    fn = _compile(monkeypatch, tmp_path)
    _call(fn, *_inputs(0))
    errors: list[str] = []

    def work(seed: int) -> None:
        x, w = _inputs(seed)
        want = _several_outputs(x, w)
        kept = []  # every call's outputs, checked again after all calls of every thread
        for _ in range(50):
            with torch.no_grad():
                got = fn(x, w)
            kept.append(got)
        for got in kept:
            if not all(torch.allclose(a, b, rtol=1e-12, atol=1e-12)
                       for a, b in zip(got, want, strict=True)):
                errors.append(f"seed {seed}")
                return

    threads = [threading.Thread(target=work, args=(s,)) for s in range(10, 14)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


def test_codegen_switch_restores_inductors_wrapper():
    from torch._inductor.codegen import common

    common.init_backend_registration()
    before = common.device_codegens["cpu"]
    with stack_buffers_codegen():
        inside = common.device_codegens["cpu"].cpp_wrapper_codegen
        assert inside is not before.cpp_wrapper_codegen
        assert inside.__name__ == "StackBuffersWrapper"
    assert common.device_codegens["cpu"] is before
    with pytest.raises(KeyError), stack_buffers_codegen():
        raise KeyError("propagates")
    assert common.device_codegens["cpu"] is before


def _summed(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    y = torch.softmax(x, dim=0)
    return running_sum(torch.softmax(y * x, dim=1), 1), y.sum()


def test_running_sum_keeps_a_graph_on_the_stack(monkeypatch, tmp_path):
    """``cumsum`` would be a call of aten's kernel, which keeps every buffer on the heap."""
    monkeypatch.setenv("I2RIS_TORCH_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    fn = CompiledFunction(_summed, "StackSum", mode="auto", stack_buffers=True)
    x = _inputs(4, rows=3, cols=20)[0].float()
    (s, total), found = _call(fn, x)
    assert found > 0 and fn._compiled["cpu"][0] == 0
    # (the sums themselves are aten's bit for bit, tests/control/test_base.py; the compiled
    # softmax before them rounds differently from the eager one)
    y = torch.softmax(x, dim=0)
    torch.testing.assert_close(s, torch.cumsum(torch.softmax(y * x, dim=1), 1), rtol=1e-6,
                               atol=1e-6)


@pytest.mark.parametrize("broken", ["python check", "cxx check"])
def test_an_output_on_the_stack_fails_to_compile_and_the_next_setting_runs(
        monkeypatch, tmp_path, broken):
    """Negative controls. With the outputs no longer kept off the stack the generated code
    would return outputs aliasing thread-local copies: the Python check refuses it; with the
    bookkeeping itself broken (so the Python check passes) the C++ ``static_assert`` does. In
    both cases the graph compiles with the next setting and the outputs stay the caller's."""
    from torch._inductor.codegen.cpp_wrapper_cpu_array_ref import CppWrapperCpuArrayRef

    wrapper = stack_buffers._wrapper_class()
    if broken == "python check":
        monkeypatch.setattr(wrapper, "can_stack_allocate_buffer",
                            CppWrapperCpuArrayRef.can_stack_allocate_buffer)
    else:
        monkeypatch.setattr(wrapper, "_output_storages", lambda self: set())
    fn = _compile(monkeypatch, tmp_path)
    x, w = _inputs(5)
    first, _ = _call(fn, x, w)
    assert fn._compiled["cpu"][0] > 0  # the stack setting failed, the next one runs
    kept = [t.clone() for t in first]
    _call(fn, *_inputs(6))
    for a, b, want in zip(first, kept, _several_outputs(x, w), strict=True):
        assert torch.equal(a, b)
        torch.testing.assert_close(a, want, rtol=1e-12, atol=1e-12)
