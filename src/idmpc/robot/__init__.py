"""Robot layer: a Pinocchio model plus the passive-joint selection S̄."""

from .robot import Robot
from .arm import planar_arm

__all__ = ["Robot", "planar_arm"]
