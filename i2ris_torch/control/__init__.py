"""Controllers: MPPI, gradient MPC, their base class and the tracking cost."""

from .base import Controller, project_controls
from .cost import QuadraticCost

__all__ = ["Controller", "QuadraticCost", "project_controls"]
