"""Controllers: MPPI, gradient MPC, their shared base and the tracking cost.

``ControllerBase`` (:mod:`.base`) holds what both controllers share; the controller protocol
the closed loop talks to is :class:`i2ris_torch.types.Controller`. :mod:`.compiled` is the
compile-with-eager-fallback both use, :mod:`.optim` the batched optimisers of the MPC.
"""

from .base import ControllerBase, project_controls, rollout
from .cost import QuadraticCost

__all__ = ["ControllerBase", "QuadraticCost", "project_controls", "rollout"]
