"""Gaits: a planner of contact sequences, footholds and swing references above the problem, and the
controller that samples it at every update (see :mod:`.generator` and :mod:`.controller`)."""

from .controller import GaitController, GaitWeights, build_gait_problem
from .generator import (COMMAND_RANGES, GAITS, STAND, Command, GaitPlanner, GaitSettings, Schedule, Segment,
                        gait_sequence)

__all__ = ["COMMAND_RANGES", "GAITS", "STAND", "Command", "GaitController", "GaitPlanner", "GaitSettings",
           "GaitWeights", "Schedule", "Segment", "build_gait_problem", "gait_sequence"]
