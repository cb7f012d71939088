"""The constant generalized disturbance d of the stage torque, u = ID(q, v, a, f) - d, for every solver.

A generalized force d (nv,) that acts on the robot besides its motors (a model error, an
unmodelled load) changes the inverse-dynamics model (19) into

    ID(q, v, a, f) = u + d,   that is   u = ID(q, v, a, f) - d,

and the forward dynamics into a = FD(q, v, u + d, f). d is a parameter, constant over the
horizon and during an update: no derivative of the stage functions changes (∂u/∂z = ∂ID/∂z),
only their values. :class:`StageDisturbance` holds d and applies it; the stage model of the
Newton solver (:class:`.model.StageModel`) and the inverse-dynamics formulation of C/GMRES
each hold one, so both solvers see the same equation.
"""

from __future__ import annotations

import numpy as np

from ..robot import Robot


class StageDisturbance:
    """d of u = ID - d, or None (no disturbance: every method returns its argument)."""

    def __init__(self, robot: Robot):
        self.robot = robot
        self.value: np.ndarray | None = None

    def set(self, d) -> None:
        """Set d (nv,), None for none; raises ``ValueError`` naming the problem when d is not a finite (nv,)
        vector."""
        self.value = None if d is None else self.robot.check_generalized_force(d, "disturbance")

    def torque(self, id_torque: np.ndarray) -> np.ndarray:
        """u = ID - d from ID (..., nv) (ID itself, not a copy, without a disturbance)."""
        return id_torque if self.value is None else id_torque - self.value

    def acting_force(self, tau: np.ndarray) -> np.ndarray:
        """tau + d: the generalized force on the robot when its motors apply tau (for FD(q, v, tau + d))."""
        return tau if self.value is None else tau + self.value
