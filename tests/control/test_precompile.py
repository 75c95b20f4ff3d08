"""Ahead-of-time traced graphs kept on disk (``control/compiled.py``, ``Precompiled``)."""

from __future__ import annotations

import enum
import math
import sys
import warnings

import pytest
import torch
from torch import nn

from i2ris_torch.control import compiled
from i2ris_torch.control.compiled import CompiledFunction, Precompiled


class Gain(nn.Module):
    """A buffer (a graph input) and a Python float (a constant Dynamo guards on)."""

    def __init__(self, gain: float = 2.0) -> None:
        super().__init__()
        self.gain = gain
        self.register_buffer("w", torch.tensor([1.0, 3.0]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.gain * x * self.w


def affine(m: nn.Module, x: torch.Tensor, *, k: float) -> torch.Tensor:
    return m(x) + k


def with_break(x: torch.Tensor) -> torch.Tensor:
    y = x + 1.0
    torch._dynamo.graph_break()
    return 2.0 * y


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("I2RIS_TORCH_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    return tmp_path


def _pre(fn: CompiledFunction) -> Precompiled:
    index, impl = fn._compiled["cpu"]
    assert index == 0 and isinstance(impl, Precompiled)
    return impl


def test_a_kept_trace_is_loaded_by_a_new_instance_and_reads_current_buffers(cache):
    m, x = Gain(), torch.ones(4, 2)
    first = CompiledFunction(affine, "Toy", settings={"k": 1.0})
    assert torch.equal(first(m, x), affine(m, x, k=1.0))
    assert (_pre(first).traced, _pre(first).loaded) == (1, 0)
    assert len(list(cache.glob("*.bin"))) == 1

    second = CompiledFunction(affine, "Toy", settings={"k": 1.0})  # as in a new process
    m.w.mul_(10.0)  # buffers are inputs of the graph, not baked-in constants
    assert torch.equal(second(m, x), affine(m, x, k=1.0))
    assert (_pre(second).traced, _pre(second).loaded) == (0, 1)

    # Another shape is another signature: traced once, then both are served from memory.
    y = torch.ones(3, 2)
    assert torch.equal(second(m, y), affine(m, y, k=1.0))
    assert torch.equal(second(m, x), affine(m, x, k=1.0))
    assert _pre(second).traced == 1 and len(_pre(second).entries) == 2


def test_settings_and_python_attributes_are_never_taken_from_a_stale_trace(cache):
    x = torch.ones(4, 2)
    a = CompiledFunction(affine, "Toy", settings={"k": 1.0})
    assert torch.equal(a(Gain(2.0), x), affine(Gain(2.0), x, k=1.0))
    b = CompiledFunction(affine, "Toy", settings={"k": 5.0})  # other settings: other file
    assert torch.equal(b(Gain(2.0), x), affine(Gain(2.0), x, k=5.0))
    assert _pre(b).traced == 1
    # Same file name (buffers and settings alike), another constant: the loaded trace's
    # guards fail, so it is traced again (and the file replaced), never run.
    c = CompiledFunction(affine, "Toy", settings={"k": 1.0})
    assert torch.equal(c(Gain(7.0), x), affine(Gain(7.0), x, k=1.0))
    assert (_pre(c).traced, _pre(c).loaded) == (1, 0)
    # The same instance sees the attribute change too (guards are checked on every call).
    m = Gain(7.0)
    assert torch.equal(c(m, x), affine(m, x, k=1.0))
    m.gain = 3.0
    assert torch.equal(c(m, x), affine(m, x, k=1.0))
    assert _pre(c).traced == 2


def test_an_unreadable_or_outdated_trace_is_traced_again(cache, monkeypatch):
    m, x = Gain(), torch.ones(4, 2)
    CompiledFunction(affine, "Toy", settings={"k": 1.0})(m, x)
    (path,) = cache.glob("*.bin")
    path.write_bytes(b"not a trace")
    fresh = CompiledFunction(affine, "Toy", settings={"k": 1.0})
    assert torch.equal(fresh(m, x), affine(m, x, k=1.0))
    assert (_pre(fresh).traced, _pre(fresh).loaded) == (1, 0)
    # The replaced file loads again, unless a traced module's source has changed.
    again = CompiledFunction(affine, "Toy", settings={"k": 1.0})
    again(m, x)
    assert _pre(again).loaded == 1
    monkeypatch.setattr(compiled, "_sources_unchanged", lambda sources: False)
    edited = CompiledFunction(affine, "Toy", settings={"k": 1.0})
    assert torch.equal(edited(m, x), affine(m, x, k=1.0))
    assert (_pre(edited).traced, _pre(edited).loaded) == (1, 0)


def test_traces_of_other_package_sources_are_deleted_on_save(cache):
    stale = cache / "Toy-affine-0123456789ab-deadbeef.bin"
    other = cache / "Other-fn-0123456789ab-deadbeef.bin"
    stale.write_bytes(b"old")
    other.write_bytes(b"old")
    CompiledFunction(affine, "Toy", settings={"k": 1.0})(Gain(), torch.ones(2, 2))
    assert not stale.exists() and other.exists()
    (kept,) = cache.glob("Toy-affine-*.bin")
    assert kept.stem.split("-")[2] == compiled._package_hash()[:12]


def test_a_graph_break_falls_back_to_plain_compile_without_a_warning(cache):
    fn = CompiledFunction(with_break, "Toy")
    x = torch.arange(3.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # torch's own, on its first plain compile in a process (the suite's order decides).
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.jit")
        assert torch.equal(fn(x), with_break(x))
    index, impl = fn._compiled["cpu"]
    assert index == 1 and not isinstance(impl, Precompiled) and fn.compiled
    assert not list(cache.glob("*.bin"))


def test_off_switch_uses_plain_compile(monkeypatch, tmp_path):
    monkeypatch.setenv("I2RIS_TORCH_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    fn = CompiledFunction(affine, "Toy", settings={"k": 1.0})
    m, x = Gain(), torch.ones(2, 2)
    assert torch.equal(fn(m, x), affine(m, x, k=1.0))
    assert not isinstance(fn._compiled["cpu"][1], Precompiled)
    assert not list(tmp_path.glob("*.bin"))


#: A user's module-level setting, read by ``Scaled.forward`` (not a buffer or attribute).
SCALE = 2.0
#: A user's module-level choice of function, read by ``Activated.forward``.
ACT = torch.tanh
#: A constant imported by name (``from math import pi``): a global of this module.
PI = math.pi


class Scaled(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return SCALE * x


class Activated(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ACT(x)


class ClassGain(nn.Module):
    GAIN = 1.5  # a class attribute, read through the instance

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.GAIN * x


class ClassAct(nn.Module):
    ACT = torch.tanh  # a class attribute naming a function

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.ACT(x)


class Mode(enum.Enum):
    DOUBLE = 2.0
    HALF = 0.5


class Moded(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.mode = Mode.DOUBLE  # an enum member on the instance: torch drops its guard

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * (2.0 if self.mode is Mode.DOUBLE else 0.5)


def double(x: torch.Tensor) -> torch.Tensor:
    return 2.0 * x


def triple(x: torch.Tensor) -> torch.Tensor:
    return 3.0 * x


class Held(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.act = double  # a user's function held by the instance

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(x)


def make_act(k: float):  # noqa: ANN201 - functions of one qualified name, other code
    if k == 2.0:
        return lambda x: 2.0 * x
    return lambda x: x * 3.0


#: A global naming one of two lambdas with the same qualified name.
LAMBDA = make_act(2.0)


class UsesLambda(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return LAMBDA(x)


class Ordinary(nn.Module):
    """A model as users write them: layers, torch and math functions, constants by name."""

    def __init__(self) -> None:
        super().__init__()
        self.lin = nn.Linear(3, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.lin(x)) * math.pi + torch.pi * nn.functional.relu(x) + PI


def call(m: nn.Module, x: torch.Tensor) -> torch.Tensor:
    return m(x) + 0.0


@pytest.mark.parametrize("model,name,value,new", [
    (Scaled, "SCALE", None, 5.0),
    (Activated, "ACT", None, torch.sigmoid),
    (ClassGain, "GAIN", ClassGain, 3.0),
    (ClassAct, "ACT", ClassAct, torch.sigmoid),
    (Moded, "mode", "instance", Mode.HALF),
    (Held, "act", "instance", triple),
    (UsesLambda, "LAMBDA", None, make_act(3.0)),
])
def test_what_a_model_reads_from_its_module_or_class_is_never_taken_stale(
        cache, monkeypatch, model, name, value, new):
    """torch drops the guards on globals and on enum members from ahead-of-time traces, and a
    loaded trace reads the rest again from live objects: after a change of a user's
    module-level value, of the function a global or a class attribute names (also another
    lambda of the same name), of a class attribute or of an enum member on the instance,
    the same instance ran the traced value, and a kept trace gave a later process the value
    of the process that traced it (docs/method.md §5, compile cache: pins)."""
    x = torch.full((3,), 0.5)
    m = model()
    fn = CompiledFunction(call, "Toy")
    torch.testing.assert_close(fn(m, x), call(m, x), rtol=0, atol=0)
    assert _pre(fn).traced == 1 and len(list(cache.glob("Toy-*.bin"))) == 1  # kept, pinned
    owner = m if value == "instance" else value if value is not None else sys.modules[__name__]
    old = getattr(owner, name)
    monkeypatch.setattr(owner, name, new)
    torch.testing.assert_close(fn(m, x), call(m, x), rtol=0, atol=0)  # the same instance
    assert _pre(fn).traced == 2
    fresh = CompiledFunction(call, "Toy")  # as in a new process: the kept trace is the new one
    torch.testing.assert_close(fresh(m, x), call(m, x), rtol=0, atol=0)
    assert (_pre(fresh).traced, _pre(fresh).loaded) == (0, 1)
    # The first value again (not monkeypatch.undo(), which would also undo the cache folder):
    # the kept trace's pins no longer hold.
    monkeypatch.setattr(owner, name, old)
    again = CompiledFunction(call, "Toy")
    torch.testing.assert_close(again(m, x), call(m, x), rtol=0, atol=0)
    assert (_pre(again).traced, _pre(again).loaded) == (1, 0)


def test_an_ordinary_model_keeps_its_trace(cache):
    """Layers, torch and math functions and a constant imported by name are kept on disk and
    loaded by a later process (a trace never kept would cost every process its tracing)."""
    m, x = Ordinary(), torch.randn(4, 3)
    first = CompiledFunction(call, "Toy")
    torch.testing.assert_close(first(m, x), call(m, x))
    (entry,) = _pre(first).entries
    # Checked per call: only which function ``Ordinary.forward`` is (by identity).
    assert entry.keep and [p[0] for p in entry.pins if p[2]] == ["type(args[0]).__mro__[0].forward"]
    second = CompiledFunction(call, "Toy")
    torch.testing.assert_close(second(m, x), call(m, x))
    assert (_pre(second).traced, _pre(second).loaded) == (0, 1)


def scale_two(self: nn.Module, x: torch.Tensor) -> torch.Tensor:
    return 2.0 * x


def scale_five(self: nn.Module, x: torch.Tensor) -> torch.Tensor:
    return 5.0 * x


class Assigned(nn.Module):
    """A model whose method is chosen at run time (``Assigned.forward = f if flag else g``)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.body(x)

    def body(self, x: torch.Tensor) -> torch.Tensor:
        return x


class Derived(Assigned):
    """Reaches the base class's ``body`` through ``super()``: not what ``type(m).body`` is."""

    def body(self, x: torch.Tensor) -> torch.Tensor:
        return super().body(x) + 1.0


@pytest.mark.parametrize("model,owner,name", [
    (Assigned, Assigned, "forward"),
    (Assigned, Assigned, "body"),
    (Derived, Assigned, "body"),
])
def test_a_method_assigned_at_run_time_is_never_taken_from_another_trace(
        cache, monkeypatch, model, owner, name):
    """The module's source is the same whichever function a class's method names, and torch
    drops the guard on it from ahead-of-time traces: a kept trace of one function ran for
    the other, in the same process and in later ones (here: a new instance, as in a new
    process, and the kept file). The methods of a user's classes that a trace inlined are
    pinned and checked on every call."""
    x = torch.full((3,), 0.5)
    m = model()
    fn = CompiledFunction(call, "Toy")
    torch.testing.assert_close(fn(m, x), call(m, x), rtol=0, atol=0)
    monkeypatch.setattr(owner, name, scale_two)
    torch.testing.assert_close(fn(m, x), call(m, x), rtol=0, atol=0)  # the same instance
    assert _pre(fn).traced == 2
    monkeypatch.setattr(owner, name, scale_five)
    fresh = CompiledFunction(call, "Toy")  # as in a new process: the kept trace is two's
    torch.testing.assert_close(fresh(m, x), call(m, x), rtol=0, atol=0)
    assert (_pre(fresh).traced, _pre(fresh).loaded) == (1, 0)
    again = CompiledFunction(call, "Toy")  # now five's, loaded
    torch.testing.assert_close(again(m, x), call(m, x), rtol=0, atol=0)
    assert (_pre(again).traced, _pre(again).loaded) == (0, 1)


class HeldTorch(nn.Module):
    """Holds one of torch's functions or classes (torch drops the guard on either)."""

    def __init__(self, act: object, make: bool = False) -> None:
        super().__init__()
        self.act, self.make = act, make

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (self.act() if self.make else self.act)(x)


@pytest.mark.parametrize("first,second,make", [
    (nn.functional.relu, nn.functional.gelu, False),
    (nn.Tanh, nn.Sigmoid, True),
])
def test_a_torch_function_or_class_held_by_a_model_is_never_taken_stale(
        cache, first, second, make):
    """``self.act = F.relu`` then ``F.gelu`` (or a class, ``nn.Tanh`` then ``nn.Sigmoid``):
    the kept trace of the first ran for the second, on the same instance and in a new
    process (plain torch.compile gets both right)."""
    x = torch.linspace(-1.0, 1.0, 6)
    m = HeldTorch(first, make)
    fn = CompiledFunction(call, "Toy")
    torch.testing.assert_close(fn(m, x), call(m, x))
    other = HeldTorch(second, make)
    fresh = CompiledFunction(call, "Toy")  # as in a new process
    torch.testing.assert_close(fresh(other, x), call(other, x))
    assert (_pre(fresh).traced, _pre(fresh).loaded) == (1, 0)
    m.act = second  # the same instance
    torch.testing.assert_close(fn(m, x), call(m, x))


def test_a_model_with_a_hook_never_loads_a_trace_made_without_it(cache):
    """torch installs no guard on a module's hooks: a process whose model had a forward hook
    loaded the trace of one without it, and the hook did not run."""
    x = torch.ones(4, 2)
    plain, hooked = Gain(), Gain()
    hooked.register_forward_hook(lambda mod, args, out: out * 10.0)
    first = CompiledFunction(call, "Toy")
    torch.testing.assert_close(first(plain, x), call(plain, x), rtol=0, atol=0)
    fresh = CompiledFunction(call, "Toy")  # as in a new process, with the hook
    torch.testing.assert_close(fresh(hooked, x), call(hooked, x), rtol=0, atol=0)
    assert (_pre(fresh).traced, _pre(fresh).loaded) == (1, 0)
    again = CompiledFunction(call, "Toy")  # without it: the first trace is still the one
    torch.testing.assert_close(again(plain, x), call(plain, x), rtol=0, atol=0)
    assert (_pre(again).traced, _pre(again).loaded) == (0, 1)


def make_scaled(k: float):  # noqa: ANN201 - functions of one qualified name, other code
    if k == 2.0:
        def scaled(m: nn.Module, x: torch.Tensor) -> torch.Tensor:
            return m(x) * 2.0
    else:
        def scaled(m: nn.Module, x: torch.Tensor) -> torch.Tensor:
            return m(x) + 3.0
    return scaled


def test_a_compiled_function_of_the_same_name_but_other_code_is_traced_again(cache):
    """The file's key names the compiled function by module and qualified name: another
    function of that name (a factory's, a lambda) loaded the first one's trace."""
    m, x = Gain(), torch.ones(4, 2)
    two, three = make_scaled(2.0), make_scaled(3.0)
    first = CompiledFunction(two, "Toy")
    torch.testing.assert_close(first(m, x), two(m, x), rtol=0, atol=0)
    other = CompiledFunction(three, "Toy")
    torch.testing.assert_close(other(m, x), three(m, x), rtol=0, atol=0)
    assert (_pre(other).traced, _pre(other).loaded) == (1, 0)


class Slotted:
    """A helper kept in ``__slots__`` (no ``__dict__``)."""

    __slots__ = ("k",)

    def __init__(self) -> None:
        self.k = 1.0

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.k


class UsesHelpers(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.slotted = Slotted()
        helper = Slotted()
        self.act = lambda x: helper.apply(x)  # a helper held in a function's closure

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.slotted.apply(x) + self.act(x)


def test_helpers_behind_slots_and_closures_have_their_methods_pinned(cache, monkeypatch):
    x = torch.ones(3)
    m = UsesHelpers()
    first = CompiledFunction(call, "Toy")
    torch.testing.assert_close(first(m, x), call(m, x), rtol=0, atol=0)
    monkeypatch.setattr(Slotted, "apply", lambda self, x: x * 5.0)
    fresh = CompiledFunction(call, "Toy")  # as in a new process
    torch.testing.assert_close(fresh(m, x), call(m, x), rtol=0, atol=0)
    assert (_pre(fresh).traced, _pre(fresh).loaded) == (1, 0)


class Thing:
    """A user's plain object that a model holds many of."""


class Hoarder(nn.Module):
    def __init__(self, n: int) -> None:
        super().__init__()
        self.things = [Thing() for _ in range(n)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return 2.0 * x


def test_a_model_with_too_many_objects_to_look_up_is_not_kept(cache, monkeypatch):
    """Past the lookup's object budget a method could go unpinned: the trace is used in its
    process only, never kept on disk; below it, kept."""
    monkeypatch.setattr(compiled, "_METHOD_PIN_OBJECTS", 100)
    x = torch.ones(3)
    small = CompiledFunction(call, "Toy")
    torch.testing.assert_close(small(Hoarder(10), x), 2.0 * x)
    assert _pre(small).entries[0].keep
    big = CompiledFunction(call, "Big")
    torch.testing.assert_close(big(Hoarder(200), x), 2.0 * x)
    assert not _pre(big).entries[0].keep and not list(cache.glob("Big-*.bin"))


def test_the_shipped_identifier_step_checks_nothing_per_call(cache):
    """The package's own classes are pinned by the package's sources (every kept trace's
    key), not per call: the shipped model's MPPI step carries no per-call check."""
    from i2ris_torch.config import MPPIConfig
    from i2ris_torch.control.mppi import MPPI
    from i2ris_torch.models.rbf import RBFIdentifier

    ident = RBFIdentifier.pretrained()
    ctrl = MPPI(ident, MPPIConfig(num_samples=8, horizon=3))
    ctrl(torch.zeros(1, 2), torch.ones(1, 2), generator=torch.Generator().manual_seed(0))
    (entry,) = _pre(ctrl._step).entries
    assert entry.live is None


def test_a_user_global_without_a_fingerprint_is_never_kept(cache, monkeypatch):
    """A global tensor is state a later process cannot compare: used in its process only."""
    monkeypatch.setattr(sys.modules[__name__], "SCALE", torch.tensor(2.0))
    x = torch.ones(3)
    fn = CompiledFunction(call, "Toy")
    torch.testing.assert_close(fn(Scaled(), x), 2.0 * x)
    assert not _pre(fn).entries[0].keep and not list(cache.glob("Toy-*.bin"))


MODEL_SOURCE = """
class Exec(nn.Module):
    def forward(self, x):
        return x * {k}
"""


def test_a_model_without_a_source_file_is_never_taken_from_a_kept_trace(cache, monkeypatch):
    """A class made by exec() in a module's namespace (a notebook cell, a generated model) has
    no source that a kept trace could compare: a redefinition under the same name ran the old
    forward, in the same process and in later ones."""
    x = torch.ones(3)
    scope = sys.modules[__name__].__dict__
    monkeypatch.setitem(scope, "Exec", None)  # removed again after the test
    exec(MODEL_SOURCE.format(k=2.0), scope)  # noqa: S102 - the case under test
    first = CompiledFunction(call, "Toy")
    assert torch.equal(first(scope["Exec"](), x), 2.0 * x)
    assert _pre(first).traced == 1 and not list(cache.glob("Toy-*.bin"))
    exec(MODEL_SOURCE.format(k=5.0), scope)  # noqa: S102 - the same name, another forward
    second = CompiledFunction(call, "Toy")
    assert torch.equal(second(scope["Exec"](), x), 5.0 * x)
    assert (_pre(second).traced, _pre(second).loaded) == (1, 0)


def old_style_cost() -> nn.Module:
    """The quadratic cost with 0-d float64 weights (as before they were ``(1,)``): Dynamo
    traces such a tensor as a symbolic float and restarts to specialise it."""
    from i2ris_torch.control.cost import QuadraticCost

    cost = QuadraticCost()
    for name in ("state_weight", "control_weight", "terminal_weight"):
        cost._buffers[name] = cost._buffers[name].reshape(())
    return cost


def evaluate(cost: nn.Module, states: torch.Tensor, controls: torch.Tensor) -> torch.Tensor:
    return cost(states, controls, torch.zeros_like(states)).sum(-1)


def test_0d_float64_buffers_are_traced_ahead_of_time_and_their_values_guarded(cache):
    fn = CompiledFunction(evaluate, "Toy")
    cost = old_style_cost()
    states, controls = torch.randn(4, 5, 2), torch.randn(4, 5, 2)
    torch.testing.assert_close(fn(cost, states, controls), evaluate(cost, states, controls))
    cost.terminal_weight.fill_(3.0)
    torch.testing.assert_close(fn(cost, states, controls), evaluate(cost, states, controls))
    assert 1 <= _pre(fn).traced <= 2


# The same controllers as test_direct_call.py's direct-call test: built once, on one worker.
@pytest.mark.xdist_group("pretrained_controllers_h5")
def test_the_controllers_graphs_are_traced_ahead_of_time(monkeypatch):
    """MPPI's step and the MPC's start, block and finish take the ahead-of-time path: a graph
    break introduced in their code would silently cost the trace cache (and ~40 µs a call)."""
    from i2ris_torch.config import MPCConfig, MPPIConfig
    from i2ris_torch.control.mpc import GradientMPC
    from i2ris_torch.control.mppi import MPPI
    from i2ris_torch.models.rbf import RBFIdentifier

    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    ident = RBFIdentifier.pretrained()
    ident.reset(1)
    x, target = torch.zeros(1, 2), torch.full((1, 2), 0.1)
    mppi = MPPI(ident, MPPIConfig(num_samples=8, horizon=5, sampling="gaussian"))
    mppi(x, target, generator=torch.Generator().manual_seed(0))
    mpc = GradientMPC(ident, MPCConfig(horizon=5, iterations_per_call=1, compile=True))
    mpc(x, target)
    for fn in (mppi._step, mpc._start_fn, mpc._block_fn, mpc._finish_fn):
        # Kept on disk, nothing checked per call: their traces read no user state.
        assert all(e.keep and not e.live for e in _pre(fn).entries)



_PROBE_SPY = """
import json, sys
from pathlib import Path
from torch._inductor import cpu_vec_isa
from i2ris_torch.control.compiled import _prime_vec_isa
calls = []
probe = cpu_vec_isa.VecISA._probe_load
def spy(self, path):
    calls.append(str(self))
    return probe(self, path)
cpu_vec_isa.VecISA._probe_load = spy
_prime_vec_isa(Path(sys.argv[1]))
isas = cpu_vec_isa.valid_vec_isa_list()
print(json.dumps({"calls": calls, "valid": [str(i) for i in isas],
                  "flags": [i.build_arch_flags() for i in isas]}))
"""


@pytest.mark.skipif(__import__("platform").machine() not in ("x86_64", "AMD64"),
                    reason="inductor's SIMD checks are replayed on x86 only")
def test_simd_check_verdicts_are_kept_and_replayed_and_a_missing_one_is_run(tmp_path):
    import json
    import subprocess
    import sys

    def run() -> dict:
        out = subprocess.run([sys.executable, "-c", _PROBE_SPY, str(tmp_path)],
                             capture_output=True, text=True, check=True, timeout=300)
        return json.loads(out.stdout.strip().splitlines()[-1])

    first = run()
    assert first["calls"], "a process without kept verdicts runs torch's checks"
    (marker,) = tmp_path.glob("vec_isa-*.json")
    verdicts = json.loads(marker.read_text())
    assert len(verdicts) == len(first["calls"])
    second = run()
    assert second["calls"] == []  # every check replayed
    assert (second["valid"], second["flags"]) == (first["valid"], first["flags"])
    dropped = sorted(verdicts)[0]
    del verdicts[dropped]
    marker.write_text(json.dumps(verdicts))
    third = run()  # the one verdict not kept is checked again, and kept
    assert len(third["calls"]) == 1 and third["valid"] == first["valid"]
    assert dropped in json.loads(marker.read_text())


def test_an_unchanged_graph_traced_again_reuses_inductors_compiled_graph(cache, monkeypatch):
    from torch._dynamo.utils import counters

    m, x = Gain(), torch.ones(4, 2)
    first = CompiledFunction(affine, "Reuse", settings={"k": 1.0})
    first(m, x)
    # A new process after an edit elsewhere in the package: the kept trace no longer applies
    # and the function is traced again, but its graph is the one inductor already compiled.
    monkeypatch.setattr(compiled, "_PACKAGE_HASH", ["0" * 64])
    monkeypatch.setattr(compiled, "_GRAPH_NAMES", {})
    for name in [n for n in vars(compiled) if n.startswith("__compiled_fn_")]:
        monkeypatch.delitem(vars(compiled), name)
    counters.clear()
    second = CompiledFunction(affine, "Reuse", settings={"k": 1.0})
    assert torch.equal(second(m, x), affine(m, x, k=1.0))
    assert (_pre(second).traced, _pre(second).loaded) == (1, 0)
    assert counters["aot_autograd"]["autograd_cache_hit"] == 1
    assert counters["aot_autograd"]["autograd_cache_miss"] == 0


def test_a_changed_inductor_setting_traces_again_instead_of_loading(cache):
    """A kept trace holds code generated under inductor's settings of its time: with another
    setting (here the one ``TORCHINDUCTOR_CPP_USE_DECOMPOSE_TANH`` sets) it is not loaded."""
    from torch._inductor import config as inductor_config

    m, x = Gain(), torch.ones(4, 2)
    CompiledFunction(affine, "Setting", settings={"k": 1.0})(m, x)
    with inductor_config.patch({"cpp.use_decompose_tanh": True}):
        changed = CompiledFunction(affine, "Setting", settings={"k": 1.0})
        assert torch.equal(changed(m, x), affine(m, x, k=1.0))
        assert (_pre(changed).traced, _pre(changed).loaded) == (1, 0)
    assert len(list(cache.glob("Setting-*.bin"))) == 2
    same = CompiledFunction(affine, "Setting", settings={"k": 1.0})
    same(m, x)
    assert (_pre(same).traced, _pre(same).loaded) == (0, 1)


def tanh_of(x: torch.Tensor) -> torch.Tensor:
    return torch.tanh(x)


def test_fast_tanh_is_decomposed_with_a_small_absolute_error(cache):
    """``fast_tanh`` (``MPPIConfig``/``MPCConfig``): ``2 / (1 + exp(-2x)) - 1`` in inductor's
    vector code, against float64 ``tanh`` over a float32 sweep (docs/method.md §5)."""
    small = torch.logspace(-12, 1, 50_000, dtype=torch.float64)
    special = torch.tensor([1e-9, 1e-7, float("inf"), -float("inf"), 50.0, -50.0, 0.0, 1.0],
                           dtype=torch.float64)
    x64 = torch.cat([special, -small, torch.linspace(-20.0, 20.0, 200_000,
                                                    dtype=torch.float64), small])
    x = x64[: x64.numel() // 64 * 64].float()  # the whole tensor in the vector loop
    ref = torch.tanh(x.double())
    fast = CompiledFunction(tanh_of, "Tanh", mode="auto", fast_tanh=True)(x).double()
    exact = CompiledFunction(tanh_of, "Tanh", mode="auto", fast_tanh=False)(x).double()
    assert (fast - ref).abs().max() <= 2e-7  # measured 1.8e-7
    assert (exact - ref).abs().max() <= 1e-7  # measured 6e-8
    assert fast.abs().max() <= 1.0 and not fast.isnan().any()
    assert fast[2] == 1.0 and fast[3] == -1.0 and fast[4] == 1.0 and fast[5] == -1.0
    # The decomposition's known loss: 1 + exp(-2x) rounds to 2 for |x| below ~9e-8, so the
    # result is 0 where tanh(x) = x (the option is really in effect: the exact code keeps it).
    assert fast[0] == 0.0 and exact[0] == pytest.approx(1e-9, rel=1e-6)
    nan = CompiledFunction(tanh_of, "Tanh", mode="auto", fast_tanh=True)(
        torch.full((64,), float("nan")))
    assert nan.isnan().all()
