"""Tests of what the controllers share: ``control/base.py`` and ``control/compiled.py``.

Validation at the public boundary (every error names the argument and the shapes), the
rollout against a hand loop, cost broadcasting, warm-start shift, projection onto the limits,
the finiteness check (up front or inside the step) and compile with eager fallback.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from torch import nn

from i2ris_torch.config import ControlLimits, MPCConfig, MPPIConfig
from i2ris_torch.control.base import (
    ControllerBase,
    finite_flags,
    per_dof_cost,
    project_controls,
    rollout,
    running_sum,
    shift_warm_start,
    standard_normal,
)
from i2ris_torch.control.compiled import (
    CompiledFunction,
    canonical_strides,
    compile_candidates,
    with_own_code,
)
from i2ris_torch.control.cost import QuadraticCost
from i2ris_torch.control.mpc import GradientMPC
from i2ris_torch.control.mppi import MPPI
from i2ris_torch.types import ControlResult
from tests.helpers import LinearModel, eager_cfg

H, D = 5, 2
F64 = torch.float64


class Nonlinear(nn.Module):
    """``x + g·sin(0.1 x)·u + u^2``: elementwise, so a hand loop reproduces it exactly."""

    def forward(self, x, u):
        return x + 20.0 * torch.sin(0.1 * x) * u + u * u


class HoldController(ControllerBase):
    """Applies the warm start's first control and shifts it; ``in_step`` reports the
    finiteness flags from the "step" like MPPI does."""

    def __init__(self, in_step: bool = False, forget_flags: bool = False) -> None:
        super().__init__(LinearModel(), QuadraticCost(), H, ControlLimits())
        self._finite_in_step = in_step
        self.forget_flags = forget_flags
        self.calls = 0

    def _solve(self, x, target, generator, theta):
        self.calls += 1
        U = self._nominal(x) + 0.01
        _, cost, states = self.evaluate(x, U, self.expand_target(x, target))
        result = ControlResult(u=U[:, 0], U=U, cost=cost, predicted=states)
        flags = None if self.forget_flags else finite_flags(x, target, theta, self.limits)
        return result, {"U": shift_warm_start(U)}, flags if self._finite_in_step else None


# ------------------------------------------------------------------------------------------
# Validation
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("make", [
    lambda: HoldController(),
    lambda: MPPI(LinearModel(), MPPIConfig(horizon=H, num_samples=8, compile=False)),
    lambda: GradientMPC(LinearModel(), eager_cfg(horizon=H, max_iterations=5)),
], ids=["base", "mppi", "mpc"])
def test_validation_errors_name_the_argument_and_shape(make):
    ctrl = make()
    x = torch.zeros(2, D, dtype=F64)
    cases = [
        ((torch.zeros(2, dtype=F64), torch.zeros(2, dtype=F64)), {},
         r"x must have shape \(B, D\) with B, D >= 1, got \(2,\)"),
        ((torch.zeros(0, D, dtype=F64), torch.zeros(0, D, dtype=F64)), {},
         r"x must have shape \(B, D\) with B, D >= 1, got \(0, 2\)"),
        ((torch.zeros(2, D, dtype=torch.long), x), {}, "x must be a floating-point tensor"),
        ((x, torch.zeros(3, D, dtype=F64)), {},
         r"target must have shape \(2, 2\) or \(B, H=5, D\), got \(3, 2\)"),
        ((x, torch.zeros(2, H + 1, D, dtype=F64)), {},
         r"preview target must have shape \(2, 5, 2\), got \(2, 6, 2\)"),
        ((x, torch.zeros(2, D, 1, 1, dtype=F64)), {},
         r"target must be \(B, D\) or \(B, H, D\), got \(2, 2, 1, 1\)"),
        ((x, x), {"theta": torch.zeros(3, D, dtype=F64)},
         r"theta must have shape \(2, 2\), got \(3, 2\)"),
    ]
    for args, kw, msg in cases:
        with pytest.raises(ValueError, match=msg):
            ctrl(*args, **kw)
    for args, kw, name in [(([[0.0, 0.0]] * 2, x), {}, "x"), ((x, x.tolist()), {}, "target"),
                           ((x, x), {"theta": [[0.0, 0.0]] * 2}, "theta")]:
        with pytest.raises(TypeError, match=f"{name} must be a torch.Tensor, got list"):
            ctrl(*args, **kw)
    # Nothing was sized or written by a rejected call.
    assert ctrl.U.numel() == 0
    ctrl.reset(3)
    with pytest.raises(ValueError, match=r"holds U of shape \(3, 5, 2\); call reset\("
                                         r"batch_size=2, num_dofs=2\)"):
        ctrl(x, x)
    with pytest.raises(ValueError, match="batch_size and num_dofs must be >= 1, got 0, 2"):
        ctrl.reset(0)
    for bad in (2.5, True, "2"):
        with pytest.raises(TypeError, match="batch_size must be an integer"):
            ctrl.reset(bad)
    with pytest.raises(TypeError, match="num_dofs must be an integer"):
        ctrl.reset(2, 2.0)


@pytest.mark.parametrize("in_step", [False, True])
def test_non_finite_inputs_raise_and_update_nothing(in_step):
    ctrl = HoldController(in_step=in_step)
    x = torch.zeros(2, D, dtype=F64)
    ctrl(x, x + 1)
    U_before = ctrl.U.clone()
    calls = ctrl.calls
    bad = x.clone()
    bad[1, 0] = float("inf")
    with pytest.raises(ValueError, match="x contains NaN or inf"):
        ctrl(bad, x)
    with pytest.raises(ValueError, match="target contains NaN or inf"):
        ctrl(x, torch.full((2, H, D), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match="theta contains NaN or inf"):
        ctrl(x, x, theta=torch.full((2, D), float("nan"), dtype=F64))
    with pytest.raises(ValueError, match="outside the motor range"):
        ctrl(x, x, theta=torch.full((2, D), 10.0, dtype=F64))  # the range is ±3.5 rad
    assert torch.equal(ctrl.U, U_before)
    # Checked up front: the hook never ran; checked in the step: it ran, nothing was kept.
    assert ctrl.calls == calls + (4 if in_step else 0)
    r = ctrl(x, x + 1)
    torch.testing.assert_close(r.U, U_before + 0.01, rtol=0, atol=0)


@pytest.mark.parametrize("make", [
    lambda: MPPI(LinearModel(), MPPIConfig(horizon=H, num_samples=8, compile=False)),
    lambda: GradientMPC(LinearModel(), eager_cfg(horizon=H, max_iterations=5)),
], ids=["mppi", "mpc"])
def test_non_finite_motor_angles_raise_and_update_nothing(make):
    """A NaN motor angle would turn into a NaN control through the motor-range clip."""
    ctrl = make()
    x = torch.zeros(1, D, dtype=F64)
    ctrl(x, x + 1, theta=torch.zeros(1, D, dtype=F64))
    U_before = ctrl.U.clone()
    # 10 rad: outside the ±3.5 rad motor range, where the projection would step back into
    # the range at once, past max_increment.
    for bad in (float("nan"), float("inf"), 10.0, -3.6):
        with pytest.raises(ValueError, match="theta contains NaN or inf, or angles outside"):
            ctrl(x, x + 1, theta=torch.tensor([[0.0, bad]], dtype=F64))
    assert torch.equal(ctrl.U, U_before)
    ctrl(x, x + 1, theta=torch.tensor([[3.5, -3.5]], dtype=F64))  # the range's ends are in it


def test_in_step_check_without_flags_is_an_error():
    ctrl = HoldController(in_step=True, forget_flags=True)
    x = torch.zeros(1, D, dtype=F64)
    with pytest.raises(RuntimeError, match="returned no finiteness flags"):
        ctrl(x, x)


def test_first_call_sizes_the_warm_start_and_shifts_it():
    ctrl = HoldController()
    x = torch.zeros(2, D, dtype=F64)
    r = ctrl(x, x + 1)
    assert torch.equal(r.U, torch.full((2, H, D), 0.01, dtype=F64))
    ctrl.U = torch.arange(2 * H * D, dtype=F64).view(2, H, D)
    r = ctrl(x, x + 1)
    expected = torch.arange(2 * H * D, dtype=F64).view(2, H, D) + 0.01
    assert torch.equal(r.U, expected)
    assert torch.equal(ctrl.U[:, :-1], expected[:, 1:])
    assert torch.equal(ctrl.U[:, -1], expected[:, -1])


def test_controllers_use_the_base_forward():
    assert MPPI.forward is ControllerBase.forward
    assert GradientMPC.forward is ControllerBase.forward


# ------------------------------------------------------------------------------------------
# Pure functions
# ------------------------------------------------------------------------------------------


def test_rollout_equals_a_hand_loop():
    g = torch.Generator().manual_seed(0)
    B, M = 3, 4
    x = 10.0 * torch.randn(B, D, generator=g, dtype=F64)
    U = 0.1 * torch.randn(B, M, H, D, generator=g, dtype=F64)
    dyn = Nonlinear()
    states = rollout(dyn, x, U)
    expected = torch.empty(B, M, H, D, dtype=F64)
    for b in range(B):
        for m in range(M):
            xk = x[b]
            for k in range(H):
                xk = xk + 20.0 * torch.sin(0.1 * xk) * U[b, m, k] + U[b, m, k] * U[b, m, k]
                expected[b, m, k] = xk
    assert torch.equal(states, expected)
    # One sequence per episode (B, H, D): the same numbers as sample 0.
    assert torch.equal(rollout(dyn, x, U[:, 0]), expected[:, 0])


def test_rollout_rejects_dynamics_of_the_wrong_shape():
    with pytest.raises(ValueError, match=r"dynamics\(x, u\) must return shape \(2, 3, 2\), "
                                         r"got \(2, 3\)"):
        rollout(lambda x, u: (x + u).sum(-1), torch.zeros(2, D), torch.zeros(2, 3, H, D))
    with pytest.raises(TypeError, match="must return a tensor, got tuple"):
        rollout(lambda x, u: (x + u,), torch.zeros(2, D), torch.zeros(2, H, D))
    with pytest.raises(TypeError, match="must return floating-point states, got torch.int64"):
        rollout(lambda x, u: (x + u).long(), torch.zeros(2, D), torch.zeros(2, H, D))
    with pytest.raises(TypeError, match="in x's dtype torch.float32, got torch.float64"):
        rollout(lambda x, u: (x + u).double(), torch.zeros(2, D), torch.zeros(2, H, D))


@pytest.mark.parametrize("kind", ["mppi", "mpc"])
def test_a_float64_model_under_float32_inputs_is_refused_not_passed_on(kind):
    """A user's model that returns float64 for float32 inputs gave float64 controls; both
    controllers now refuse it with the dtype named."""
    class Float64Model(torch.nn.Module):
        def forward(self, x, u):
            return (x + u).double()

    ctrl = (MPPI(Float64Model(), MPPIConfig(num_samples=4, horizon=3,
                                                         compile=False)) if kind == "mppi"
            else GradientMPC(Float64Model(), MPCConfig(horizon=3, compile=False)))
    ctrl.reset(1)
    with pytest.raises(TypeError, match="in x's dtype torch.float32, got torch.float64"):
        ctrl(torch.zeros(1, D), torch.ones(1, D), generator=torch.Generator().manual_seed(0))


def test_quadratic_cost_rejects_mismatched_horizons_and_integer_inputs():
    cost = QuadraticCost()
    with pytest.raises(ValueError, match=r"same \(H, D\), got \(1, 5, 2\) and \(1, 4, 2\)"):
        cost(torch.zeros(1, 5, D), torch.zeros(1, 4, D), torch.zeros(1, 1, D))
    with pytest.raises(TypeError, match="must be floating-point, got torch.int64"):
        cost(torch.ones(1, H, D, dtype=torch.long), torch.zeros(1, H, D), torch.zeros(1, 1, D))


def test_per_dof_cost_broadcasts_a_joint_cost():
    per = torch.arange(6.0).view(3, 2)
    assert per_dof_cost(per, (3, 2)) is per
    joint = torch.tensor([1.0, 2.0, 3.0])
    assert torch.equal(per_dof_cost(joint, (3, 2)),
                       torch.tensor([[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]))
    with pytest.raises(ValueError, match=r"cost must return one value per leading entry of "
                                         r"the states it was given, \(3,\) here \(joint\), "
                                         r"or one per DoF, \(3, 2\); got \(3, 4\)"):
        per_dof_cost(torch.zeros(3, 4), (3, 2))


class _FloatCost(nn.Module):
    def forward(self, states, controls, targets):
        return 1.0


class _IntegerCost(nn.Module):
    def forward(self, states, controls, targets):
        return (states - targets).pow(2).sum(-2).long()


@pytest.mark.parametrize("make", [
    lambda cost: MPPI(LinearModel(), MPPIConfig(num_samples=8, horizon=H, compile=False),
                      cost=cost),
    lambda cost: GradientMPC(LinearModel(), eager_cfg(horizon=H, max_iterations=3), cost=cost),
], ids=["mppi", "mpc"])
@pytest.mark.parametrize(("cost", "message"), [
    (_FloatCost(), "must return a tensor, got float"),
    (_IntegerCost(), "must return a floating-point tensor, got torch.int64"),
], ids=["float", "int64"])
def test_a_cost_of_the_wrong_type_is_named(make, cost, message):
    """Before: AttributeError (no ``.shape``/``.ndim``) for a float, and an overflow in the
    softmin or 'does not require grad' for an integer tensor."""
    ctrl = make(cost)
    ctrl.reset(2)
    x = torch.zeros(2, D, dtype=F64)
    with pytest.raises(TypeError, match=r"cost\(states, controls, targets\) " + message):
        ctrl(x, torch.ones(2, D, dtype=F64), generator=torch.Generator().manual_seed(0))


def test_a_cost_that_is_not_callable_is_refused_at_construction():
    with pytest.raises(ValueError, match="cost must be callable .* got int"):
        MPPI(LinearModel(), MPPIConfig(compile=False), cost=5)
    with pytest.raises(ValueError, match="cost must be callable .* got int"):
        GradientMPC(LinearModel(), eager_cfg(), cost=5)


def test_evaluate_objective_of_joint_and_per_dof_costs():
    class Joint(nn.Module):
        def forward(self, states, controls, targets):
            return QuadraticCost()(states, controls, targets).sum(-1)

    x = torch.tensor([[1.0, -2.0]], dtype=F64)
    U = torch.full((1, H, D), 0.01, dtype=F64)
    targets = torch.zeros(1, H, D, dtype=F64)
    per = HoldController()
    J, cost, states = per.evaluate(x, U, targets)
    expected = QuadraticCost()(states, U, targets)
    assert torch.equal(cost, expected) and torch.equal(J, expected.sum(-1))
    joint = HoldController()
    joint.cost = Joint()
    Jj, costj, _ = joint.evaluate(x, U, targets)
    assert torch.equal(Jj, expected.sum(-1)) and torch.equal(costj, Jj[:, None].expand(1, D))


def test_shift_warm_start_values():
    U = torch.arange(12.0).view(1, 6, 2)
    expected = torch.tensor([[[2.0, 3], [4, 5], [6, 7], [8, 9], [10, 11], [10, 11]]])
    assert torch.equal(shift_warm_start(U), expected)


def test_project_controls_equals_step_by_step_clipping():
    limits = ControlLimits(max_increment=0.2, motor_min=-1.0, motor_max=1.0)
    g = torch.Generator().manual_seed(1)
    U = 0.3 * torch.randn(2, 3, H, D, generator=g, dtype=F64)
    theta = torch.tensor([[0.9, -0.95], [0.0, 1.0]], dtype=F64)
    out = project_controls(U, limits, theta)
    for b in range(2):
        for m in range(3):
            angle = theta[b].clone()
            for k in range(H):
                u = U[b, m, k].clamp(-0.2, 0.2)
                nxt = (angle + u).clamp(-1.0, 1.0)
                assert torch.equal(out[b, m, k], nxt - angle)
                angle = nxt
    assert torch.equal(project_controls(U, limits), U.clamp(-0.2, 0.2))


def test_finite_flags_values():
    x = torch.zeros(2, D)
    bad = x.clone()
    bad[0, 0] = float("nan")
    assert finite_flags(x, x).tolist() == [True, True]
    assert finite_flags(bad, x).tolist() == [False, True]
    assert finite_flags(x, bad).tolist() == [True, False]
    assert finite_flags(x, x, bad).tolist() == [True, True, False]
    limits = ControlLimits()
    assert finite_flags(x, x, x + 3.5, limits).tolist() == [True, True, True]
    assert finite_flags(x, x, x + 3.6, limits).tolist() == [True, True, False]
    assert finite_flags(x, x, bad, limits).tolist() == [True, True, False]


def test_standard_normal_per_batch_and_per_episode_generators():
    like = torch.zeros(1, dtype=F64)
    one = standard_normal((2, 3, 4), torch.Generator().manual_seed(5), like)
    assert torch.equal(one, torch.randn(2, 3, 4, generator=torch.Generator().manual_seed(5),
                                        dtype=F64))
    gens = [torch.Generator().manual_seed(s) for s in (1, 2)]
    per = standard_normal((2, 3, 4), gens, like)
    for b, s in enumerate((1, 2)):
        assert torch.equal(per[b], torch.randn(3, 4, generator=torch.Generator().manual_seed(s),
                                               dtype=F64))
    with pytest.raises(ValueError, match="one torch.Generator or B=2 generators, got 1"):
        standard_normal((2, 3), [torch.Generator()], like)


# ------------------------------------------------------------------------------------------
# compiled.py
# ------------------------------------------------------------------------------------------


def test_canonical_strides():
    t = torch.arange(4.0).view(1, 4)
    odd = t.as_strided((1, 4), (99, 1))  # contiguous by torch's rule, but stride 99
    c = canonical_strides(odd)
    assert c.stride() == (4, 1) and torch.equal(c, t)
    nc = torch.arange(6.0).view(2, 3).t()
    c = canonical_strides(nc)
    assert c.is_contiguous() and c.stride() == (2, 1) and torch.equal(c, nc)
    plain = torch.zeros(2, 3)
    assert canonical_strides(plain) is plain


def test_with_own_code_is_a_distinct_function_with_bound_settings():
    def f(a, b, *, scale):
        return scale * a + b

    g1, g2 = with_own_code(f, "g", {"scale": 2.0}), with_own_code(f, "g", {"scale": 3.0})
    assert g1.__code__ is not g2.__code__ and g1.__name__ == "g"
    assert g1(1.0, 1.0) == 3.0 and g2(1.0, 1.0) == 4.0


def test_compile_candidates(monkeypatch):
    cpp = {"options": {"cpp_wrapper": True}}
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    assert compile_candidates("auto", "cpu") == [{**cpp, "precompile": True}, cpp, {}]
    assert compile_candidates("auto", "cuda") == [{"precompile": True}, {}]
    assert compile_candidates(None, "cpu") == [{"precompile": True}, {}]
    assert compile_candidates("reduce-overhead", "cuda") == [{"mode": "reduce-overhead"}]
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    assert compile_candidates("auto", "cpu") == [cpp, {}]
    assert compile_candidates("auto", "cuda") == [{}]
    assert compile_candidates(None, "cpu") == [{}]
    # fast_tanh: inductor's decomposed tanh in every CPU setting; a mode becomes its options
    # (torch.compile takes one or the other); other devices are left alone.
    tanh = {"cpp.use_decompose_tanh": True}
    assert compile_candidates("auto", "cpu", fast_tanh=True) == [
        {"options": {"cpp_wrapper": True, **tanh}}, {"options": tanh}]
    assert compile_candidates(None, "cpu", fast_tanh=True) == [{"options": tanh}]
    from torch._inductor import list_mode_options
    autotune = compile_candidates("max-autotune-no-cudagraphs", "cpu", fast_tanh=True)
    assert autotune == [{"options": {**list_mode_options("max-autotune-no-cudagraphs"), **tanh}}]
    assert compile_candidates("auto", "cuda", fast_tanh=True) == [{}]
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    assert compile_candidates("auto", "cpu", fast_tanh=True)[0] == {
        "options": {"cpp_wrapper": True, **tanh}, "precompile": True}
    # inline_matvec: inductor's one-row matrix-product pass in every CPU setting, beside the
    # user's own global post-grad passes (an option replaces the global setting per graph).
    from torch._inductor import config as inductor_config

    # and the narrow-product pass after the user's own post-grad passes
    from i2ris_torch.control.narrow_products import NarrowProducts

    matvec = {"post_grad_fusion_options": {"decompose_mm_pass": {}},
              "post_grad_custom_post_pass": (NarrowProducts(),)}
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    assert compile_candidates("auto", "cpu", inline_matvec=True) == [
        {"options": {"cpp_wrapper": True, **matvec}}, {"options": matvec}]
    assert compile_candidates("auto", "cpu", fast_tanh=True, inline_matvec=True)[1] == {
        "options": {**tanh, **matvec}}
    assert compile_candidates("auto", "cuda", inline_matvec=True) == [{}]
    with inductor_config.patch(post_grad_fusion_options={"batch_linear_post_grad": {}}):
        mine = compile_candidates(None, "cpu", inline_matvec=True)
    assert mine == [{"options": {"post_grad_fusion_options": {
        "batch_linear_post_grad": {}, "decompose_mm_pass": {}},
        "post_grad_custom_post_pass": (NarrowProducts(),)}}]
    theirs = NarrowProducts(max_columns=1)  # stands for a user's own global pass
    with inductor_config.patch(post_grad_custom_post_pass=theirs):
        both = compile_candidates(None, "cpu", inline_matvec=True)
    assert both[0]["options"]["post_grad_custom_post_pass"] == (theirs, NarrowProducts())
    only = compile_candidates(None, "cpu", inline_matvec=True, inline_narrow=False)
    assert "post_grad_custom_post_pass" not in only[0]["options"]
    narrow = compile_candidates(None, "cpu", inline_narrow=True)
    assert narrow == [{"options": {"post_grad_custom_post_pass": (NarrowProducts(),)}}]
    # memory_planning: the first setting is tried with pooled buffers first, then as before.
    pooled = compile_candidates("auto", "cpu", memory_planning=True)
    assert pooled == [{"options": {"cpp_wrapper": True, "memory_planning": True}},
                      {"options": {"cpp_wrapper": True}}, {}]
    assert compile_candidates("auto", "cuda", memory_planning=True) == [{}]
    # stack_buffers: ahead-of-time traces of the first C++-wrapper setting only (pooled as
    # with memory_planning where the stack does not fit), before all others
    from i2ris_torch.control.stack_buffers import STACK_OPTION, StackBuffersMarker

    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    stacked = compile_candidates("auto", "cpu", memory_planning=True, stack_buffers=True)
    assert stacked[0] == {"options": {"cpp_wrapper": True, "memory_planning": True,
                                      STACK_OPTION: True,
                                      "post_grad_custom_pre_pass": (StackBuffersMarker(),)},
                          "precompile": True, "stack_buffers": True}
    assert stacked[1:] == compile_candidates("auto", "cpu", memory_planning=True)
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    assert compile_candidates("auto", "cpu", stack_buffers=True) == [cpp, {}]
    # tail_vectorisation=False: inductor's masked loop tails off in every CPU setting
    from i2ris_torch.control.compiled import TAIL_VEC_OPTION

    scalar_tails = compile_candidates("auto", "cpu", tail_vectorisation=False)
    assert scalar_tails == [{"options": {"cpp_wrapper": True, TAIL_VEC_OPTION: False}},
                            {"options": {TAIL_VEC_OPTION: False}}]
    assert compile_candidates("auto", "cuda", tail_vectorisation=False) == [{}]
    no_short = compile_candidates(None, "cpu", inline_narrow=True, inline_short=False)
    assert no_short == [{"options": {"post_grad_custom_post_pass": (
        NarrowProducts(max_short_inner=0),)}}]


def _running_sum(x: torch.Tensor, dim: int) -> torch.Tensor:
    return running_sum(x, dim)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_running_sum_is_cumsum_bit_for_bit_eager_and_compiled(monkeypatch, dtype):
    """Written out as additions in a compiled CPU graph (no aten call, so the graph's buffers
    can go on the stack), accumulated as aten's CPU kernel does: float32 in float64."""
    from torch._functorch import config as functorch_config
    from torch._inductor import config as inductor_config

    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    g = torch.Generator().manual_seed(0)
    cases = [((1, 20, 2), 1), ((3, 8, 20, 2), 2), ((7, 3), 0), ((2, 5, 1), 1), ((2, 65), 1)]
    for shape, dim in cases:
        # One graph per shape and dim (built afresh: no cache), run on every scale: the
        # values do not enter the graph, so rebuilding it per scale tested nothing more.
        fn = CompiledFunction(_running_sum, "RunningSum", mode="auto")
        for scale in (1e-3, 1.0, 1e4):
            x = (scale * torch.randn(shape, generator=g, dtype=torch.float64)).to(dtype)
            want = torch.cumsum(x, dim)
            assert torch.equal(running_sum(x, dim), want)  # eager: cumsum itself
            with inductor_config.patch(fx_graph_cache=False), \
                    functorch_config.patch(enable_autograd_cache=False):
                got = fn(x, dim)
            assert fn.compiled and torch.equal(got, want), (shape, dim, scale)
    if dtype == torch.float32:
        # 1e8 + 1 + 1 + ... in float32 stays 1e8 (its spacing there is 8); aten's float64
        # accumulator reaches 1e8 + 8 after eight ones, and so must the written-out sums.
        x = torch.tensor([[1e8] + [1.0] * 19])
        want = torch.cumsum(x, 1)
        assert want[0, 8] == 1e8 + 8
        fn = CompiledFunction(_running_sum, "RunningSum", mode="auto")
        with inductor_config.patch(fx_graph_cache=False), \
                functorch_config.patch(enable_autograd_cache=False):
            assert torch.equal(fn(x, 1), want)
        assert fn.compiled
    # aten's sum starts at +0: a leading -0.0 gives +0.0; an empty dim gives an empty result
    x = torch.tensor([[-0.0, -0.0, 1.0], [-0.0, 2.0, -2.0]], dtype=dtype)
    fn = CompiledFunction(_running_sum, "RunningSum", mode="auto")
    got = fn(x, 1)
    assert fn.compiled and torch.equal(torch.signbit(got), torch.signbit(torch.cumsum(x, 1)))
    empty = torch.zeros(2, 0, dtype=dtype)
    assert CompiledFunction(_running_sum, "RunningSum", mode="auto")(empty, 1).shape == (2, 0)


def _linear_rows(m: nn.Module, x: torch.Tensor) -> torch.Tensor:
    return m(x)


@pytest.mark.parametrize("inline, rows, inlined", [(True, 1, 2), (False, 1, 0), (True, 8, 0)])
def test_inline_matvec_writes_one_row_linear_layers_as_products_and_sums(
        monkeypatch, inline, rows, inlined):
    """With ``inline_matvec`` inductor writes each ``nn.Linear`` on one row (MPPI's rollout of
    the returned sequence) as a product and a sum instead of a GEMM call, and leaves products
    of several rows alone; the numbers are the eager ones to rounding (float64)."""
    from torch._dynamo.utils import counters
    from torch._functorch import config as functorch_config
    from torch._inductor import config as inductor_config

    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "0")
    torch.manual_seed(0)
    mlp = nn.Sequential(nn.Linear(4, 32), nn.Tanh(), nn.Linear(32, 2)).double()
    x = torch.randn(rows, 4, dtype=F64)
    fn = CompiledFunction(_linear_rows, "Toy", inline_matvec=inline)
    # Caches off: a graph found in inductor's cache would skip the passes and their count.
    with inductor_config.patch(fx_graph_cache=False), \
            functorch_config.patch(enable_autograd_cache=False), torch.no_grad():
        counters.clear()
        out = fn(mlp, x)
        found = counters["inductor"]["decompose_addmm"]
    assert fn.compiled and found == inlined
    torch.testing.assert_close(out, mlp(x), rtol=1e-12, atol=1e-12)


def test_compiled_function_falls_back_once_and_keeps_user_errors(monkeypatch):
    calls = []

    def broken_compile(fn, **kwargs):
        calls.append(kwargs)

        def run(*args, **kw):
            raise RuntimeError("no C++ compiler")

        return run

    monkeypatch.setattr(torch, "compile", broken_compile)
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")

    def double(t, *, k):
        return k * t

    fn = CompiledFunction(double, "Toy", settings={"k": 2.0}, mode="auto")
    other = CompiledFunction(double, "Toy", settings={"k": 3.0}, share_with=fn)
    t = torch.ones(3)
    with pytest.warns(RuntimeWarning, match="Toy: torch.compile failed"):
        assert torch.equal(fn(t), 2.0 * t)
    # ahead of time with the C++ wrapper, then plain torch.compile with and without it
    assert len(calls) == 3 and not fn.compiled and not other.compiled
    assert calls[0]["fullgraph"] and "fullgraph" not in calls[1]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert torch.equal(fn(t), 2.0 * t) and torch.equal(other(t), 3.0 * t)
    assert len(calls) == 3  # never compiled again, the shared instance included

    def user_error(t):
        raise ValueError("bad model")

    bad = CompiledFunction(user_error, "Toy")
    with pytest.raises(ValueError, match="bad model"):
        bad(t)
    assert bad.compiled
    off = CompiledFunction(double, "Toy", settings={"k": 5.0}, enabled=False)
    assert not off.compiled and torch.equal(off(t), 5.0 * t)


def test_shared_instance_inherits_the_compile_mode(monkeypatch):
    """One controller's graphs compile with one mode unless a graph names its own."""
    def double(t):
        return 2.0 * t

    first = CompiledFunction(double, "Toy", mode="auto")
    assert CompiledFunction(double, "Toy", share_with=first).mode == "auto"
    assert CompiledFunction(double, "Toy", mode="default", share_with=first).mode == "default"
    assert CompiledFunction(double, "Toy").mode is None
    tanh = CompiledFunction(double, "Toy", mode="auto", fast_tanh=True)
    assert CompiledFunction(double, "Toy", share_with=tanh).fast_tanh
    assert not CompiledFunction(double, "Toy", fast_tanh=False, share_with=tanh).fast_tanh
    assert not CompiledFunction(double, "Toy").fast_tanh
    # tail_vectorisation: inherited, overridable, and handed to the compiler's settings
    from i2ris_torch.control.compiled import TAIL_VEC_OPTION, Precompiled

    scalar = CompiledFunction(double, "Toy", mode="auto", tail_vectorisation=False)
    assert not CompiledFunction(double, "Toy", share_with=scalar).tail_vectorisation
    assert CompiledFunction(double, "Toy", tail_vectorisation=True,
                            share_with=scalar).tail_vectorisation
    assert CompiledFunction(double, "Toy").tail_vectorisation
    monkeypatch.setenv("I2RIS_TORCH_PRECOMPILE", "1")
    fn = scalar._compiled_for("cpu")  # built, not yet traced
    assert isinstance(fn, Precompiled) and fn.options["options"][TAIL_VEC_OPTION] is False


def test_cost_weights_are_1d_buffers_and_old_0d_state_dicts_load():
    """Scalar weights are (1,) buffers (a 0-d float64 buffer is an .item() guard per compiled
    call); a state dict saved with 0-d weights still loads, and the cost is the same."""
    cost = QuadraticCost(0.3, 0.7, 11.0)
    assert cost.state_weight.shape == (1,) and cost.terminal_weight.dtype == torch.float64
    old = {k: v.reshape(()) for k, v in cost.state_dict().items()}
    loaded = QuadraticCost()
    loaded.load_state_dict(old)
    states, controls = torch.randn(3, 5, 2), torch.randn(3, 5, 2)
    targets = torch.zeros(3, 5, 2)
    assert torch.equal(loaded(states, controls, targets), cost(states, controls, targets))
    assert repr(loaded) == "QuadraticCost(Q=0.3, R=0.7, Q_H=11.0)"


def _dof_update(U: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    # A row-major rollout's state update: (M, D = 2) slices of (M, H, D), D innermost. At
    # least 10 operations: inductor leaves a loop shorter than a quarter vector with fewer
    # unvectorised anyway (its select_tiling; 2 < 16 / 4 on AVX-512).
    g = 60.0 + 10.0 * torch.tanh(0.5 * U[:, 5] + 0.1 * x)
    return x + U[:, 3] * g - 0.25 * U[:, 7] * U[:, 7] + 0.01 * x * x


@pytest.mark.parametrize("tails", [True, False])
def test_tail_vectorisation_switch_reaches_the_generated_code(tails):
    """``tail_vectorisation=False`` compiles the 2-lane DoF loop as scalar code (no masked
    ``loadu(ptr, 2)``), with the same numbers as eager (docs/method.md §5)."""
    from torch._inductor import config as inductor_config
    from torch._inductor.cpu_vec_isa import pick_vec_isa
    from torch._inductor.utils import run_and_get_code

    from i2ris_torch.control.compiled import compile_candidates

    if not pick_vec_isa():
        pytest.skip("inductor finds no vector ISA here: no vector code either way")
    options = compile_candidates(None, "cpu", tail_vectorisation=tails)[0].get("options", {})
    torch._dynamo.reset()
    g = torch.Generator().manual_seed(0)
    U, x = torch.randn(64, 20, 2, generator=g), torch.randn(64, 2, generator=g)
    fn = torch.compile(_dof_update, dynamic=False, options=options)
    with inductor_config.patch(force_disable_caches=True), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out, code = run_and_get_code(fn, U, x)
    torch._dynamo.reset()
    torch.testing.assert_close(out, _dof_update(U, x), rtol=1e-6, atol=1e-5)
    masked = "static_cast<int64_t>(2L));" in "".join(code)
    assert masked == tails
