"""What every controller shares: validation, rollout, cost broadcasting, warm start, limits.

A controller owns its model (any module satisfying :class:`~i2ris_torch.types.Dynamics`),
its cost and its actuator limits. :meth:`ControllerBase.forward` validates the inputs at the
public boundary, calls the subclass hook :meth:`ControllerBase._solve` and, once the inputs
are known to be finite, writes the new warm start. The pure functions below
(:func:`rollout`, :func:`per_dof_cost`, :func:`shift_warm_start`, :func:`finite_flags`,
:func:`project_controls`) are tensor-in, tensor-out, so they also run inside a compiled graph.

Key symbols: ``B`` episodes, ``M`` samples, ``H`` horizon, ``D`` DoFs.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import ClassVar

import torch
from torch import Tensor, nn

from ..config import ControlLimits
from ..types import Controller as Controller  # the protocol; re-exported for older imports
from ..types import ControlResult, resize_to_saved, whole_number

__all__ = [
    "ControllerBase",
    "GeneratorLike",
    "check_generator_like",
    "Solution",
    "check_cost_value",
    "finite_flags",
    "per_dof_cost",
    "project_controls",
    "RUNNING_SUM_MAX",
    "rollout",
    "running_sum",
    "shift_warm_start",
    "standard_normal",
    "draw_per_episode",
]

#: One generator for the batch, one per episode, or the global generator (``None``).
GeneratorLike = torch.Generator | Sequence[torch.Generator] | None


def project_controls(U: Tensor, limits: ControlLimits, theta: Tensor | None = None) -> Tensor:
    """Project increments onto the actuator limits (``docs/method.md`` §1).

    Every increment is clipped to ``±max_increment``; when ``theta`` is given the motor
    angle ``theta + cumsum(u)`` is also kept inside ``[motor_min, motor_max]`` by clipping the
    running angle step by step, exactly what the plant would do.

    Args:
        U: ``(B, ..., H, D)`` increments [rad].
        limits: the actuator limits.
        theta: ``(B, D)`` current motor angles [rad] or ``None``.

    Returns:
        ``(B, ..., H, D)`` feasible increments.
    """
    U = U.clamp(-limits.max_increment, limits.max_increment)
    if theta is None:
        return U
    # Broadcast theta (B, D) over any sample dims between B and H.
    view = (theta.shape[0],) + (1,) * (U.ndim - 3) + (theta.shape[-1],)
    angle = theta.to(U.dtype).reshape(view)
    out = []
    for k in range(U.shape[-2]):
        nxt = (angle + U[..., k, :]).clamp(limits.motor_min, limits.motor_max)
        out.append(nxt - angle)
        angle = nxt
    return torch.stack(out, dim=-2)


def rollout(dynamics: Callable[[Tensor, Tensor], Tensor], x: Tensor, U: Tensor, *,
            samples_innermost: bool = False) -> Tensor:
    """Predicted states ``x_1 .. x_H`` under ``x_{k+1} = dynamics(x_k, u_k)``.

    Args:
        dynamics: ``dynamics(x, u) -> x_next`` for ``(B, ..., D)`` inputs.
        x: ``(B, D)`` start, broadcast over the sample dims of ``U``.
        U: ``(B, M, H, D)`` sample sequences or ``(B, H, D)`` one sequence per episode.
        samples_innermost: for ``(B, M, H, D)`` samples, stack the states as ``(B, H, D, M)``
            memory (a permuted view is returned), the layout of MPPI's samples-innermost
            step (docs/method.md §5); the same values.

    Returns:
        states of the shape of ``U``: ``(B, M, H, D)`` or ``(B, H, D)``.
    """
    xk = x
    if U.ndim > 3:  # (B, D) -> (B, 1, .., D) -> (B, M, .., D), a view
        for _ in range(U.ndim - 3):
            xk = xk.unsqueeze(1)
        xk = xk.expand(*U.shape[:-2], x.shape[-1])
    states = []
    for k in range(U.shape[-2]):
        nxt = dynamics(xk, U[..., k, :])
        if k == 0 and not isinstance(nxt, Tensor):
            raise TypeError(f"dynamics(x, u) must return a tensor, got {type(nxt).__name__}")
        if k == 0 and nxt.shape != xk.shape:  # static under compile: no graph op
            raise ValueError(
                f"dynamics(x, u) must return shape {tuple(xk.shape)}, got {tuple(nxt.shape)}"
            )
        if k == 0 and not nxt.is_floating_point():
            raise TypeError(f"dynamics(x, u) must return floating-point states, got {nxt.dtype}")
        if k == 0 and nxt.dtype != xk.dtype:
            # Another dtype would pass silently into the costs and the returned controls (a
            # float64 model under a float32 controller gave float64 u); static under compile.
            raise TypeError(f"dynamics(x, u) must return states in x's dtype {xk.dtype}, got "
                            f"{nxt.dtype} (convert the model, e.g. model.to({xk.dtype}))")
        states.append(nxt)
        xk = nxt
    if samples_innermost and U.ndim == 4:
        # Each x_k (B, M, D) as (B, D, M), stacked along H: (B, H, D, M) memory.
        return torch.stack([s.transpose(1, 2) for s in states], dim=1).permute(0, 3, 1, 2)
    return torch.stack(states, dim=U.ndim - 2)


def per_dof_cost(cost: Tensor, shape: Sequence[int]) -> Tensor:
    """A cost broadcast to per DoF: ``(..., D)`` passes, a joint ``(...,)`` is repeated over D.

    DoFs are decoupled (``docs/method.md`` §1), so costs are reported per DoF; a joint cost is
    the same number on every DoF.

    Args:
        cost: what the cost module returned.
        shape: the per-DoF shape ``(..., D)``, e.g. ``(B, M, D)`` or ``(B, D)``.

    Returns:
        ``(..., D)`` cost (a view when broadcast).
    """
    check_cost_value(cost)
    shape = tuple(shape)
    if cost.shape == shape[:-1]:
        return cost.unsqueeze(-1).expand(shape)
    if cost.shape != shape:
        raise ValueError(
            f"cost must return one value per leading entry of the states it was given, "
            f"{shape[:-1]} here (joint), or one per DoF, {shape}; got {tuple(cost.shape)}"
        )
    return cost


def check_cost_value(cost: object) -> None:
    """Raise a ``TypeError`` unless the cost module returned a floating-point tensor.

    Static under compile (type and dtype are known while tracing): no graph op. Without it a
    float return fails inside the controllers on a missing ``.shape``, and an integer tensor
    in the softmin's exponent or in autograd, with messages that do not name the cost.
    """
    if not isinstance(cost, Tensor):
        raise TypeError("cost(states, controls, targets) must return a tensor, got "
                        f"{type(cost).__name__}")
    if not cost.is_floating_point():
        raise TypeError("cost(states, controls, targets) must return a floating-point "
                        f"tensor, got {cost.dtype}")


def shift_warm_start(U: Tensor) -> Tensor:
    """``(B, H, D)`` warm start for the next step: ``U`` shifted left, last control repeated.

    Repeating the last control holds the final increment rate rather than stopping abruptly;
    the tail is re-optimised (or resampled) at the next step anyway.
    """
    return torch.cat([U[:, 1:], U[:, -1:]], dim=1)


#: Longest dim :func:`running_sum` writes out as additions (longer ones stay ``cumsum``).
RUNNING_SUM_MAX = 64


def running_sum(x: Tensor, dim: int) -> Tensor:
    """``x.cumsum(dim)``, written out as additions inside a compiled CPU graph.

    In a graph inductor compiles for the CPU, ``cumsum`` is a call of aten's kernel, and a
    graph with such a call keeps every buffer on the heap (``control/stack_buffers.py``;
    ``docs/method.md`` §5, stack buffers). Written out, the sums fuse with the code around
    them. The numbers are aten's bit for bit: like its CPU kernel, the elements are added in
    order to a sum that starts at +0, float32 accumulated in float64 and each sum rounded
    once. Eagerly (one kernel instead of ``3n`` small ops), on other devices, for other
    dtypes, for empty dims and for dims longer than :data:`RUNNING_SUM_MAX` it is ``cumsum``
    itself.

    Args:
        x: tensor with the summed dim of length ``n``.
        dim: the dim to sum along.
    """
    n = x.shape[dim]
    if (not torch.compiler.is_compiling() or x.device.type != "cpu" or n > RUNNING_SUM_MAX
            or n == 0 or x.dtype not in (torch.float32, torch.float64)):
        return x.cumsum(dim)
    parts = x.unbind(dim)
    # aten starts from +0, so a leading -0.0 sums to +0.0 there too.
    acc = parts[0].to(torch.float64) + 0.0
    sums = [acc.to(x.dtype)]
    for part in parts[1:]:
        acc = acc + part.to(torch.float64)
        sums.append(acc.to(x.dtype))
    return torch.stack(sums, dim)


def check_generator_like(name: str, value: object) -> None:
    """Raise a ``TypeError`` naming ``name`` unless ``value`` is a :data:`GeneratorLike`: one
    ``torch.Generator``, a sequence of them or ``None``."""
    if value is None or isinstance(value, torch.Generator):
        return
    if (not isinstance(value, Sequence) or isinstance(value, str)
            or not all(isinstance(g, torch.Generator) for g in value)):
        raise TypeError(f"{name} must be a torch.Generator, a sequence of them or None, got "
                        f"{type(value).__name__}")


def standard_normal(shape: tuple[int, ...], generator: GeneratorLike, like: Tensor) -> Tensor:
    """``N(0, 1)`` noise of ``shape = (B, ...)`` in ``like``'s dtype, on ``like``'s device.

    One generator draws the whole batch in one call; ``B`` generators draw one episode each
    (so that a batched run reproduces per-episode runs). A generator on another device than
    ``like`` draws there and the noise is copied over. Drawn eagerly, outside any compiled
    graph: generators do not compile, and compiled and eager steps then see the same noise.
    """
    return draw_per_episode(
        generator, shape[0], like.device,
        lambda g, device, n: torch.randn((n, *shape[1:]), generator=g, device=device,
                                         dtype=like.dtype))


def draw_per_episode(generator: GeneratorLike, batch: int, device: torch.device,
                     draw: Callable[[torch.Generator | None, torch.device, int], Tensor]
                     ) -> Tensor:
    """``(batch, ...)`` random numbers on ``device`` from ``draw(g, g_device, n) -> (n, ...)``:
    one call for the batch with one generator (on the generator's device, copied over) or
    the global one (``None``), or one call per episode with ``batch`` generators (episode
    ``b``'s numbers then come from generator ``b`` alone). What :func:`standard_normal` and
    the counter noise's keys share."""
    if generator is None:
        return draw(None, device, batch)
    if isinstance(generator, torch.Generator):
        out = draw(generator, generator.device, batch)
        return out if out.device == device else out.to(device)  # a no-op .to: ~1 µs
    check_generator_like("generator", generator)
    if len(generator) != batch:
        raise ValueError(
            f"generator must be one torch.Generator or B={batch} generators, "
            f"got {len(generator)}"
        )
    return torch.cat([draw(g, g.device, 1).to(device) for g in generator])


def finite_flags(x: Tensor, target: Tensor, theta: Tensor | None = None,
                 limits: ControlLimits | None = None) -> Tensor:
    """``(2,)`` bool: ``x`` all finite, ``target`` all finite (one tensor, one host read);
    ``(3,)`` with ``theta``'s flag last when it is given: all finite and, with ``limits``,
    inside ``[motor_min, motor_max]``. A motor angle outside its range cannot come from the
    robot, and :func:`project_controls` would then step back into the range at once, past
    ``max_increment``."""
    flags = [torch.isfinite(x).all(), torch.isfinite(target).all()]
    if theta is not None:
        if limits is None:
            flags.append(torch.isfinite(theta).all())
        else:  # NaN and inf fail the comparisons as well (the range is finite)
            flags.append(((theta >= limits.motor_min) & (theta <= limits.motor_max)).all())
    return torch.stack(flags)


#: What :meth:`ControllerBase._solve` returns: ``(result, buffers, inputs_finite)`` with
#: ``result`` the step's :class:`~i2ris_torch.types.ControlResult`, ``buffers`` the new
#: controller state (``"U"``: the shifted warm start ``(B, H, D)``, ...) that
#: :meth:`ControllerBase.forward` writes only once the inputs passed every check, and
#: ``inputs_finite`` the ``(2,)`` flags of :func:`finite_flags` computed inside the step (for
#: controllers with ``_finite_in_step``) or ``None``. A plain tuple: a NamedTuple costs half
#: a microsecond more per step, which the smallest compiled problems notice.
Solution = tuple[ControlResult, dict[str, Tensor], Tensor | None]


class ControllerBase(nn.Module, ABC):
    """Base class: ``reset(batch_size)`` then ``forward(x, target, generator, theta)`` per step.

    ``forward`` checks shapes, finiteness and the warm-start buffer, then calls the hook
    ``_solve(x, target, generator, theta) -> Solution`` with ``target`` as given (``(B, D)``
    held over the horizon, ``(B, H, D)`` preview). A subclass whose hot path is one compiled
    graph sets ``_finite_in_step = True`` and returns :func:`finite_flags` from the graph:
    the check then costs one host read for both tensors instead of two syncs up front
    (``docs/method.md`` §11, per-op overhead); the error raised and the rule that nothing is
    updated on bad input are the same either way.

    Args:
        dynamics: module with ``dynamics(x, u) -> x_next`` for ``(..., D)`` inputs.
        cost: ``cost(states, controls, targets) -> (..., D)`` per DoF or ``(...,)`` joint.
        horizon: H.
        limits: actuator limits kept by every returned (and sampled) sequence.

    Buffers:
        U: ``(B, H, D)`` warm start of the next call (empty until :meth:`reset` or the first
            call, which sizes it from ``x``).
    """

    U: Tensor
    #: True: ``_solve`` returns the finiteness flags computed in its graph.
    _finite_in_step: ClassVar[bool] = False
    #: Per-episode buffers that take the saved batch size in ``load_state_dict``.
    _EPISODE_BUFFERS: ClassVar[tuple[str, ...]] = ("U",)

    def __init__(
        self, dynamics: nn.Module, cost: nn.Module, horizon: int, limits: ControlLimits
    ) -> None:
        super().__init__()
        if not callable(dynamics):
            raise ValueError("dynamics must be callable as dynamics(x, u) -> x_next")
        if not callable(cost):
            raise ValueError("cost must be callable as cost(states, controls, targets) -> "
                             f"(..., D) or (...,), got {type(cost).__name__}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if not isinstance(limits, ControlLimits):
            raise ValueError(f"limits must be a ControlLimits, got {type(limits).__name__}")
        self.dynamics = dynamics
        self.cost = cost
        self.horizon = int(horizon)
        self.limits = limits
        self.register_buffer("U", torch.zeros(0, self.horizon, 0))

    # ------------------------------------------------------------------------------------
    # State
    # ------------------------------------------------------------------------------------

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs) -> None:  # noqa: ANN001
        # A state saved for another batch size loads into a fresh controller (empty buffers
        # until reset), as the identifier's and the estimator's do; a saved U of another
        # horizon stays load_state_dict's size-mismatch error.
        saved = state_dict.get(prefix + "U")
        same_horizon = (not isinstance(saved, Tensor)
                        or (saved.ndim == 3 and saved.shape[1] == self.horizon))
        names = [n for n in self._EPISODE_BUFFERS if n != "U" or same_horizon]
        resize_to_saved(self, state_dict, prefix, names)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def reset(self, batch_size: int, num_dofs: int = 2) -> None:
        """Forget the warm start: zeros ``(batch_size, H, num_dofs)``.

        Args:
            batch_size: B.
            num_dofs: D (2: pitch, yaw).
        """
        batch_size = whole_number("batch_size", batch_size)
        num_dofs = whole_number("num_dofs", num_dofs)
        if batch_size < 1 or num_dofs < 1:
            raise ValueError(
                f"batch_size and num_dofs must be >= 1, got {batch_size}, {num_dofs}"
            )
        self.U = self.U.new_zeros(batch_size, self.horizon, num_dofs)

    def _nominal(self, x: Tensor) -> Tensor:
        """The warm start ``U (B, H, D)`` in ``x``'s dtype and device.

        An empty buffer (before the first :meth:`reset`) is sized by ``reset(B, D)``; a buffer
        of another shape is an error naming the fix.
        """
        B, D = x.shape
        U: Tensor = self._buffers["U"]  # type: ignore[assignment]  # dict read: ~0.4 µs less
        if U.shape != (B, self.horizon, D):
            if U.numel() != 0 or U.shape[0] not in (0, B) or U.shape[-1] not in (0, D):
                raise ValueError(
                    f"x has shape {tuple(x.shape)} but the controller holds U of shape "
                    f"{tuple(U.shape)}; call reset(batch_size={B}, num_dofs={D})"
                )
            self.reset(B, D)
            U = self.U
        if U.dtype != x.dtype or U.device != x.device:
            U = U.to(x)
        return U

    # ------------------------------------------------------------------------------------
    # Model and cost
    # ------------------------------------------------------------------------------------

    def rollout(self, x: Tensor, U: Tensor) -> Tensor:
        """States ``(B, [M,] H, D)`` predicted by the model from ``x (B, D)`` under ``U``."""
        return rollout(self.dynamics, x, U)

    def evaluate(self, x: Tensor, U: Tensor, targets: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Cost of given sequences under the controller's model and cost.

        Args:
            x: ``(B, D)`` start [deg].
            U: ``(B, H, D)`` (or ``(B, M, H, D)``) increments [rad].
            targets: ``(B, H, D)`` desired states [deg], broadcastable to the states.

        Returns:
            objective ``(B,)`` (the joint cost, or the sum of the per-DoF costs), per-DoF
            cost ``(B, D)`` and states ``(B, H, D)`` (with ``M`` after ``B`` for samples).
        """
        states = rollout(self.dynamics, x, U)
        raw = self.cost(states, U, targets)
        cost = per_dof_cost(raw, states.shape[:-2] + states.shape[-1:])
        objective = raw if raw.ndim == cost.ndim - 1 else cost.sum(-1)
        return objective, cost, states

    # ------------------------------------------------------------------------------------
    # Public step
    # ------------------------------------------------------------------------------------

    def expand_target(self, x: Tensor, target: Tensor) -> Tensor:
        """``(B, D)`` target held over the horizon (the paper, ``docs/method.md`` §11) or a
        ``(B, H, D)`` preview, as ``(B, H, D)`` (a view for a held target)."""
        self._check_target(x, target)
        if target.ndim == 2:
            return target.unsqueeze(1).expand(-1, self.horizon, -1)
        return target

    def _check_target(self, x: Tensor, target: Tensor) -> None:
        B, D = x.shape
        if target.shape == x.shape or target.shape == (B, self.horizon, D):
            return
        if target.ndim == 2:
            raise ValueError(
                f"target must have shape {tuple(x.shape)} or (B, H={self.horizon}, D), "
                f"got {tuple(target.shape)}"
            )
        if target.ndim == 3:
            raise ValueError(
                f"preview target must have shape {(B, self.horizon, D)}, "
                f"got {tuple(target.shape)}"
            )
        raise ValueError(f"target must be (B, D) or (B, H, D), got {tuple(target.shape)}")

    def validate(self, x: Tensor, target: Tensor, theta: Tensor | None = None) -> None:
        """Shape and dtype checks of :meth:`forward`'s inputs (finiteness is checked apart).

        Raises:
            ValueError: naming the argument, the expected and the given shape.
        """
        if not (isinstance(x, Tensor) and isinstance(target, Tensor)
                and (theta is None or isinstance(theta, Tensor))):
            for name, value in (("x", x), ("target", target), ("theta", theta)):
                if not isinstance(value, Tensor) and (value is not None or name != "theta"):
                    raise TypeError(f"{name} must be a torch.Tensor, got "
                                    f"{type(value).__name__}")
        if x.ndim != 2 or 0 in x.shape:
            raise ValueError(f"x must have shape (B, D) with B, D >= 1, got {tuple(x.shape)}")
        if not x.is_floating_point():
            raise ValueError(f"x must be a floating-point tensor, got {x.dtype}")
        B, D = x.shape
        shape = target.shape
        if shape != (B, D) and shape != (B, self.horizon, D):
            self._check_target(x, target)  # raises the message for this shape
        if theta is not None and theta.shape != x.shape:
            raise ValueError(f"theta must have shape {tuple(x.shape)}, got {tuple(theta.shape)}")

    @staticmethod
    def raise_if_not_finite(flags: Tensor) -> None:
        """Raise for non-finite inputs given ``finite_flags(x, target[, theta])`` (one host
        read)."""
        ok = flags.tolist()
        if not ok[0]:
            raise ValueError("x contains NaN or inf; pass a finite state estimate")
        if not ok[1]:
            raise ValueError("target contains NaN or inf")
        if len(ok) > 2 and not ok[2]:
            raise ValueError("theta contains NaN or inf, or angles outside the motor range "
                             "(limits.motor_min, limits.motor_max); pass the robot's motor "
                             "angles")

    def forward(
        self,
        x: Tensor,
        target: Tensor,
        generator: GeneratorLike = None,
        theta: Tensor | None = None,
    ) -> ControlResult:
        """One control step.

        Args:
            x: ``(B, D)`` current state (measurement or estimate) [deg].
            target: ``(B, D)`` held over the horizon, or ``(B, H, D)`` preview [deg].
            generator: source of randomness (sampling controllers): one generator, ``B``
                generators (one per episode) or ``None``.
            theta: ``(B, D)`` current motor angles [rad]; when given, the motor range is kept.

        Returns:
            :class:`~i2ris_torch.types.ControlResult` with ``u (B, D)`` to apply. Nothing is
            updated when a check fails.
        """
        self.validate(x, target, theta)
        in_step = self._finite_in_step
        if not in_step:
            self.raise_if_not_finite(finite_flags(x, target, theta, self.limits))
        result, buffers, flags = self._solve(x, target, generator, theta)
        if in_step:
            if flags is None:
                raise RuntimeError(f"{type(self).__name__}._solve returned no finiteness flags")
            if not all(flags.tolist()):  # the one host read of the step
                self.raise_if_not_finite(flags)
        # Plain dict writes: nn.Module.__setattr__ costs microseconds per call.
        self._buffers.update(buffers)
        return result

    @abstractmethod
    def _solve(
        self, x: Tensor, target: Tensor, generator: GeneratorLike, theta: Tensor | None
    ) -> Solution:
        """Hook: ``x (B, D)``, ``target (B, D)`` or ``(B, H, D)`` (validated) -> Solution."""
