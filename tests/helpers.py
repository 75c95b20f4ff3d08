"""Shared test helpers: toy models and plants with closed-form behaviour.

Every test that needs a linear model or a minimal plant takes it from here, so the toy
systems are defined once.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from i2ris_torch.config import MPCConfig
from i2ris_torch.types import PlantStep

__all__ = ["LinearModel", "LinearPlant"]


class LinearModel(nn.Module):
    """``x_next = x + g·u`` per DoF [deg/rad]: the dynamics protocol in closed form.

    ``learnable=True`` makes ``g`` an ``nn.Parameter`` so a test can check that a controller
    never writes ``.grad`` to a model's parameters.
    """

    def __init__(self, gain: Sequence[float] = (20.0, 18.0), learnable: bool = False) -> None:
        super().__init__()
        g = torch.tensor(list(gain), dtype=torch.float64)
        if learnable:
            self.gain = nn.Parameter(g)
        else:
            self.register_buffer("gain", g)

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        """``(..., D), (..., D) -> (..., D)``."""
        return x + self.gain.to(x.dtype) * u


class LinearPlant:
    """A plain plant class (no ``nn.Module``): ``x[k+1] = x[k] + g·u + w``, ``w ~ N(0, q)``,
    the camera adds ``N(0, r)``; it satisfies :class:`i2ris_torch.types.Plant`."""

    def __init__(self, gain: Sequence[float] = (20.0, 18.0), q: float = 0.04,
                 r: float = 0.01) -> None:
        self.gain, self.q, self.r = torch.tensor(list(gain), dtype=torch.float64), q, r
        self.gen: torch.Generator | None = None

    def _out(self) -> PlantStep:
        noise = torch.randn(self.x.shape, generator=self.gen, dtype=torch.float64)
        var = torch.full_like(self.x, self.q)
        return PlantStep(self.x + self.r**0.5 * noise, self.theta, self.x, self.x_model, var)

    def reset(self, batch_size: int, theta0: Tensor | None = None,
              generator: torch.Generator | None = None) -> PlantStep:
        self.gen = generator
        D = self.gain.numel()
        self.theta = torch.zeros(batch_size, D, dtype=torch.float64) if theta0 is None \
            else theta0.double().clone()
        self.x_model = self.gain * self.theta
        self.x = self.x_model.clone()
        return self._out()

    def step(self, u: Tensor) -> PlantStep:
        u = u.double()
        self.theta = self.theta + u
        self.x_model = self.gain * self.theta
        w = torch.randn(self.x.shape, generator=self.gen, dtype=torch.float64) * self.q**0.5
        self.x = self.x + self.gain * u + w
        return self._out()


def eager_cfg(**kw: Any) -> MPCConfig:
    """``MPCConfig(compile=False, **kw)``. The compiled solver is the default; the tests of the
    method run eagerly, and the compiled graphs are checked against the eager numbers."""
    return MPCConfig(compile=False, **kw)
