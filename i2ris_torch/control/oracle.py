"""A one-step oracle with the simulated plant's exact model: the bound of ``docs/method.md`` §10.

Key symbols::

    B  episodes     G  grid points per search     D  degrees of freedom

No real controller can do this: the oracle reads the plant's hidden state (motor angles and,
for the hysteresis plant, the play states) and its noise-free output map ``m(p(theta)) +
load(m)``. Per DoF it finds the motor angle ``theta*`` whose noise-free output is closest to
the next reference point (searched up to ``reach`` increments away, so that a reversal sees
the far side of the play band, where a one-step search finds every increment equally bad)
and moves towards it by at most the increment limit: ``u = clip(theta* - theta, -a, a)``.
In the output form of the plant (``disturbance: output``, ``docs/method.md`` §2) the state
is that output plus fresh process noise, so where ``theta*`` is within reach no controller
does better at that point in expectation; what is left is the increment limit (a reversal
must cross the play band) and the motor range. The oracle does not plan ahead (a controller
with preview could load the play band before a reversal), so its ratio is the level a
controller reaches with the plant's exact model, not a strict lower bound.

The search is coordinate-wise over the DoFs (a tip angle may depend on every motor, as with
the coupled plant; the other DoFs at their chosen increments), on a grid of ``G`` points
refined twice around the best one, for ``rounds`` sweeps; ties go to the smaller move.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..config import ControlLimits
from ..models.hysteresis import HysteresisPlant
from ..models.plant import I2RISPlant
from ..types import ControlResult, require_instance, require_tensor, whole_number

__all__ = ["PlantOracle"]


class PlantOracle:
    """The one-step oracle controller (module docstring) for ``I2RISPlant`` or
    ``HysteresisPlant`` in the output form.

    Args:
        plant: the plant of the closed loop; read, never changed.
        limits: actuator limits (the run's ``RunConfig.limits``).
        grid: ``G`` increments per coarse search (odd, so that 0 is a candidate).
        rounds: coordinate sweeps over the DoFs.
        reach: how far ``theta*`` is searched, in increment limits.

    A plain object, not an ``nn.Module``: it holds the plant without owning it (``.to()`` of
    a module would convert the plant). ``oracle(x, target, generator=None, theta=None)``
    ignores ``x`` and ``theta`` (it reads the plant) and returns
    :class:`~i2ris_torch.types.ControlResult` with ``U (B, 1, D)``, ``predicted (B, 1, D)``
    the noise-free output and ``cost (B, D)`` its squared error.
    """

    horizon = 1

    def __init__(self, plant: I2RISPlant | HysteresisPlant, limits: ControlLimits | None = None,
                 grid: int = 401,
                 rounds: int = 2, reach: float = 8.0) -> None:
        if getattr(getattr(plant, "cfg", None), "disturbance", None) != "output":
            raise ValueError("PlantOracle needs a plant in the output form "
                             "(plant.disturbance: output)")
        grid, rounds = whole_number("grid", grid), whole_number("rounds", rounds)
        if grid < 3 or grid % 2 == 0:
            raise ValueError(f"grid must be an odd integer >= 3, got {grid}")
        if rounds < 1:
            raise ValueError(f"rounds must be >= 1, got {rounds}")
        if (isinstance(reach, bool) or not isinstance(reach, int | float)
                or not 1.0 <= reach < math.inf):  # a NaN reach gave NaN increments
            raise ValueError(f"reach must be a finite number >= 1 (increments), got {reach!r}")
        if limits is not None:
            require_instance("limits", limits, ControlLimits)
        self.plant: I2RISPlant | HysteresisPlant = plant
        self.limits = ControlLimits() if limits is None else limits
        self.grid, self.rounds, self.reach = grid, rounds, reach

    def reset(self, batch_size: int) -> None:
        """Nothing to forget: the oracle has no warm start."""

    def _output(self, theta: Tensor) -> Tensor:
        """Noise-free output ``(B, G, D)`` after moving the motors to ``theta (B, G, D)``."""
        p = self.plant
        if isinstance(p, I2RISPlant):  # the static plant: the output is a function of theta
            return p.noise_free_output(theta)
        return p.noise_free_output(p.advance_play(p.play.unsqueeze(1).to(theta), theta))

    @torch.no_grad()
    def __call__(self, x: Tensor, target: Tensor, generator: torch.Generator | None = None,
                 theta: Tensor | None = None) -> ControlResult:
        """The increment whose noise-free output is closest to ``target``'s next point."""
        lim = self.limits
        th0 = self.plant.theta.double()
        B, D = th0.shape
        if B == 0:
            raise ValueError("call plant.reset(batch_size, ...) before the oracle")
        require_tensor("x", x)
        require_tensor("target", target)
        if target.shape not in ((B, D), (B, target.shape[1] if target.ndim == 3 else -1, D)):
            raise ValueError(f"target must have shape ({B}, {D}) or ({B}, H, {D}) for the "
                             f"plant's {B} episodes, got {tuple(target.shape)}")
        ref = (target[:, 0] if target.ndim == 3 else target).to(th0)  # (B, D)
        if not bool(torch.isfinite(ref).all()):
            raise ValueError("target contains NaN or inf")
        a = lim.max_increment
        u = th0.new_zeros(B, D)
        steps = torch.linspace(-1.0, 1.0, self.grid, dtype=th0.dtype, device=th0.device)
        for _ in range(self.rounds):
            for d in range(D):
                # Search the move v to theta* on [-reach a, reach a]; apply clip(v, -a, a).
                centre, half = th0.new_zeros(B), th0.new_full((B,), self.reach * a)
                for _level in range(3):  # coarse grid, then two refinements around the best
                    cand = centre.unsqueeze(1) + half.unsqueeze(1) * steps  # (B, G)
                    trial = u.unsqueeze(1).repeat(1, self.grid, 1)  # (B, G, D)
                    trial[:, :, d] = cand
                    out = self._output((th0.unsqueeze(1) + trial).clamp(lim.motor_min,
                                                                        lim.motor_max))
                    err = (out[:, :, d] - ref[:, d:d + 1]).square()  # (B, G)
                    err = err + 1e-12 * cand.abs()  # a flat stretch: the smaller move
                    centre = cand.gather(1, err.argmin(1, keepdim=True)).squeeze(1)
                    half = half * (4.0 / (self.grid - 1))
                u[:, d] = centre.clamp(-a, a)
        theta_new = (th0 + u).clamp(lim.motor_min, lim.motor_max)
        u = theta_new - th0  # what the plant will apply
        pred = self._output(theta_new.unsqueeze(1))[:, 0]
        dtype = x.dtype
        return ControlResult(u=u.to(dtype), U=u.unsqueeze(1).to(dtype),
                             cost=(pred - ref).square().to(dtype),
                             predicted=pred.unsqueeze(1).to(dtype))
