"""Closed loop: plants, the simulation loop and its log."""

from .log import Log
from .pinocchio_plant import PinocchioPlant
from .plant import Plant
from .simulate import ClosedLoopError, simulate

__all__ = ["Plant", "PinocchioPlant", "Log", "simulate", "ClosedLoopError"]
