"""The task-space cost terms of a stage cost or a terminal cost, evaluated over a batch of stages.

:class:`TaskSpaceCosts` makes, per stage, the Pinocchio calls that its terms need (frame placements and
Jacobians; frame velocities and their derivatives; the centre of mass, its Jacobian and its velocity's
derivatives) once for all the terms (:class:`StageKinematics`), and stacks the terms' residuals r_i,
their Jacobians J_i in the tangent increments (dq_i, dv_i) and the block-diagonal weight W. From there
the solvers take the cost 0.5 r_iᵀ W r_i, its gradient J_iᵀ W r_i (:meth:`TaskSpaceCosts.gradient`:
the ID formulation's costate terms) and the Gauss-Newton Hessian J_iᵀ W J_i (the Newton solver adds
the rows J_i with weight W to its factor rows). Evaluated in numpy per stage: only problems with such
terms call it.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import scipy.linalg

from ..problem.task_costs import COM, KINEMATICS, VELOCITY, TaskCostTerm

__all__ = ["StageKinematics", "TaskSpaceCosts"]


class StageKinematics:
    """Pinocchio's kinematics at one (q, v), what the task terms read: one ``Data`` per kind of quantity
    (the calls of one kind would overwrite what another reads)."""

    def __init__(self, model):
        self.model = model
        self.d_kin, self.d_vel, self.d_com = model.createData(), model.createData(), model.createData()
        self._a0 = np.zeros(model.nv)

    def load(self, q, v, needs, jacobian: bool) -> None:
        """Compute, at (q, v), what ``needs`` asks for (with the derivatives if ``jacobian``)."""
        m = self.model
        if KINEMATICS in needs:
            if jacobian:
                pin.computeJointJacobians(m, self.d_kin, q)
            else:
                pin.forwardKinematics(m, self.d_kin, q)
            pin.updateFramePlacements(m, self.d_kin)
        if VELOCITY in needs:
            if jacobian:
                pin.computeForwardKinematicsDerivatives(m, self.d_vel, q, v, self._a0)
            else:
                pin.forwardKinematics(m, self.d_vel, q, v)
        if COM in needs:
            if jacobian:
                self._Jcom = pin.jacobianCenterOfMass(m, self.d_com, q, False).copy()
            pin.centerOfMass(m, self.d_com, q, v)
            if jacobian:
                self._dvcom = pin.getCenterOfMassVelocityDerivatives(m, self.d_com).copy()

    def placement(self, frame_id: int) -> pin.SE3:
        return self.d_kin.oMf[frame_id]

    def frame_jacobian(self, frame_id: int, rf) -> np.ndarray:
        return pin.getFrameJacobian(self.model, self.d_kin, frame_id, rf)

    def frame_velocity(self, frame_id: int, rf) -> np.ndarray:
        return pin.getFrameVelocity(self.model, self.d_vel, frame_id, rf).vector

    def frame_velocity_derivatives(self, frame_id: int, rf):
        """(d nu / d dq, d nu / d dv) (6, nv) each of the frame's spatial velocity nu in ``rf``.

        World-aligned, nu = blkdiag(R, R) nu_local with R the frame's rotation, and R(q ⊕ dq) =
        R exp([J_w dq]x) (J_w the angular rows of the local Jacobian), so its derivative in dq is
        blkdiag(R, R) (d nu_local/d dq - [[v_l]x J_w; [w_l]x J_w]): built here from Pinocchio's local
        derivatives, the rotation's own variation included.
        """
        m, d = self.model, self.d_vel
        dq, dv = pin.getFrameVelocityDerivatives(m, d, frame_id, pin.LOCAL)
        if rf == pin.LOCAL:
            return dq, dv
        nu = pin.getFrameVelocity(m, d, frame_id, pin.LOCAL)
        R = pin.updateFramePlacement(m, d, frame_id).rotation
        Jw = dv[3:]
        out_q, out_v = np.empty_like(dq), np.empty_like(dv)
        out_q[:3] = R @ (dq[:3] - pin.skew(nu.linear) @ Jw)
        out_q[3:] = R @ (dq[3:] - pin.skew(nu.angular) @ Jw)
        out_v[:3], out_v[3:] = R @ dv[:3], R @ dv[3:]
        return out_q, out_v

    def com(self) -> np.ndarray:
        return self.d_com.com[0].copy()

    def com_velocity(self) -> np.ndarray:
        return self.d_com.vcom[0].copy()

    def com_jacobian(self) -> np.ndarray:
        return self._Jcom

    def com_velocity_derivative(self) -> np.ndarray:
        return self._dvcom


class TaskSpaceCosts:
    """The task-space terms of one cost (stage or terminal) over K stages.

    ``dim`` = m, the stacked residual's size; ``W`` (m, m) = blkdiag of the terms' weights;
    ``uses_velocity``: whether some residual depends on v.
    """

    def __init__(self, robot, terms: list[TaskCostTerm]):
        if not terms:
            raise ValueError("TaskSpaceCosts needs at least one term")
        self.robot, self.model, self.nv = robot, robot.model, robot.nv
        self.terms = list(terms)
        self.needs = frozenset().union(*(t.needs for t in self.terms))
        self.dim = int(sum(t.dim for t in self.terms))
        self.W = scipy.linalg.block_diag(*(t.weight.matrix for t in self.terms))
        self.uses_velocity = any(t.uses_velocity for t in self.terms)
        self.time_varying = any(t.time_varying for t in self.terms)
        self.kin = StageKinematics(robot.model)
        self._offsets = np.cumsum([0] + [t.dim for t in self.terms])

    @classmethod
    def build(cls, robot, terms):
        """A :class:`TaskSpaceCosts` of the terms, None when there are none."""
        return cls(robot, terms) if terms else None

    def references(self, times) -> list[np.ndarray]:
        """Per term, its references at the K times (K, *ref_shape)."""
        return [t.references(times) for t in self.terms]

    @staticmethod
    def horizon_references(stage: TaskSpaceCosts | None, terminal: TaskSpaceCosts | None, ti, N: int) -> tuple:
        """(stage terms' references at the stage times ti[:N], terminal terms' at ti[N:]), each None without
        such terms."""
        return (None if stage is None else stage.references(ti[:N]),
                None if terminal is None else terminal.references(ti[N:]))

    def evaluate(self, Q, V, refs, jacobian: bool = True):
        """(values (K,), r (K, m), J (K, m, 2 nv) or None) at the K stages (Q (K, nq), V (K, nv)) with the
        references ``refs`` (:meth:`references` at the stage times)."""
        K, nv = Q.shape[0], self.nv
        r = np.empty((K, self.dim))
        J = np.empty((K, self.dim, 2 * nv)) if jacobian else None
        kin, off = self.kin, self._offsets
        for i in range(K):
            q, v = Q[i], V[i]
            kin.load(q, v, self.needs, jacobian)
            for j, term in enumerate(self.terms):
                ri, Ji = term.residual(kin, refs[j][i], jacobian)
                r[i, off[j]:off[j + 1]] = ri
                if jacobian:
                    J[i, off[j]:off[j + 1]] = Ji
        Wr = r @ self.W
        values = 0.5 * np.einsum("ki,ki->k", r, Wr)
        return values, r, J

    def value(self, Q, V, refs) -> np.ndarray:
        """The costs at the K stages (K,)."""
        return self.evaluate(Q, V, refs, jacobian=False)[0]

    def gradient(self, r, J) -> np.ndarray:
        """Jᵀ W r at the K stages (K, 2 nv): the gradient in (dq, dv)."""
        return np.einsum("kij,ki->kj", J, r @ self.W)
