"""Closed loop: plants and the simulation loop."""

from .plant import Plant
from .pinocchio_plant import PinocchioPlant

__all__ = ["Plant", "PinocchioPlant"]
