"""The task-space cost terms of a stage cost or a terminal cost, evaluated over a batch of stages.

:class:`TaskSpaceCosts` makes the Pinocchio calls that its terms need once for all the terms: for the
frame position and placement terms, one ``computeJointJacobians`` (``forwardKinematics`` without
derivatives) on the horizon model of K copies for the K stages, the frame placements and Jacobians
then batched (:class:`HorizonKinematics`, compiled kernels of :mod:`idmpc.stage._task_kernels`); for
the frame velocity and centre-of-mass terms, per stage, the frame velocities and their derivatives, the
centre of mass, its Jacobian and its velocity's derivatives (:class:`StageKinematics`). It stacks the terms' residuals r_i,
their Jacobians J_i in the tangent increments (dq_i, dv_i) and the block-diagonal weight W. From there
the solvers take the cost 0.5 r_iᵀ W r_i, its gradient J_iᵀ W r_i (:meth:`TaskSpaceCosts.gradient`:
the ID formulation's costate terms) and the Gauss-Newton Hessian J_iᵀ W J_i (the Newton solver adds
the rows J_i with weight W to its factor rows).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import scipy.linalg

from ..problem.task_costs import CENTROIDAL, COM, VELOCITY, FramePositionCost, TaskCostTerm
from ._task_kernels import frame_jacobians, frame_placements, joint_placements, position_rows
from .buffers import LayoutError, se3_array_base
from .dynamics import horizon_pieces

__all__ = ["HorizonKinematics", "StageKinematics", "TaskSpaceCosts"]


class HorizonKinematics:
    """Frame placements and Jacobians at K configurations, from Pinocchio calls on horizon models of several
    copies (:func:`idmpc.stage.dynamics.horizon_model`, built once per K).

    :meth:`load` runs ``computeJointJacobians`` (or ``forwardKinematics``, without Jacobians) on the K
    configurations in a few calls: the K stages are split into balanced pieces of at most
    :func:`~idmpc.stage.dynamics.horizon_copies` copies (:func:`~idmpc.stage.dynamics.horizon_pieces`), each
    piece with its own Data (a Data's size grows as the cube of its model's nv). A frame's placements are its
    parent joint's placements (read from the pieces' Data) times the frame's placement in that joint, and its
    Jacobians come from the world joint Jacobian of the K stages (the pieces' side by side) in one compiled
    call (:func:`idmpc.stage._task_kernels.frame_jacobians`).
    """

    def __init__(self, model, frame_ids):
        self.model = model
        self.frame_ids = tuple(sorted(set(int(f) for f in frame_ids)))
        nv = model.nv
        self._parent, self._fMi, self._cols = {}, {}, {}
        for f in self.frame_ids:
            frame = model.frames[f]
            j = int(frame.parentJoint)
            self._parent[f] = j
            self._fMi[f] = np.array(frame.placement.homogeneous)
            cols = [c for s in model.supports[j] if s > 0
                    for c in range(model.joints[s].idx_v, model.joints[s].idx_v + model.joints[s].nv)]
            self._cols[f] = np.array(sorted(cols), dtype=np.int64)
        self._nv = nv
        self._models: dict = {}
        self._row_cache: dict = {}
        self._placement_plans: dict = {}
        self._position_plans: dict = {}
        self._index: dict = {}
        self._stack = None
        self._J_stacks: dict = {}  # per K with several pieces: their joint Jacobians side by side
        self._no_jacobian, self._no_rows = np.zeros((6, 0)), np.zeros((0, 0, 0))
        self._M: dict = {}
        self._J = None
        self._Jf: dict = {}

    def horizon(self, K: int) -> list:
        """The pieces of K stages: [(first stage s, end e, model, data, the address of data.oMi or None)],
        built on first use; the address when oMi is one contiguous array of [R | t]
        (:func:`.buffers.se3_array_base`), which :func:`._task_kernels.joint_placements` then reads in place."""
        if K not in self._models:
            pieces = []
            for s, e, big, bd in horizon_pieces(self.model, K):
                try:
                    base = se3_array_base(bd.oMi, big.njoints, "the horizon model's oMi")
                except LayoutError:
                    base = None
                pieces.append((s, e, big, bd, base))
            self._models[K] = pieces
        return self._models[K]

    def pinocchio_call(self, Q, jacobian: bool, pieces=None) -> None:
        """The Pinocchio calls of :meth:`load`: computeJointJacobians (or forwardKinematics) on the K stages."""
        Q = Q if Q.flags.c_contiguous else np.ascontiguousarray(Q)
        call = pin.computeJointJacobians if jacobian else pin.forwardKinematics
        for s, e, big, bd, _ in self.horizon(Q.shape[0]) if pieces is None else pieces:
            call(big, bd, Q[s:e].reshape(-1))

    def load(self, Q, jacobian: bool) -> None:
        """The kinematics at the K configurations Q (K, nq): the placements of all the frames from a copy of
        their parent joints' placements (per piece) and one compiled product with their placements in those
        joints (:func:`._task_kernels.frame_placements`; a frame on the universe: its parent's is the
        identity); with ``jacobian`` the pieces' world joint Jacobians side by side in one (6, K nv) array."""
        K, nv = Q.shape[0], self._nv
        pieces = self.horizon(K)
        self.pinocchio_call(Q, jacobian, pieces)
        rows, fMi, H, gather = self._placement_plan(K)
        n_moving = len(rows) // K
        if gather is not None:  # every parent's placements copied from the pieces' Data in one call
            joint_placements(*gather, H[:n_moving].reshape(-1, 4, 4))
        else:
            for s, e, _, bd, _ in pieces:
                for i in range(n_moving):  # frame i's parents at the piece's stages (copies 0 .. e - s - 1)
                    H[i, s:e] = [bd.oMi[int(j)].homogeneous for j in rows[i * K:i * K + e - s]]
        M = self._stack = np.empty_like(H)
        frame_placements(H, fMi, M)
        for f, n in self._index.items():
            self._M[f] = M[n]
        if jacobian:
            if len(pieces) == 1:
                self._J = pieces[0][3].J
            else:
                J = self._J_stacks.get(K)
                if J is None:
                    J = self._J_stacks[K] = np.empty((6, K * nv))
                for s, e, _, bd, _ in pieces:
                    J[:, s * nv:e * nv] = bd.J
                self._J = J
        else:
            self._J = None
        self._Jf = {}

    def _placement_plan(self, K: int):
        """(the parent joints in the horizon model of the frames on a moving joint (n_moving K,), frame by
        frame, the frames' placements in their joints (n, 4, 4), the parents' placements (n, K, 4, 4): the
        moving frames' first, written by :meth:`load`, then the identity of the universe's, and the
        operands of :func:`._task_kernels.joint_placements` for those (the pieces' oMi addresses, and per
        frame and stage its piece and its parent joint there; None where a piece's oMi is not one array)),
        once per K; the frames' order there is :attr:`_index` (frame id -> position)."""
        plan = self._placement_plans.get(K)
        if plan is None:
            moving = [f for f in self.frame_ids if self._rows(f, K) is not None]
            fixed = [f for f in self.frame_ids if self._rows(f, K) is None]
            order = moving + fixed
            self._index = {f: n for n, f in enumerate(order)}
            rows = (np.concatenate([self._rows(f, K) for f in moving]) if moving else np.zeros(0, dtype=np.int64))
            fMi = np.array([self._fMi[f] for f in order]).reshape(len(order), 4, 4)
            H = np.empty((len(order), K, 4, 4))
            H[len(moving):] = np.eye(4)
            pieces = self.horizon(K)
            gather = None
            if all(base is not None for *_, base in pieces):
                piece = np.concatenate([np.full(e - s, p, dtype=np.int64) for p, (s, e, *_) in enumerate(pieces)])
                first = np.array([pieces[p][0] for p in piece], dtype=np.int64)
                stage = np.arange(K, dtype=np.int64)
                # frame i at stage k: joint rows[i K + (k - s)] of the k-th stage's piece, whose first is s
                joints = np.concatenate([rows[i * K + stage - first] for i in range(len(moving))]) if moving \
                    else np.zeros(0, dtype=np.int64)
                gather = (np.array([base for *_, base in pieces], dtype=np.int64), np.tile(piece, len(moving)),
                          joints)
            plan = self._placement_plans[K] = (rows, fMi, H, gather)
        return plan

    def positions(self, frame_ids: tuple, offs, refs, jacobian: bool, r, J) -> None:
        """Frame position terms (r = p - p_ref, J = the first three rows of the frame's world-aligned
        Jacobian in dq, zero in dv) of the frames ``frame_ids`` at the K stages of the last :meth:`load`,
        against refs (K, n, 3), into the rows offs[a]:offs[a] + 3 of r (K, m) and, with ``jacobian``, of
        J (K, m, 2 nv), in one compiled call (:func:`._task_kernels.position_rows`)."""
        plan = self._position_plans.get(frame_ids)
        if plan is None:
            cols = [self._cols[f] for f in frame_ids]
            table = np.zeros((len(frame_ids), max([len(c) for c in cols] + [1])), dtype=np.int64)
            for a, c in enumerate(cols):
                table[a, :len(c)] = c
            plan = self._position_plans[frame_ids] = (np.array([self._index[f] for f in frame_ids], dtype=np.int64),
                                                      table, np.array([len(c) for c in cols], dtype=np.int64))
        if jacobian and self._J is None:
            raise RuntimeError("HorizonKinematics.load(Q, jacobian=True) first")
        frames, table, ncols = plan
        position_rows(self._J if jacobian else self._no_jacobian, self._stack, frames, table, ncols,
                      np.asarray(offs, dtype=np.int64), self._nv, refs, bool(jacobian), r,
                      J if jacobian else self._no_rows)

    def _rows(self, frame_id: int, K: int):
        """The horizon model's joints of the frame's parent in the K copies (None: the universe)."""
        key = (frame_id, K)
        if key not in self._row_cache:
            j, stride = self._parent[frame_id], self.model.njoints - 1
            self._row_cache[key] = np.arange(K, dtype=np.int64) * stride + j if j > 0 else None
        return self._row_cache[key]

    def placements(self, frame_id: int) -> np.ndarray:
        """The frame's placements in the world (K, 4, 4) (homogeneous matrices)."""
        return self._M[frame_id]

    def jacobians(self, frame_id: int, local: bool) -> np.ndarray:
        """The frame's Jacobians (K, 6, nv), (linear, angular): in the frame (``local``, Pinocchio's LOCAL) or
        world-aligned at the frame's origin (LOCAL_WORLD_ALIGNED)."""
        key = (frame_id, bool(local))
        if key not in self._Jf:
            if self._J is None:
                raise RuntimeError("HorizonKinematics.load(Q, jacobian=True) first")
            M = self._M[frame_id]
            out = np.zeros((M.shape[0], 6, self._nv))
            frame_jacobians(self._J, M, self._cols[frame_id], self._nv, bool(local), out)
            self._Jf[key] = out
        return self._Jf[key]


class StageKinematics:
    """Pinocchio's kinematics at one (q, v), what the task terms read: one ``Data`` per kind of quantity
    (the calls of one kind would overwrite what another reads). The frame placements and Jacobians of the
    position and placement terms are :class:`HorizonKinematics`'s."""

    def __init__(self, model):
        self.model = model
        self.d_vel, self.d_com, self.d_cen = model.createData(), model.createData(), model.createData()
        self._a0 = np.zeros(model.nv)

    def load(self, q, v, needs, jacobian: bool) -> None:
        """Compute, at (q, v), what ``needs`` asks for (with the derivatives if ``jacobian``)."""
        m = self.model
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
        if CENTROIDAL in needs:
            if jacobian:
                # (dh_G/dq, dḣ_G/dq, dḣ_G/dv, dḣ_G/da = A_G); with a = 0 the same h_G as without
                dh_dq, _, _, Ag = pin.computeCentroidalDynamicsDerivatives(m, self.d_cen, q, v, self._a0)
                self._dh = (dh_dq.copy(), Ag.copy())
            else:
                pin.computeCentroidalMomentum(m, self.d_cen, q, v)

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

    def centroidal_momentum(self) -> np.ndarray:
        """h_G (6,): linear, angular (Pinocchio's ``data.hg``)."""
        return self.d_cen.hg.vector.copy()

    def centroidal_momentum_derivatives(self):
        """(dh_G/dq, dh_G/dv = A_G), (6, nv) each."""
        return self._dh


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
        self._batched = [j for j, t in enumerate(self.terms) if t.batched and not isinstance(t, FramePositionCost)]
        # the frame position terms: all in one call (HorizonKinematics.positions)
        self._positions = [j for j, t in enumerate(self.terms) if isinstance(t, FramePositionCost)]
        self._position_frames = tuple(self.terms[j].frame_id for j in self._positions)
        self._position_offsets = np.array([self._offsets[j] for j in self._positions], dtype=np.int64)
        self._per_stage = [j for j, t in enumerate(self.terms) if not t.batched]
        self._stage_needs = frozenset().union(*(self.terms[j].needs for j in self._per_stage))
        kinematic = self._batched + self._positions
        self.horizon_kinematics = (HorizonKinematics(robot.model, [self.terms[j].frame_id for j in kinematic])
                                   if kinematic else None)
        self._P = (None, None)  # (references, the position terms' targets stacked (K, n, 3)), the last ones
        self._w = np.diag(self.W).copy() if np.array_equal(self.W, np.diag(np.diag(self.W))) else None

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
        hk = self.horizon_kinematics
        if hk is not None:
            hk.load(Q, jacobian)
        if self._positions:
            P = self._position_targets(refs)
            hk.positions(self._position_frames, self._position_offsets, P, jacobian, r, J)
        if self._batched:
            for j in self._batched:
                self.terms[j].residual_batch(hk, refs[j], r[:, off[j]:off[j + 1]],
                                             J[:, off[j]:off[j + 1]] if jacobian else None)
        if self._per_stage:
            for i in range(K):
                kin.load(Q[i], V[i], self._stage_needs, jacobian)
                for j in self._per_stage:
                    ri, Ji = self.terms[j].residual(kin, refs[j][i], jacobian)
                    r[i, off[j]:off[j + 1]] = ri
                    if jacobian:
                        J[i, off[j]:off[j + 1]] = Ji
        values = 0.5 * ((r * r) @ self._w if self._w is not None else (r * (r @ self.W)).sum(axis=1))
        return values, r, J

    def _position_targets(self, refs) -> np.ndarray:
        """The frame position terms' targets (K, n_terms, 3) of the references ``refs``, stacked once for the
        linearisation and the line search of the same times (the same list)."""
        if self._P[0] is not refs:
            P = np.empty((len(refs[self._positions[0]]), len(self._positions), 3))
            for n, j in enumerate(self._positions):
                P[:, n] = refs[j]
            self._P = (refs, P)
        return self._P[1]

    def value(self, Q, V, refs) -> np.ndarray:
        """The costs at the K stages (K,)."""
        return self.evaluate(Q, V, refs, jacobian=False)[0]

    def gradient(self, r, J) -> np.ndarray:
        """Jᵀ W r at the K stages (K, 2 nv): the gradient in (dq, dv)."""
        return np.matmul((r @ self.W)[:, None, :], J)[:, 0]
