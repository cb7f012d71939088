"""Contacts of the FHOCP (Section 2.2, (10)-(12), (20)): point and surface contacts at named frames.

A contact constrains a *contact point* (a point contact, 3 rows) or a *contact
placement* (a surface contact, 6 rows) rigidly attached to a frame of the robot,
optionally offset from it. Its force f (3, or a 6-D wrench) is a decision
variable of the inverse-dynamics formulation. Conventions used throughout idmpc:

* **Forces are world-aligned**: the linear force (and, for a surface contact, the
  moment about the contact point) acting *on the robot* at the contact point,
  in world axes. A gravity-compensating force is then simply ``[0, 0, m g / n]``.
* **The contact error psi is world-aligned**: ``psi = p - p_ref`` (position of the
  contact point minus its target), and for a surface contact the rotation rows
  ``psi_R = vee(E - E^T) / 2`` with ``E = R R_ref^T`` (R the contact frame's
  orientation), which is the rotation-vector error to first order.
  ``psi_v`` is the world-aligned velocity (linear; angular) of the contact point,
  ``psi_a`` its *classical* (not spatial) acceleration.
* **Baumgarte's stabilised constraint**: ``Psi = psi_a + k_v psi_v + k_q psi = 0``,
  a second-order decay of the contact error; :class:`Baumgarte` holds the gains.

Targets (``p_ref``, ``R_ref``) are given by the user, or fixed by the formulation
at the start of the run from the initial measured state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

__all__ = ["Contact", "PointContact", "SurfaceContact", "Baumgarte", "gravity_forces",
           "gravity_compensating_forces", "gravity_compensating_torques", "contact_placements",
           "contact_jacobian"]


@dataclass(frozen=True)
class Baumgarte:
    """Gains of ``Psi = psi_a + k_v psi_v + k_q psi`` (the paper's (12) names them k_v, k_a; Section 4.3's k_v = 20,
    k_q = 400 fit this form).

    The defaults are the paper's (Section 4.3): natural frequency sqrt(k_q) = 20 rad/s,
    damping ratio k_v / (2 sqrt(k_q)) = 0.5.
    """

    k_v: float = 20.0
    k_q: float = 400.0

    def __post_init__(self):
        for name in ("k_v", "k_q"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"Baumgarte gain {name} must be a finite number >= 0, got {v!r}")


class Contact:
    """Base class of the contacts; see :class:`PointContact` and :class:`SurfaceContact`."""

    dim: int = 0
    kind = "contact"

    def __init__(self, frame: str, offset=None, target=None, name: str | None = None):
        if not isinstance(frame, str):
            raise TypeError(f"a contact frame is a frame name (str), got {frame!r}")
        self.frame = frame
        self.name = name or frame
        self._offset_in = offset
        self._target_in = target
        self.frame_id: int | None = None
        self.joint_id: int | None = None
        self.placement: pin.SE3 | None = None  # contact placement in the parent joint's frame

    def bind(self, robot) -> Contact:
        """Resolve the frame on ``robot`` (``ValueError`` naming the known frames if unknown)."""
        self.frame_id = robot.frame_id(self.frame)
        frame = robot.model.frames[self.frame_id]
        self.joint_id = int(frame.parentJoint)
        if self.joint_id == 0:
            raise ValueError(f"contact {self.name!r}: frame {self.frame!r} is attached to the universe, "
                             "not to a body of the robot")
        self.placement = frame.placement * self._offset()
        self.target = self._check_target(self._target_in)
        return self

    def _offset(self) -> pin.SE3:
        off = self._offset_in
        if off is None:
            return pin.SE3.Identity()
        if isinstance(off, pin.SE3):
            return off
        x = np.asarray(off, dtype=float)
        if x.shape != (3,) or not np.all(np.isfinite(x)):
            raise ValueError(f"contact {self.name!r}: offset must be a pinocchio.SE3 or a finite 3-vector "
                             f"(translation in the frame), got {off!r}")
        return pin.SE3(np.eye(3), x)

    def _check_target(self, target):
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.frame!r}, name={self.name!r})"


class PointContact(Contact):
    """A point contact (3 rows): the contact point stays at ``target`` (world, 3-vector).

    ``offset`` is the contact point in the frame (3-vector) or an SE3 (its translation
    is used). ``target=None``: the contact point at the start of the run.
    The force is the world-aligned linear force on the robot at the contact point.
    """

    dim = 3
    kind = "point"

    def _check_target(self, target):
        if target is None:
            return None
        x = np.asarray(target, dtype=float)
        if x.shape != (3,) or not np.all(np.isfinite(x)):
            raise ValueError(f"contact {self.name!r}: a point-contact target is a finite 3-vector (world), "
                             f"got {target!r}")
        return x.copy()


class SurfaceContact(Contact):
    """A surface contact (6 rows): the contact placement stays at ``target`` (a ``pinocchio.SE3``).

    The force is a 6-D world-aligned wrench ``[force; moment about the contact point]``.
    ``target=None``: the contact placement at the start of the run.
    """

    dim = 6
    kind = "surface"

    def _check_target(self, target):
        if target is None:
            return None
        if not isinstance(target, pin.SE3):
            raise ValueError(f"contact {self.name!r}: a surface-contact target is a pinocchio.SE3, got {target!r}")
        return target.copy()


def contact_placements(robot, contacts, q) -> list[pin.SE3]:
    """World placements of the (bound) contacts at configuration ``q``."""
    data = robot.create_data()
    pin.forwardKinematics(robot.model, data, np.asarray(q, dtype=float))
    return [data.oMi[c.joint_id] * c.placement for c in contacts]


def gravity_forces(robot, contacts) -> np.ndarray:
    """The total weight split equally among the contacts: ``[0, 0, m g / n]`` each (moments zero)."""
    mass = sum(robot.model.inertias[j].mass for j in range(1, robot.model.njoints))
    g = -np.asarray(robot.model.gravity.linear, dtype=float)
    share = mass * g / len(contacts)
    out = []
    for c in contacts:
        out.append(share if c.dim == 3 else np.concatenate([share, np.zeros(3)]))
    return np.concatenate(out)


def gravity_compensating_forces(robot, contacts, q) -> np.ndarray:
    """The least-norm contact forces holding the robot at rest at ``q`` with zero passive torques.

    Solves ``S̄^T (g(q) - J_c(q)^T f) = 0`` (the passive rows of the static
    equation of motion, e.g. the base wrench of a floating base) for the
    smallest |f - f_eq| with ``f_eq`` the equal split of :func:`gravity_forces`.
    """
    q = np.asarray(q, dtype=float)
    model = robot.model
    data = robot.create_data()
    g = pin.computeGeneralizedGravity(model, data, q)
    J = contact_jacobian(robot, contacts, q)
    P = robot.passive_dofs
    f0 = gravity_forces(robot, contacts)
    if P.size == 0:
        return f0
    A = J[:, P].T  # (np, nc)
    r = g[P] - A @ f0
    df, *_ = np.linalg.lstsq(A, r, rcond=None)
    return f0 + df


def gravity_compensating_torques(robot, contacts, q, f) -> np.ndarray:
    """``u = g(q) - J_c(q)^T f``: the generalized torques holding ``q`` at rest under the forces ``f``."""
    q = np.asarray(q, dtype=float)
    data = robot.create_data()
    g = pin.computeGeneralizedGravity(robot.model, data, q)
    return g - contact_jacobian(robot, contacts, q).T @ np.asarray(f, dtype=float)


def contact_jacobian(robot, contacts, q) -> np.ndarray:
    """Stacked world-aligned contact Jacobians (nc, nv): d psi_v / d v."""
    model = robot.model
    data = robot.create_data()
    pin.computeJointJacobians(model, data, np.asarray(q, dtype=float))
    rows = []
    for c in contacts:
        oMc = data.oMi[c.joint_id] * c.placement
        Jw = pin.getJointJacobian(model, data, c.joint_id, pin.WORLD)
        Jp = Jw[:3] - pin.skew(oMc.translation) @ Jw[3:]
        rows.append(Jp if c.dim == 3 else np.vstack([Jp, Jw[3:]]))
    return np.vstack(rows)
