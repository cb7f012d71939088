"""A plant integrated with Pinocchio's ABA (forward dynamics)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..robot import Robot
from .plant import Plant

#: velocity (rad/s or m/s) over which the Coulomb friction of :meth:`PinocchioPlant.set_joint_friction` rises
#: (a tanh): ABA has no stiction, so the friction is a smooth function of the velocity
FRICTION_VELOCITY = 1e-2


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
        limit = robot.effort_limit if self.effort_limits else np.full(robot.nv, np.inf)
        self._lower, self._upper = -limit, limit
        self._damping = self._coulomb = None
        self._forces: dict[int, np.ndarray] = {}
        self._fext = pin.StdVec_Force()
        for _ in range(robot.model.njoints):
            self._fext.append(pin.Force.Zero())

    def reset(self, q, v, time: float = 0.0) -> None:
        self.q, self.v = (x.copy() for x in self.robot.check_state(q, v, "plant reset"))
        self.time = float(time)
        self.applied_tau = np.zeros(self.robot.nv)
        self._forces.clear()

    def step(self, u, duration: float) -> None:
        tau = np.clip(self._check_torque(u), self._lower, self._upper) * self._mask
        self.applied_tau = tau
        n = max(1, int(np.ceil(duration / self.dt - 1e-9)))
        h = duration / n
        m = self.robot.model
        aba = self._forward_dynamics
        q, v = self.q, self.v
        for _ in range(n):
            a1 = aba(q, v, tau)
            v2 = v + 0.5 * h * a1
            a2 = aba(pin.integrate(m, q, 0.5 * h * v), v2, tau)
            v3 = v + 0.5 * h * a2
            a3 = aba(pin.integrate(m, q, 0.5 * h * v2), v3, tau)
            v4 = v + h * a3
            a4 = aba(pin.integrate(m, q, h * v3), v4, tau)
            q = pin.integrate(m, q, h / 6.0 * (v + 2 * v2 + 2 * v3 + v4))
            v = v + h / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
        self.q, self.v = q, v
        self.time += duration

    def state(self):
        return self.q.copy(), self.v.copy()

    def describe(self) -> dict:
        act = self.robot.actuated_dofs
        limited = bool(np.isfinite(self._lower[act]).any() or np.isfinite(self._upper[act]).any())
        out = {"plant": self.name, "integrator": "RK4 (Lie group)", "dt": self.dt, "effort_limits": limited}
        if self._damping is not None:
            out["joint_friction"] = {"damping": self._damping.tolist(), "coulomb": self._coulomb.tolist(),
                                     "coulomb_velocity": FRICTION_VELOCITY}
        return out

    def set_torque_limits(self, lower, upper) -> None:
        """Clip the actuated torques to ``lower <= u <= upper`` (size nv each, +-inf: no limit) instead of the
        robot's effort limits. The Pinocchio plant has no joint ranges (ABA has none)."""
        nv = self.robot.nv
        lower, upper = (np.asarray(x, dtype=float).copy() for x in (lower, upper))
        if lower.shape != (nv,) or upper.shape != (nv,) or np.isnan(lower).any() or np.isnan(upper).any():
            raise ValueError(f"torque limits must be two arrays of {nv} numbers (+-inf: no limit), got {lower}, "
                             f"{upper}")
        if np.any(lower >= upper):
            raise ValueError(f"torque limits: lower must be below upper, got {lower}, {upper}")
        self._lower, self._upper = lower, upper

    # ------------------------------------------------------------------ disturbances
    def set_joint_friction(self, damping, coulomb) -> None:
        """Joint torques ``-damping * v - coulomb * tanh(v / FRICTION_VELOCITY)`` added to the motors'."""
        damping, coulomb = (np.asarray(x, dtype=float).copy() for x in (damping, coulomb))
        for label, x in (("damping", damping), ("coulomb", coulomb)):
            if x.shape != (self.robot.nv,) or not np.all(np.isfinite(x)) or np.any(x < 0):
                raise ValueError(f"{label} must be {self.robot.nv} finite numbers >= 0, got {x}")
        self._damping, self._coulomb = damping, coulomb

    def set_external_force(self, frame: int, force) -> None:
        if force is None:
            self._forces.pop(int(frame), None)
            return
        force = np.asarray(force, dtype=float)
        if force.shape != (3,) or not np.all(np.isfinite(force)):
            raise ValueError(f"external force must be 3 finite numbers, got {force}")
        self._forces[int(frame)] = force.copy()

    def _forward_dynamics(self, q, v, tau) -> np.ndarray:
        """ABA with the joint friction and the external forces (fext in the joints' local frames)."""
        m, d = self.robot.model, self._data
        if self._damping is not None:
            tau = tau - self._damping * v - self._coulomb * np.tanh(v / FRICTION_VELOCITY)
        if not self._forces:
            return pin.aba(m, d, q, v, tau).copy()
        pin.forwardKinematics(m, d, q)
        fext = self._fext
        for j in range(m.njoints):
            fext[j] = pin.Force.Zero()
        for fid, force in self._forces.items():
            frame = m.frames[fid]
            j = frame.parentJoint
            local = d.oMi[j].rotation.T @ force
            fext[j] = fext[j] + pin.Force(local, np.cross(frame.placement.translation, local))
        return pin.aba(m, d, q, v, tau, fext).copy()
