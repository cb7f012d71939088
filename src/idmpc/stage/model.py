"""The stage model: the inverse-dynamics problem's per-stage functions and their first derivatives.

:class:`StageModel` evaluates, for a batch of stages, u = ID(q, v, a, f) (19), the
contact rows Psi (20) and their Jacobians, with the Pinocchio calls made per stage
and the rest in compiled kernels (:mod:`.kernels`) over the horizon. Its numpy
reference (:class:`.contact_kinematics.ContactDynamicsStack` with
:func:`.kernels.contact_jacobians`, and :class:`.dynamics.RNEADerivativesStack`
without contacts) is also its fallback where the compiled path does not apply.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..problem import Problem
from .buffers import (
    FEXT,
    OMI,
    LayoutError,
    address_table,
    joint_forces,
    se3_array_base,
    sixvector_base,
    stage_datas,
    zero_fext,
)
from .contact_kinematics import ContactDynamicsStack
from .disturbance import StageDisturbance
from .dynamics import RNEADerivativesStack, horizon_model
from .kernels import (
    contact_jacobians,
    contact_linearization,
    contact_values,
    pack_torque_jacobian,
)
from .targets import ContactTargets

__all__ = ["ContactLinearization", "RowBuffer", "StageModel"]

#: K nv up to which a horizon model of K copies is built (its Data holds (K nv)² matrices)
VALUES_MODEL_SIZE = 256

class RowBuffer:
    """A persistent (K, n) buffer and the list of its row views, for the per-stage Pinocchio loops.

    Iterating a numpy array creates a view per row at every pass; the loops iterate this list instead,
    the stack copied into the buffer once per call (:meth:`load`).
    """

    __slots__ = ("buf", "rows")

    def __init__(self, K: int, n: int):
        self.buf = np.empty((K, n))
        self.rows = list(self.buf)

    def load(self, a) -> list:
        np.copyto(self.buf, a)
        return self.rows


class ContactLinearization:
    """u, Ju, Psi, Jpsi of point contacts on one Pinocchio ``Data`` that every stage reuses, read in place;
    and u, Psi alone (:meth:`values`: ``forwardKinematics(q)`` and ``rnea``, for a line search).

    First, for all stages at once: the placements by ``forwardKinematics`` on horizon models of K
    copies (one call per K stages, :meth:`_placements`), then the joint-local fext of the world-aligned
    forces (:func:`.buffers.joint_forces`). Then per stage ``computeRNEADerivatives`` with fext and
    :func:`.kernels.contact_linearization` on the Data's addresses, which copies the stage's results
    into the (N, ...) stacks while the Data is still in cache (one Data for all stages: N Data do not
    stay in the core's cache between updates). Built only when every non-root joint has one dof and
    Pinocchio's storage has the layout the kernels read (else :meth:`build` returns None and
    :class:`.contact_kinematics.ContactDynamicsStack` is used); checked against it at construction.
    """

    @classmethod
    def build(cls, robot, contacts, N: int, reference: ContactDynamicsStack):
        if not reference._one_dof or reference.any_surface:  # point contacts only
            return None
        try:
            lin = cls(robot, contacts, N)
        except LayoutError:
            return None
        return lin if lin._agrees(reference) else None

    def __init__(self, robot, contacts, N: int):
        m = self.model = robot.model
        self.N, self.nv, self.nf = N, robot.nv, 3 * len(contacts)
        nJ = m.njoints
        datas, fexts = stage_datas(m, 1)
        self.data = datas[0]
        addr, self.dq_rows = address_table(m, datas, fexts, robot.nv)
        # the placements: horizon models of K copies (their Data hold (K nv)² matrices: K nv <= 256)
        chunks = -(-N // max(1, min(N, VALUES_MODEL_SIZE // robot.nv)))
        self.K = K = -(-N // chunks)
        self.big = horizon_model(m, K)
        self.big_datas = [self.big.createData() for _ in range(chunks)]
        self._Qb = np.tile(pin.neutral(m), (chunks, K))  # the unused copies of the last chunk stay neutral
        # stage i's row: the one Data's addresses, its own fext and its placements in copy i % K of its chunk
        self.fexts = [fexts[0]] + [zero_fext(m) for _ in range(N - 1)]
        self.addr = np.repeat(addr, N, axis=0)
        bases = [se3_array_base(bd.oMi, self.big.njoints, "the horizon model's oMi") for bd in self.big_datas]
        for i in range(N):
            c, k = divmod(i, K)
            self.addr[i, OMI] = bases[c] + 96 * k * (nJ - 1)
            self.addr[i, FEXT] = sixvector_base(self.fexts[i], nJ, "fext", writeable=True)
        nc = len(contacts)
        self.cj = np.array([c.joint_id for c in contacts], dtype=np.int64)
        self.p_loc = np.ascontiguousarray([c.placement.translation for c in contacts], dtype=float)
        self.ci = np.full((nc, 3), -1, dtype=np.int64)
        self.ci[:, 0] = 3 * np.arange(nc)
        self.cf = np.zeros((nc, 12))
        self.cf[:, :3] = self.p_loc
        sups = []
        for j in self.cj:
            dofs = [k for i in m.supports[int(j)][1:] for k in range(m.idx_vs[i], m.idx_vs[i] + m.nvs[i])]
            sups.append(dofs)
        self.sup = np.zeros((nc, max(len(x) for x in sups)), dtype=np.int64)
        self.nsup = np.array([len(x) for x in sups], dtype=np.int64)
        for c, dofs in enumerate(sups):
            self.sup[c, :len(dofs)] = dofs
        self.root = np.zeros(robot.nv, dtype=np.int64)
        for j in range(1, nJ):
            if m.parents[j] == 0:
                self.root[m.idx_vs[j]:m.idx_vs[j] + m.nvs[j]] = 1
        self._q, self._v, self._a = RowBuffer(N, m.nq), RowBuffer(N, robot.nv), RowBuffer(N, robot.nv)
        # the joints' local velocities and accelerations with gravity, as RNEA leaves them (the values)
        self.vaddr = np.full(N, sixvector_base(self.data.v, nJ, "data.v"), dtype=np.int64)
        self.aaddr = np.full(N, sixvector_base(self.data.a_gf, nJ, "data.a_gf"), dtype=np.int64)
        self.grav = np.ascontiguousarray(m.gravity.linear, dtype=float)

    def _placements(self, Q, F) -> list:
        """The stages' placements (``forwardKinematics`` on the horizon models) and fext of the forces F;
        returns the rows of q."""
        K, nq, N, big, Qb = self.K, self.model.nq, self.N, self.big, self._Qb
        rows = self._q.load(Q)
        Q = self._q.buf
        fk = pin.forwardKinematics
        for c, bd in enumerate(self.big_datas):
            n = min(K, N - c * K)
            Qb[c, :n * nq] = Q[c * K:c * K + n].reshape(-1)
            fk(big, bd, Qb[c])
        joint_forces(F, self.addr, self.model.njoints, self.cj, self.ci, self.cf, 0, 0, N)
        return rows

    def values(self, Q, V, A, F, p_ref, k_v, k_q):
        """(u (N, nv), Psi (N, nf)) without derivatives (the line search's evaluations): the placements,
        then per stage ``rnea`` with fext, whose joint velocities and accelerations give Psi."""
        m, d, N = self.model, self.data, self.N
        Q = self._placements(Q, F)
        V, A = self._v.load(V), self._a.load(A)
        addr, vaddr, aaddr, nJ, cj, p_loc, grav = (self.addr, self.vaddr, self.aaddr, m.njoints, self.cj,
                                                   self.p_loc, self.grav)
        k_v, k_q = float(k_v), float(k_q)
        psi, u = np.empty((N, self.nf)), np.empty((N, self.nv))
        rnea = pin.rnea
        for i, (q, v, a, fx) in enumerate(zip(Q, V, A, self.fexts)):
            rnea(m, d, q, v, a, fx)
            contact_values(addr, vaddr, aaddr, nJ, cj, p_loc, grav, p_ref, k_v, k_q, u, psi, i, i + 1)
        return u, psi

    def linearize(self, Q, V, A, F, p_ref, k_v, k_q):
        """(u (N, nv), Psi (N, nf), Ju (N, nv, nz), Jpsi (N, nf, nz)) with world-aligned forces F."""
        m, d, N, nv, nf = self.model, self.data, self.N, self.nv, self.nf
        Q = self._placements(Q, F)
        V, A = self._v.load(V), self._a.load(A)
        Vb, Ab = self._v.buf, self._a.buf
        addr, dq_rows, nJ, cj, p_loc, sup, nsup, root = (self.addr, self.dq_rows, m.njoints, self.cj, self.p_loc,
                                                         self.sup, self.nsup, self.root)
        k_v, k_q = float(k_v), float(k_q)
        nz = 3 * nv + nf
        u, psi = np.empty((N, nv)), np.empty((N, nf))
        Ju, Jpsi = np.empty((N, nv, nz)), np.empty((N, nf, nz))
        rnead = pin.computeRNEADerivatives
        for i, (q, v, a, fx) in enumerate(zip(Q, V, A, self.fexts)):
            rnead(m, d, q, v, a, fx)
            contact_linearization(addr, dq_rows, nJ, cj, p_loc, sup, nsup, root, Vb, Ab, F, p_ref, k_v, k_q, u,
                                  Ju, Jpsi, psi, i, i + 1)
        return u, psi, Ju, Jpsi

    def _agrees(self, cd: ContactDynamicsStack) -> bool:
        """The same u, Psi, Ju, Jpsi as the numpy stack and the compiled Jacobians at random states."""
        m, N, nv, nf = self.model, self.N, self.nv, self.nf
        rng = np.random.default_rng(2)
        Q = np.array([pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq)) for _ in range(N)])
        V, A, F = rng.standard_normal((N, nv)), rng.standard_normal((N, nv)), rng.standard_normal((N, nf))
        p_ref = rng.standard_normal((len(self.cj), 3))
        k_v, k_q = 3.0, 7.0
        got = self.linearize(Q, V, A, F, p_ref, k_v, k_q)
        cd.compute(Q, V, A, F)
        psi, Ju, Jpsi = stack_jacobians(cd, F, p_ref, None, k_v, k_q)
        ref = (cd.tau, psi, Ju, Jpsi)
        got += self.values(Q, V, A, F, p_ref, k_v, k_q)
        ref += (cd.tau, psi)
        return all(np.allclose(a, b, rtol=1e-10, atol=1e-10 * max(1.0, float(np.abs(b).max())))
                   for a, b in zip(got, ref))


def stack_jacobians(cd: ContactDynamicsStack, F, p_ref, R_ref, k_v: float, k_q: float):
    """(Psi (N, nf), Ju (N, nv, nz), Jpsi (N, nf, nz)) from a computed :class:`ContactDynamicsStack`, point and
    surface contacts (:func:`.kernels.contact_jacobians`; R_ref: the surface contacts' target orientations)."""
    N, nv, nf = cd.N, cd.nv, cd.nf
    nz = 3 * nv + nf
    Ju, Jpsi, psi = np.zeros((N, nv, nz)), np.zeros((N, nf, nz)), np.empty((N, nf))
    off = np.ascontiguousarray(cd.lin_rows[:, 0], dtype=np.int64)
    sidx = np.full(cd.nc, -1, dtype=np.int64)
    sidx[cd.surface] = np.arange(int(cd.surface.sum()))
    if cd.any_surface:
        psi_R, D = cd.rotation_error(R_ref)
    else:
        psi_R, D = np.zeros((N, 0, 3)), np.zeros((N, 0, 3, 3))
    contact_jacobians(np.ascontiguousarray(cd.mats), np.ascontiguousarray(cd.p), np.ascontiguousarray(cd.w),
                      np.ascontiguousarray(cd.aw), np.ascontiguousarray(cd.vp), np.ascontiguousarray(cd.ap),
                      np.ascontiguousarray(F, dtype=float), p_ref, k_v, k_q, cd.dq, cd.dv, cd.M, off, sidx,
                      np.ascontiguousarray(psi_R), np.ascontiguousarray(D), Ju, Jpsi, psi)
    return psi, Ju, Jpsi


class StageModel:
    """The stage functions of the inverse-dynamics problem over N stages, with their Jacobians.

    Per stage i: the control u_i = ID(q_i, v_i, a_i, f_i) (19) with world-aligned contact
    forces f_i, and Baumgarte's contact rows Psi_i = psi_a + k_v psi_v + k_q psi (20) of the
    point and surface contacts (3 and 6 rows); their Jacobians in z_i = (dq_i, dv_i, da_i, df_i) (tangent increments),
    ``Ju = [dID/dq, dID/dv, M, -J_cᵀ]`` and ``Jpsi``. The passive rows S̄ᵀ u_i (21) are rows of u.

    Without contacts: :class:`.dynamics.RNEADerivativesStack` (and ``rnea`` on a horizon
    model of K copies for the values). With point contacts only: the compiled
    :class:`ContactLinearization` where Pinocchio's storage allows it, else
    :class:`.contact_kinematics.ContactDynamicsStack` and :func:`.kernels.contact_jacobians`
    (the kinematic identities are in :mod:`.kernels`). The contact targets p_ref of (10) are
    ``targets`` (:class:`.targets.ContactTargets`).

    ``disturbance`` (:meth:`set_disturbance`, a :class:`.disturbance.StageDisturbance`): a constant
    generalized force d (nv,) on the robot besides its motors, or None; the stage torque is then
    u_i = ID(q_i, v_i, a_i, f_i) - d in :meth:`values`, :meth:`linearize` and :meth:`control` (d is
    constant, so the Jacobians do not change), and every row built from u (the passive rows, the
    torque cost, the constraints) sees it.
    """

    def __init__(self, problem: Problem, N: int):
        robot = problem.robot
        self.robot, self.N = robot, N
        self.nv, self.nq = robot.nv, robot.nq
        self.contacts = problem.contacts
        self.nc = len(self.contacts)
        self.nf = problem.n_contact
        if self.nc:
            bg = problem.baumgarte
            self.k_v, self.k_q = float(bg.k_v), float(bg.k_q)
            self.cd = ContactDynamicsStack(robot, self.contacts, N)
            self.cd1 = ContactDynamicsStack(robot, self.contacts, 1)
            # the compiled path on one Data per stage when Pinocchio's storage allows it (else the stack)
            self.lin = ContactLinearization.build(robot, self.contacts, N, self.cd)
            self.lin1 = ContactLinearization.build(robot, self.contacts, 1, self.cd1)
        else:
            self.dyn = RNEADerivativesStack(robot.model, N)
            # values by rnea in chunks of K stages on a horizon model of K copies (its Data holds
            # (K nv)² matrices: K nv <= 256, as the stacked RNEA backend)
            self.values_chunk = K = max(1, min(N, VALUES_MODEL_SIZE // robot.nv))
            self.values_model = horizon_model(robot.model, K)
            self.values_data = self.values_model.createData()
            self._u = np.empty((N, robot.nv))
            self._no_rows, self._no_rows_z = np.zeros((N, 0)), np.zeros((N, 0, 3 * robot.nv))
        self._data = robot.create_data()
        self.targets = ContactTargets(robot, self.contacts)
        self._disturbance = StageDisturbance(robot)

    @property
    def disturbance(self) -> np.ndarray | None:
        """d of u = ID - d, None when there is none."""
        return self._disturbance.value

    def set_disturbance(self, d) -> None:
        """The constant generalized disturbance d (nv,) of u = ID - d (None: none); raises ``ValueError``
        naming the problem when d is not a finite (nv,) vector."""
        self._disturbance.set(d)

    @property
    def p_ref(self) -> np.ndarray | None:
        """The contact targets' positions (n_contacts, 3), None until fixed."""
        return self.targets.p_ref

    def values(self, Q, V, A, F) -> tuple[np.ndarray, np.ndarray]:
        """(u (N, nv), Psi (N, nf)) at the N stages."""
        u, psi = self._id_values(Q, V, A, F)
        return self._disturbance.torque(u), psi

    def linearize(self, Q, V, A, F):
        """(u, Psi, Ju (N, nv, nz), Jpsi (N, nf, nz)), z = (dq, dv, da, df)."""
        u, psi, Ju, Jpsi = self._id_linearize(Q, V, A, F)
        return self._disturbance.torque(u), psi, Ju, Jpsi

    def control(self, q, v, a0, f0) -> np.ndarray:
        """(33): u = ID(q, v, a_0, f_0) - d at one state."""
        return self._disturbance.torque(self._id_control(q, v, a0, f0))

    def _id_values(self, Q, V, A, F) -> tuple[np.ndarray, np.ndarray]:
        """(ID (N, nv), Psi (N, nf)) of :meth:`values`."""
        N, nv = self.N, self.nv
        if not self.nc:
            K, big, bd, u = self.values_chunk, self.values_model, self.values_data, self._u
            Q, V, A = (np.ascontiguousarray(x) for x in (Q, V, A))
            for s in range(0, N, K):
                e = min(s + K, N)
                if e - s == K:
                    u[s:e] = pin.rnea(big, bd, Q[s:e].reshape(-1), V[s:e].reshape(-1), A[s:e].reshape(-1)).reshape(
                        K, nv)
                else:
                    m, d = self.robot.model, self._data
                    for i in range(s, e):
                        u[i] = pin.rnea(m, d, Q[i], V[i], A[i])
            return u.copy(), np.zeros((N, 0))
        if self.lin is not None:
            return self.lin.values(Q, V, A, F, self.p_ref, self.k_v, self.k_q)
        cd = self.cd
        cd.compute(Q, V, A, F)
        return cd.tau.copy(), cd.baumgarte(self.p_ref, self.targets.R_ref, self.k_v, self.k_q)[0]

    def _id_linearize(self, Q, V, A, F):
        """(ID, Psi, Ju, Jpsi) of :meth:`linearize`."""
        N, nv, nf = self.N, self.nv, self.nf
        nz = 3 * nv + nf
        if not self.nc:
            dyn = self.dyn
            dyn.compute(Q, V, A)
            Ju = np.empty((N, nv, nz))
            pack_torque_jacobian(dyn.dq, dyn.dv, dyn.M, Ju)
            return dyn.tau.copy(), self._no_rows, Ju, self._no_rows_z
        if self.lin is not None:
            return self.lin.linearize(Q, V, A, F, self.p_ref, self.k_v, self.k_q)
        cd = self.cd
        cd.compute(Q, V, A, F)
        psi, Ju, Jpsi = stack_jacobians(cd, F, self.p_ref, self.targets.R_ref, self.k_v, self.k_q)
        return cd.tau.copy(), psi, Ju, Jpsi

    def _id_control(self, q, v, a0, f0) -> np.ndarray:
        """ID(q, v, a_0, f_0) at one state."""
        if not self.nc:
            return pin.rnea(self.robot.model, self._data, q, v, np.ascontiguousarray(a0)).copy()
        a0, f0 = np.ascontiguousarray(a0)[None], np.ascontiguousarray(f0)[None]
        if self.lin1 is not None:
            return self.lin1.values(q[None], v[None], a0, f0, self.p_ref, self.k_v, self.k_q)[0][0]
        cd = self.cd1
        cd.compute(q[None], v[None], a0, f0)
        return cd.tau[0].copy()


