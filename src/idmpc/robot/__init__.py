"""Robot layer: a Pinocchio model plus the passive-joint selection S̄."""

from .anymal import anymal
from .arm import planar_arm
from .library import EXAMPLE_ROBOTS, load
from .robot import Robot

__all__ = ["Robot", "planar_arm", "anymal", "load", "EXAMPLE_ROBOTS"]
