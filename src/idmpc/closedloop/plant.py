"""The plant interface: what the closed loop simulates.

A plant holds the true state of the robot. The controller only ever sees the
measured ``(q, v)`` returned by :meth:`Plant.state`, in Pinocchio's conventions
(configuration as Pinocchio's coordinate vector, velocity in Pinocchio's tangent
space). Torques are generalized torques of size ``nv``; a plant applies only
their actuated components (passive joints have no motor), saturated at the
robot's effort limits where it enforces them, and records in
:attr:`Plant.applied_tau` the generalized torque its actuators really produced.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from ..robot import Robot


class Plant(ABC):
    """Base class of the simulated robots."""

    #: short name used in logs and the CLI
    name = "plant"

    def __init__(self, robot: Robot):
        self.robot = robot
        self.time = 0.0
        self.applied_tau = np.zeros(robot.nv)

    @abstractmethod
    def reset(self, q: np.ndarray, v: np.ndarray, time: float = 0.0) -> None:
        """Put the plant in state ``(q, v)`` at ``time``."""

    @abstractmethod
    def step(self, u: np.ndarray, duration: float) -> None:
        """Hold the generalized torque ``u`` (size nv) for ``duration`` seconds.

        Passive components of ``u`` are ignored: the plant has no motor there.
        """

    @abstractmethod
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """The measured ``(q, v)``, in Pinocchio's conventions (copies)."""

    def describe(self) -> dict:
        """Settings of the plant, for logs and JSON summaries."""
        return {"plant": self.name}

    def close(self) -> None:  # pragma: no cover - default: nothing to release
        """Release resources (renderers, files)."""

    def set_joint_friction(self, damping: np.ndarray, coulomb: np.ndarray) -> None:
        """Viscous damping (N m s/rad) and Coulomb friction (N m) of each degree of freedom (size nv)."""
        raise NotImplementedError(f"the {self.name} plant does not model joint friction")

    def set_external_force(self, frame: int, force: np.ndarray | None) -> None:
        """Apply ``force`` (N, world axes) at the origin of the frame ``frame`` (a frame id of
        ``robot.model``) from now on; ``None`` removes it. :meth:`reset` removes every force."""
        raise NotImplementedError(f"the {self.name} plant does not take external forces")

    def _check_torque(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=float)
        if u.shape != (self.robot.nv,):
            raise ValueError(f"torque must have shape ({self.robot.nv},), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"torque contains NaN or inf: {u}")
        return u
