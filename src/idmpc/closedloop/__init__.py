"""Closed loop: plants, the simulation loop and its log.

``MujocoPlant`` lives in :mod:`idmpc.closedloop.mujoco_plant` (imported on use:
it loads MuJoCo and sets ``MUJOCO_GL=egl`` for offscreen rendering).
"""

from .disturbance_observer import DisturbanceCompensation, MomentumObserver
from .log import Log
from .pinocchio_plant import PinocchioPlant
from .plant import Plant
from .simulate import ClosedLoopError, simulate

__all__ = ["Plant", "PinocchioPlant", "Log", "simulate", "ClosedLoopError", "MomentumObserver",
           "DisturbanceCompensation"]
