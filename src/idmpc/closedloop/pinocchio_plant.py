"""A plant integrated with Pinocchio's ABA (forward dynamics)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..robot import Robot
from .plant import Plant


class PinocchioPlant(Plant):
    """Forward dynamics by ABA, classical fourth-order Runge-Kutta on the Lie group.

    The torque is held constant over each call of :meth:`step`, which takes
    ``ceil(duration / dt)`` equal sub-steps of at most ``dt`` seconds (default
    0.1 ms). Configurations are advanced with ``pin.integrate``, so floating
    bases work; for vector-space models this is exactly RK4.

    With ``effort_limits`` (the default), the actuated torques are clipped to
    ``robot.effort_limit`` before they are applied, as a motor saturates (and as
    the MuJoCo plant's motor ranges do); a robot without effort limits has
    infinite ones, so clipping changes nothing there. :attr:`applied_tau` is
    the torque applied, after clipping.
    """

    name = "pinocchio"

    def __init__(self, robot: Robot, dt: float = 1e-4, effort_limits: bool = True):
        super().__init__(robot)
        if not np.isfinite(dt) or dt <= 0:
            raise ValueError(f"integration step dt must be positive, got {dt}")
        self.dt = float(dt)
        self._data = robot.create_data()
        self.q = robot.neutral()
        self.v = np.zeros(robot.nv)
        self._mask = np.zeros(robot.nv)
        self._mask[robot.actuated_dofs] = 1.0
        self.effort_limits = bool(effort_limits)
        self._limit = robot.effort_limit if self.effort_limits else np.full(robot.nv, np.inf)

    def reset(self, q, v, time: float = 0.0) -> None:
        self.q, self.v = (x.copy() for x in self.robot.check_state(q, v, "plant reset"))
        self.time = float(time)
        self.applied_tau = np.zeros(self.robot.nv)

    def step(self, u, duration: float) -> None:
        tau = np.clip(self._check_torque(u), -self._limit, self._limit) * self._mask
        self.applied_tau = tau
        n = max(1, int(np.ceil(duration / self.dt - 1e-9)))
        h = duration / n
        m, d = self.robot.model, self._data
        q, v = self.q, self.v
        for _ in range(n):
            a1 = pin.aba(m, d, q, v, tau).copy()
            v2 = v + 0.5 * h * a1
            a2 = pin.aba(m, d, pin.integrate(m, q, 0.5 * h * v), v2, tau).copy()
            v3 = v + 0.5 * h * a2
            a3 = pin.aba(m, d, pin.integrate(m, q, 0.5 * h * v2), v3, tau).copy()
            v4 = v + h * a3
            a4 = pin.aba(m, d, pin.integrate(m, q, h * v3), v4, tau).copy()
            q = pin.integrate(m, q, h / 6.0 * (v + 2 * v2 + 2 * v3 + v4))
            v = v + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
        self.q, self.v = q, v
        self.time += duration

    def state(self):
        return self.q.copy(), self.v.copy()

    def describe(self) -> dict:
        limited = bool(np.isfinite(self._limit[self.robot.actuated_dofs]).any())
        return {"plant": self.name, "integrator": "RK4 (Lie group)", "dt": self.dt, "effort_limits": limited}
