"""Direct calls of kept traces (``control/direct_call.py``): the same outputs as Dynamo's
function, used only where the graph's wrappers do nothing the call needs."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from i2ris_torch.control import direct_call
from i2ris_torch.control.compiled import CompiledFunction, Precompiled


class Gain(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("w", torch.tensor([1.0, 3.0]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return 2.0 * x * self.w


def affine(m: nn.Module, x: torch.Tensor, *, k: float) -> dict[str, torch.Tensor]:
    y = m(x) + k
    return {"y": y, "first": y[:, 0], "sum": y.sum()}


def accumulate(x: torch.Tensor, acc: torch.Tensor) -> torch.Tensor:
    acc.add_(x)  # an input mutation: AOTAutograd's wrapper writes it back
    return acc * 2.0


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("I2RIS_TORCH_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    return tmp_path


def _entry(fn: CompiledFunction):
    impl = fn._compiled["cpu"][1]
    assert isinstance(impl, Precompiled)
    return impl.entries[0]


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(
        torch.equal(a[k], b[k]) and a[k].stride() == b[k].stride() for k in a)


def test_traced_and_loaded_graphs_are_called_directly_with_the_same_outputs(cache):
    m, x = Gain(), torch.arange(8.0).reshape(4, 2)
    fn = CompiledFunction(affine, "Direct", settings={"k": 1.0})
    first = fn(m, x)  # traced in this process: Dynamo's function, then the direct one
    entry = _entry(fn)
    assert entry.direct is not None
    assert _same(fn(m, x), first) and _same(first, affine(m, x, k=1.0))
    assert _same(entry.direct(m, x), entry.fn(m, x))

    loaded = CompiledFunction(affine, "Direct", settings={"k": 1.0})  # as in a new process
    m.w.mul_(10.0)  # buffers are read at every call, also by the direct call
    out = loaded(m, x)
    assert fn._compiled["cpu"][1].traced == 1 and loaded._compiled["cpu"][1].loaded == 1
    assert _entry(loaded).direct is not None
    assert _same(loaded(m, x), out) and _same(out, affine(m, x, k=1.0))


def test_a_graph_that_mutates_an_input_keeps_dynamos_function(cache):
    fn = CompiledFunction(accumulate, "DirectMutation")
    acc, x = torch.zeros(3), torch.ones(3)
    for _ in range(3):
        out = fn(x, acc)
    assert _entry(fn).direct is None
    assert torch.equal(acc, torch.full((3,), 3.0)) and torch.equal(out, 2.0 * acc)


def test_the_profiler_sees_dynamos_function(cache):
    m, x = Gain(), torch.ones(4, 2)
    fn = CompiledFunction(affine, "DirectProfiled", settings={"k": 1.0})
    expected = fn(m, x)
    entry = _entry(fn)

    def refuse(*args):
        raise AssertionError("the direct call ran under the profiler")

    entry.direct = refuse
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        out = fn(m, x)
    assert _same(out, expected)
    assert any("Pregraph bytecode" in e.name for e in prof.events())


def test_direct_calls_can_be_turned_off(cache):
    m, x = Gain(), torch.ones(4, 2)
    fn = CompiledFunction(affine, "DirectOff", settings={"k": 1.0})
    fn._compiled_for("cpu").direct = False  # type: ignore[union-attr]
    fn(m, x)
    fn(m, x)
    assert _entry(fn).direct is None


def test_anything_but_a_kept_trace_is_not_called_directly():
    assert direct_call.direct_function(len) is None
    assert direct_call.direct_function(lambda x: x) is None  # no graph in its globals


# The same controllers (and so the same graphs) as test_precompile.py's traced-ahead-of-time
# test: one worker builds them once (``--dist loadgroup``, pyproject.toml).
@pytest.mark.xdist_group("pretrained_controllers_h5")
def test_mppi_and_mpc_steps_are_the_same_with_and_without_direct_calls(monkeypatch):
    """The controllers' graphs take the direct call (MPC: its start and iteration block; its
    finish returns views of its outputs, which AOTAutograd's wrapper rebuilds), with the
    same numbers step after step."""
    from i2ris_torch.config import MPCConfig, MPPIConfig
    from i2ris_torch.control.mpc import GradientMPC
    from i2ris_torch.control.mppi import MPPI
    from i2ris_torch.models.rbf import RBFIdentifier

    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    x, target = torch.zeros(1, 2), torch.full((1, 2), 0.1)

    def run(kind: str, direct: bool):
        ident = RBFIdentifier.pretrained()
        ident.reset(1)
        if kind == "mppi":
            ctrl = MPPI(ident, MPPIConfig(num_samples=8, horizon=5, sampling="gaussian"))
            fns = [ctrl._step]
        else:
            ctrl = GradientMPC(ident, MPCConfig(horizon=5, iterations_per_call=1,
                                                compile=True))
            fns = [ctrl._start_fn, ctrl._block_fn, ctrl._finish_fn]
        for fn in fns:
            fn._compiled_for("cpu").direct = direct
        g = torch.Generator().manual_seed(3)
        steps = [ctrl(x + 0.1 * k, target, generator=g) for k in range(4)]
        used = [fn._compiled["cpu"][1].entries[0].direct is not None for fn in fns]
        return steps, used

    for kind, expected in (("mppi", [True]), ("mpc", [True, True, False])):
        on, used = run(kind, True)
        off, unused = run(kind, False)
        assert used == expected and not any(unused)
        for a, b in zip(on, off, strict=True):
            assert torch.equal(a.u, b.u) and torch.equal(a.U, b.U)
            assert torch.equal(a.cost, b.cost) and torch.equal(a.predicted, b.predicted)


def test_a_direct_call_that_fails_falls_back_to_dynamos_function_for_good(cache):
    m, x = Gain(), torch.ones(4, 2)
    fn = CompiledFunction(affine, "DirectFails", settings={"k": 1.0})
    expected = fn(m, x)
    entry = _entry(fn)
    calls = []

    def broken(*args):
        calls.append(1)
        raise RuntimeError("a changed wrapper")

    entry.direct = broken
    assert _same(fn(m, x), expected) and _same(fn(m, x), expected)
    assert calls == [1] and entry.direct is None and fn.compiled


def test_a_graph_off_the_cpu_keeps_dynamos_function(cache, monkeypatch):
    """GPU graphs have not been run through the direct call: a graph that inductor compiled
    for another device (its recorded device types) is left alone."""
    m, x = Gain(), torch.ones(4, 2)
    fn = CompiledFunction(affine, "DirectDevice", settings={"k": 1.0})
    fn(m, x)
    traced = _entry(fn).fn
    name = next(n for n in traced.__code__.co_names if n.startswith("__compiled_fn"))
    inner = direct_call._inductor_graph(traced.__globals__[name])
    assert inner is not None and direct_call.direct_function(traced) is not None
    monkeypatch.setattr(inner, "device_types", {"cuda"})
    assert direct_call.direct_function(traced) is None


_COLD = """
import torch
from tests.control.test_direct_call import Gain, affine, _entry, _same
from i2ris_torch.control.compiled import CompiledFunction
m, x = Gain(), torch.arange(8.0).reshape(4, 2)
fn = CompiledFunction(affine, "DirectCold", settings={"k": 3.0})
first = fn(m, x)
assert _entry(fn).direct is not None
assert _same(fn(m, x), first) and _same(first, affine(m, x, k=3.0))
print("direct")
"""


def test_a_graph_compiled_on_an_empty_inductor_cache_is_called_directly(tmp_path):
    """On an AOTAutograd cache miss the inductor graph sits in a serializable holder inside
    the runtime wrapper (a first run on a new machine): still a direct call. In a process of
    its own, so that inductor's state for an empty cache stays out of the other tests."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {**os.environ, "I2RIS_TORCH_PRECOMPILE": "1",
           "I2RIS_TORCH_CACHE_DIR": str(tmp_path / "traces"),
           "TORCHINDUCTOR_CACHE_DIR": str(tmp_path / "inductor")}
    root = Path(__file__).resolve().parents[2]
    done = subprocess.run([sys.executable, "-c", _COLD], cwd=root, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0 and done.stdout.strip() == "direct", done.stderr[-2000:]


def grad_off(x: torch.Tensor) -> torch.Tensor:
    torch.set_grad_enabled(False)  # left changed: AOTAutograd's wrapper sets it after the call
    return x * 2.0


def test_a_graph_that_leaves_grad_mode_changed_keeps_dynamos_function(cache):
    fn = CompiledFunction(grad_off, "DirectGradMode")
    try:
        for _ in range(3):
            torch.set_grad_enabled(True)
            out = fn(torch.ones(3))
            assert not torch.is_grad_enabled()  # as eagerly
        assert torch.equal(out, torch.full((3,), 2.0))
        impl = fn._compiled["cpu"][1]
        # On an empty inductor cache the ahead-of-time trace of this function fails and
        # plain torch.compile runs it, which has no direct calls either.
        assert not isinstance(impl, Precompiled) or impl.entries[0].direct is None
    finally:
        torch.set_grad_enabled(True)
