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
from .contact_sets import contact_sets, force_columns
from .disturbance import StageDisturbance
from .dynamics import RNEADerivativesStack, horizon_copies, horizon_model, horizon_pieces
from .kernels import (
    contact_jacobians,
    contact_linearization,
    contact_values,
    pack_free_stages,
    zero_force_entries,
)
from .targets import ContactTargets

__all__ = ["ContactLinearization", "ContactSetStages", "RowBuffer", "StageModel"]

#: the stages that :class:`ContactLinearization` evaluates into as many Pinocchio ``Data`` before one compiled
#: call reads them all: each call's dispatch costs about as much as the kernel's work on one stage, and a few
#: Data stay in the core's cache (N of them do not, between updates)
DATA_BATCH = 4

#: contact-set tables whose stage groups :meth:`StageModel.set_contact_sets` keeps (then it starts afresh)
GROUP_CACHE = 64

class RowBuffer:
    """A persistent (K, n) buffer and the list of its row views, for the per-stage Pinocchio loops.

    Iterating a numpy array creates a view per row at every pass; the loops iterate this list instead,
    the stack copied into the buffer once per call (:meth:`load`).
    """

    __slots__ = ("buf", "rows", "K")

    def __init__(self, K: int, n: int):
        self.buf = np.empty((K, n))
        self.rows = list(self.buf)
        self.K = K

    def load(self, a) -> list:
        """Copy the (n, n_cols) stack a, n <= K, into the first n rows; their views."""
        n = len(a)
        if n == self.K:
            np.copyto(self.buf, a)
            return self.rows
        np.copyto(self.buf[:n], a)
        return self.rows[:n]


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
    def build(cls, robot, contacts, N: int, reference: ContactDynamicsStack, share=None):
        if not reference._one_dof or reference.any_surface:  # point contacts only
            return None
        try:
            lin = cls(robot, contacts, N, share)
        except LayoutError:
            return None
        return lin if lin._agrees(reference) else None

    def __init__(self, robot, contacts, N: int, share: ContactLinearization | None = None):
        """``share``: another instance on the same robot and N (another contact set) whose Data, horizon
        models and row buffers this one uses too (its contact tables and fext are its own): the sets are
        evaluated one after the other, and the same few Data stay in cache."""
        m = self.model = robot.model
        self.N, self.nv, self.nf = N, robot.nv, 3 * len(contacts)
        nJ = m.njoints
        B = min(DATA_BATCH, N)
        datas, fexts = stage_datas(m, B) if share is None else (share.datas, [zero_fext(m) for _ in range(B)])
        self.datas = datas
        self._stage_datas = [datas[i % B] for i in range(N)]
        addr, self.dq_rows = address_table(m, datas, fexts, robot.nv)
        # the placements: horizon models of K copies, one Data per chunk (its size grows as (K nv)³)
        if share is not None:
            self.K, self.big, self.big_datas, self._Qb = share.K, share.big, share.big_datas, share._Qb
            K = self.K
        else:
            chunks = -(-N // horizon_copies(robot.nv, N))
            self.K = K = -(-N // chunks)
            self.big = horizon_model(m, K)
            self.big_datas = [self.big.createData() for _ in range(chunks)]
            self._Qb = np.tile(pin.neutral(m), (chunks, K))  # the unused copies of the last chunk stay neutral
        # stage i's row: the addresses of Data i % B, its own fext and its placements in copy i % K of its chunk
        self.fexts = fexts + [zero_fext(m) for _ in range(N - B)]
        self.addr = addr[np.arange(N) % B]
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
        self._q, self._v, self._a = ((share._q, share._v, share._a) if share is not None else
                                     (RowBuffer(N, m.nq), RowBuffer(N, robot.nv), RowBuffer(N, robot.nv)))
        # the joints' local velocities and accelerations with gravity, as RNEA leaves them (the values)
        self.vaddr = np.array([sixvector_base(d.v, nJ, "data.v") for d in self._stage_datas], dtype=np.int64)
        self.aaddr = np.array([sixvector_base(d.a_gf, nJ, "data.a_gf") for d in self._stage_datas], dtype=np.int64)
        self.grav = np.ascontiguousarray(m.gravity.linear, dtype=float)

    def _placements(self, Q, F) -> list:
        """The placements of the n = len(Q) <= N stages (``forwardKinematics`` on the horizon models) and
        fext of the forces F; returns the rows of q."""
        K, nq, big, Qb = self.K, self.model.nq, self.big, self._Qb
        N = len(Q)
        rows = self._q.load(Q)
        Q = self._q.buf
        fk = pin.forwardKinematics
        for c, bd in enumerate(self.big_datas):
            n = min(K, N - c * K)
            if n <= 0:
                break
            Qb[c, :n * nq] = Q[c * K:c * K + n].reshape(-1)
            fk(big, bd, Qb[c])
        joint_forces(F, self.addr, self.model.njoints, self.cj, self.ci, self.cf, 0, 0, N)
        return rows

    def values(self, Q, V, A, F, p_ref, k_v, k_q):
        """(u (n, nv), Psi (n, nf)) of the first n = len(Q) <= N stage rows without derivatives (the line
        search's evaluations): the placements, then per stage ``rnea`` with fext, whose joint velocities and
        accelerations give Psi. p_ref (n, nc, 3): the stages' contact targets."""
        m, ds, N, B = self.model, self._stage_datas, len(Q), len(self.datas)
        Q = self._placements(Q, F)
        V, A = self._v.load(V), self._a.load(A)
        addr, vaddr, aaddr, nJ, cj, p_loc, grav = (self.addr, self.vaddr, self.aaddr, m.njoints, self.cj,
                                                   self.p_loc, self.grav)
        k_v, k_q = float(k_v), float(k_q)
        psi, u = np.empty((N, self.nf)), np.empty((N, self.nv))
        rnea, fx = pin.rnea, self.fexts
        for i0 in range(0, N, B):  # B stages into their B Data, then one compiled call reads them
            i1 = min(i0 + B, N)
            for i in range(i0, i1):
                rnea(m, ds[i], Q[i], V[i], A[i], fx[i])
            contact_values(addr, vaddr, aaddr, nJ, cj, p_loc, grav, p_ref, k_v, k_q, u, psi, i0, i1)
        return u, psi

    def linearize(self, Q, V, A, F, p_ref, k_v, k_q):
        """(u (n, nv), Psi (n, nf), Ju (n, nv, nz), Jpsi (n, nf, nz)) of the first n = len(Q) <= N stage rows
        with world-aligned forces F (n, nf) and contact targets p_ref (n, nc, 3)."""
        m, ds, N, nv, nf, B = self.model, self._stage_datas, len(Q), self.nv, self.nf, len(self.datas)
        Q = self._placements(Q, F)
        V, A = self._v.load(V), self._a.load(A)
        Vb, Ab = self._v.buf, self._a.buf
        addr, dq_rows, nJ, cj, p_loc, sup, nsup, root = (self.addr, self.dq_rows, m.njoints, self.cj, self.p_loc,
                                                         self.sup, self.nsup, self.root)
        k_v, k_q = float(k_v), float(k_q)
        nz = 3 * nv + nf
        u, psi = np.empty((N, nv)), np.empty((N, nf))
        Ju, Jpsi = np.empty((N, nv, nz)), np.empty((N, nf, nz))
        rnead, fx = pin.computeRNEADerivatives, self.fexts
        for i0 in range(0, N, B):
            i1 = min(i0 + B, N)
            for i in range(i0, i1):
                rnead(m, ds[i], Q[i], V[i], A[i], fx[i])
            contact_linearization(addr, dq_rows, nJ, cj, p_loc, sup, nsup, root, Vb, Ab, F, p_ref, k_v, k_q, u,
                                  Ju, Jpsi, psi, i0, i1)
        return u, psi, Ju, Jpsi

    def _agrees(self, cd: ContactDynamicsStack) -> bool:
        """The same u, Psi, Ju, Jpsi as the numpy stack and the compiled Jacobians at random states."""
        m, N, nv, nf = self.model, self.N, self.nv, self.nf
        rng = np.random.default_rng(2)
        Q = np.array([pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq)) for _ in range(N)])
        V, A, F = rng.standard_normal((N, nv)), rng.standard_normal((N, nv)), rng.standard_normal((N, nf))
        p_ref = rng.standard_normal((N, len(self.cj), 3))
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
    surface contacts (:func:`.kernels.contact_jacobians`; p_ref (N, nc, 3) the stages' contact targets, R_ref
    (N, n_surface, 3, 3) the surface contacts' target orientations)."""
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


class ContactSetStages:
    """The stage functions of the stages whose active contacts are one subset S of the problem's contacts.

    ``S``: the indices of the active contacts in ``problem.contacts``; ``cols``: their columns in the
    problem's f (n_f), ``zcols``: the columns of z = (dq, dv, da, df_S) in the problem's z, ``surf``: the
    indices of S's surface contacts among the problem's. Evaluates n <= N stages at once: u (19) and Psi
    (20) of the contacts S, and their Jacobians in (dq, dv, da, df_S). Point contacts on one-dof joints:
    the compiled :class:`ContactLinearization` of capacity N (its stage rows reused for any n); else the
    numpy :class:`.contact_kinematics.ContactDynamicsStack`, one per number of stages n (built at its first
    use); no contact: ``rnea`` / ``computeRNEADerivatives`` per stage on one ``Data``. ``share``: the
    compiled path of every contact, whose Data, horizon models and buffers the compiled path of S shares.
    """

    def __init__(self, robot, contacts, S: tuple, N: int, k_v: float, k_q: float, built=None, share=None):
        self.robot, self.S, self.N, self.nv = robot, tuple(S), N, robot.nv
        self.k_v, self.k_q = k_v, k_q
        self.contacts = [contacts[c] for c in S]
        cols, _owner = force_columns(contacts)
        self.cols = np.concatenate([cols[c] for c in S]) if S else np.zeros(0, dtype=np.int64)
        self.nf = len(self.cols)
        self.zcols = np.concatenate([np.arange(3 * robot.nv), 3 * robot.nv + self.cols])
        surf = np.cumsum([c.dim == 6 for c in contacts]) - 1
        self.surf = np.array([surf[c] for c in S if contacts[c].dim == 6], dtype=np.int64)
        self._stacks: dict = {}
        self.lin = None
        if not S:
            self.model, self.data = robot.model, robot.create_data()
        elif built is not None:  # the stack and the compiled path of the StageModel (every contact)
            self._stacks[N], self.lin = built
        else:
            self._stacks[N] = cd = ContactDynamicsStack(robot, self.contacts, N)
            self.lin = ContactLinearization.build(robot, self.contacts, N, cd, share)

    def _stack(self, n: int) -> ContactDynamicsStack:
        cd = self._stacks.get(n)
        if cd is None:
            cd = self._stacks[n] = ContactDynamicsStack(self.robot, self.contacts, n)
        return cd

    def values(self, Q, V, A, F, P, R):
        """(u (n, nv), Psi (n, nf_S)) of n stages; F (n, nf_S), P (n, |S|, 3), R (n, n_surface_S, 3, 3)."""
        n = len(Q)
        if not self.S:
            m, d, rnea = self.model, self.data, pin.rnea
            u = np.empty((n, self.nv))
            for i in range(n):
                u[i] = rnea(m, d, Q[i], V[i], A[i])
            return u, np.zeros((n, 0))
        if self.lin is not None:
            return self.lin.values(Q, V, A, F, P, self.k_v, self.k_q)
        cd = self._stack(n)
        cd.compute(Q, V, A, F)
        return cd.tau.copy(), cd.baumgarte(P, R, self.k_v, self.k_q)[0]

    def linearize(self, Q, V, A, F, P, R):
        """(u, Psi, Ju (n, nv, 3 nv + nf_S), Jpsi (n, nf_S, 3 nv + nf_S)) of n stages."""
        n, nv = len(Q), self.nv
        if not self.S:
            m, d, rnead = self.model, self.data, pin.computeRNEADerivatives
            u, Ju = np.empty((n, nv)), np.empty((n, nv, 3 * nv))
            for i in range(n):
                dq, dv, M = rnead(m, d, Q[i], V[i], A[i])
                u[i], Ju[i, :, :nv], Ju[i, :, nv:2 * nv], Ju[i, :, 2 * nv:] = d.tau, dq, dv, M
            return u, np.zeros((n, 0)), Ju, np.zeros((n, 0, 3 * nv))
        if self.lin is not None:
            return self.lin.linearize(Q, V, A, F, P, self.k_v, self.k_q)
        cd = self._stack(n)
        cd.compute(Q, V, A, F)
        psi, Ju, Jpsi = stack_jacobians(cd, F, P, R, self.k_v, self.k_q)
        return cd.tau.copy(), psi, Ju, Jpsi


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
    ``targets`` (:class:`.targets.ContactTargets`), the same at every stage unless set per stage
    (:meth:`set_contact_targets`).

    **Per-stage contact sets** (:meth:`set_contact_sets`): the problem's contacts are the candidates, and
    stage i has an active subset of them (default: all, at every stage). The arrays keep the problem's
    layout: f (N, n_f), Psi (N, n_f) and the columns of Ju, Jpsi follow ``problem.contacts``; an inactive
    contact's force does not enter u_i (its columns of Ju are zero) and its rows of Psi and Jpsi are zero
    (the solver decides what they stand for). With point contacts on the compiled path the stages are
    evaluated in one pass of the path of every contact, the inactive contacts' forces set to zero and their
    columns and rows then zeroed (:meth:`_masked`); otherwise grouped by contact set, by one
    :class:`ContactSetStages` per distinct set. A set's evaluator (which also gives the control (33) of
    stage 0's set) is built at the set's first use and kept: switching sets builds no model.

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
        self.n_surface = sum(c.dim == 6 for c in self.contacts)
        if self.nc:
            bg = problem.baumgarte
            self.k_v, self.k_q = float(bg.k_v), float(bg.k_q)
            self.cd = ContactDynamicsStack(robot, self.contacts, N)
            self.cd1 = ContactDynamicsStack(robot, self.contacts, 1)
            # the compiled path on one Data per stage when Pinocchio's storage allows it (else the stack)
            self.lin = ContactLinearization.build(robot, self.contacts, N, self.cd)
            self.lin1 = ContactLinearization.build(robot, self.contacts, 1, self.cd1)
            if self.lin is not None:  # the masked evaluation's kernel compiled (or loaded) here, not at a
                e = np.zeros(0, dtype=np.int64)  # gait's first switch inside an update
                zero_force_entries(e, e, 0, np.zeros((1, 1)), np.zeros((1, 1, 1)), np.zeros((1, 1, 1)))
        else:
            self.dyn = RNEADerivativesStack(robot.model, N)
            # values by rnea in balanced pieces of stages on horizon models of their copies (each call's
            # output copied out before the next: one Data per size)
            self.values_pieces = horizon_pieces(robot.model, N, shared_data=True)
            self._no_rows, self._no_rows_z = np.zeros((N, 0)), np.zeros((N, 0, 3 * robot.nv))
        self._data = robot.create_data()
        self.targets = ContactTargets(robot, self.contacts)
        self._disturbance = StageDisturbance(robot, rows=N)
        # per-stage contact sets: the table (N, nc), the evaluators by set, the groups of stages (None: all
        # contacts at every stage, the evaluators above); per-stage targets (None: the targets' at every stage)
        self._force_owner = force_columns(self.contacts)[1]
        self.active = np.ones((N, self.nc), dtype=bool)
        self._active_forces: tuple | None = None  # (the table, its force columns' mask)
        self._sets: dict = {}
        self._groups: list | None = None  # [the table, its groups (None until needed)]: see _group_list
        self._mask: tuple | None = None  # the masked evaluation's indices of the table (_masking)
        self._group_cache: dict = {}
        self._stage_p = self._stage_R = None
        self._P = np.empty((N, self.nc, 3))
        self._R = np.empty((N, self.n_surface, 3, 3)) if self.n_surface else None

    @property
    def disturbance(self) -> np.ndarray | None:
        """d of u = ID - d, None when there is none."""
        return self._disturbance.value

    def set_disturbance(self, d) -> None:
        """The constant generalized disturbance d (nv,) of u = ID - d (None: none); raises ``ValueError``
        naming the problem when d is not a finite (nv,) vector."""
        self._disturbance.set(d)

    def bind_disturbance(self, d: np.ndarray) -> None:
        """d read in place from the caller's float64 (nv,) array at every :meth:`linearize` (and
        :meth:`refresh_disturbance`; :meth:`.disturbance.StageDisturbance.bind`)."""
        self._disturbance.bind(d)

    def refresh_disturbance(self) -> None:
        """Read a bound d now (:meth:`linearize` does; the values between two linearizations use the same d)."""
        self._disturbance.refresh()

    @property
    def p_ref(self) -> np.ndarray | None:
        """The contact targets' positions (n_contacts, 3), None until fixed."""
        return self.targets.p_ref

    # ------------------------------------------------------------------ per-stage contact sets
    def set_contact_sets(self, active) -> None:
        """Stage i's active contacts: ``active`` None (all, at every stage), an (N, n_contacts) boolean array,
        or N sequences of contact names (:func:`.contact_sets.contact_sets`, whose errors it raises). The
        evaluator of a set is built at its first use and kept, and so are the groups of a table (a gait's
        tables recur: the same one at consecutive updates until a switch crosses a node, and once per
        cycle), up to :data:`GROUP_CACHE` tables. With the masked evaluation (:meth:`_masking`) the groups
        and their evaluators are built only when asked for (:attr:`groups`): the masked pass needs neither."""
        table = contact_sets(self.contacts, self.N, active)
        if np.array_equal(table, self.active):  # the same table: the same object, whose derived arrays stand
            table = self.active
        self.active = table
        if table.all():
            self._groups = self._mask = None
            return
        key = table.tobytes()
        cache = self._group_cache
        hit = cache.get(key)
        if hit is None:
            entry = [table.copy(), None]
            hit = (entry, self._masking(table))
            if hit[1] is None:  # the grouped evaluation: its groups now
                self._group_list(entry)
            if len(cache) >= GROUP_CACHE:
                cache.clear()
            cache[key] = hit
        self._groups, self._mask = hit

    def _group_list(self, entry: list) -> list:
        """The groups of the table of a cache entry [table, groups]: (evaluator, stage indices, flat indices
        of :meth:`_group`) per contact set, in order of first stage; built at the first call and kept."""
        if entry[1] is None:
            groups: dict = {}
            for i, row in enumerate(entry[0]):
                groups.setdefault(tuple(int(c) for c in np.flatnonzero(row)), []).append(i)
            entry[1] = [self._group(self._evaluator(S), np.asarray(idx, dtype=np.int64)) for S, idx in groups.items()]
        return entry[1]

    def _masking(self, table) -> tuple | None:
        """What the masked evaluation of a table needs (None without the compiled path of every contact, or
        with a surface contact): the force mask (N, n_f) (1 on the active contacts' columns, 0 elsewhere)
        and the inactive contacts' entries: their flat indices in Psi (N, n_f), and their stages and force
        columns (for :func:`.kernels.zero_force_entries`)."""
        if self.lin is None or self.n_surface:
            return None
        N, nf = self.N, self.nf
        off = ~table[:, self._force_owner]
        ii, cc = (np.ascontiguousarray(x, dtype=np.int64) for x in np.nonzero(off))
        return (~off).astype(float), np.ravel_multi_index((ii, cc), (N, nf)), ii, cc

    def _group(self, ev: ContactSetStages, idx: np.ndarray) -> tuple:
        """(ev, idx, flat indices): the group's entries in the flattened (N, n_f) F and Psi, (N, nc, 3) p_ref,
        (N, n_surface, 3, 3) R_ref, (N, nv, nz) Ju and (N, n_f, nz) Jpsi, so that gathering and scattering a
        group is one ``take`` / ``put`` each (fancy indexing in three dimensions costs far more)."""
        N, nv, nf, nc, ns = self.N, self.nv, self.nf, self.nc, self.n_surface
        nz = 3 * nv + nf

        def flat(shape, *axes):
            return np.ravel_multi_index(np.ix_(*axes), shape).ravel()
        three = np.arange(3)
        S = np.asarray(ev.S, dtype=np.int64)
        return (ev, idx, flat((N, nf), idx, ev.cols), flat((N, nc, 3), idx, S, three),
                flat((N, ns, 3, 3), idx, ev.surf, three, three) if ev.surf.size else None,
                flat((N, nv, nz), idx, np.arange(nv), ev.zcols), flat((N, nf, nz), idx, ev.cols, ev.zcols))

    @property
    def groups(self) -> list:
        """[(the :class:`ContactSetStages` of a set, the indices of its stages)] in order of first stage; []
        when every contact is active at every stage (the default evaluators)."""
        return [] if self._groups is None else [(g[0], g[1]) for g in self._group_list(self._groups)]

    @property
    def uniform(self) -> bool:
        """Every contact active at every stage (the default)."""
        return self._groups is None

    @property
    def active_forces(self) -> np.ndarray:
        """(N, n_f) bool, read-only: the columns of f of each stage's active contacts (once per table)."""
        cached = self._active_forces
        if cached is None or cached[0] is not self.active:
            af = self.active[:, self._force_owner]
            af.flags.writeable = False
            cached = self._active_forces = (self.active, af)
        return cached[1]

    def _evaluator(self, S: tuple) -> ContactSetStages:
        ev = self._sets.get(S)
        if ev is None:
            built = (self.cd, self.lin) if len(S) == self.nc else None
            ev = self._sets[S] = ContactSetStages(self.robot, self.contacts, S, self.N, self.k_v, self.k_q, built,
                                                  self.lin)
        return ev

    def set_contact_targets(self, p_ref, R_ref=None) -> None:
        """Per-stage contact targets: p_ref (N, n_contacts, 3) (or (n_contacts, 3), the same at every stage)
        and, with surface contacts, R_ref (N, n_surface, 3, 3) (or (n_surface, 3, 3)); p_ref None: back to
        ``targets`` at every stage. Raises ``ValueError`` naming a wrong shape or a non-finite entry."""
        if p_ref is None:
            self._stage_p = self._stage_R = None
            return
        N, nc, ns = self.N, self.nc, self.n_surface
        P = np.array(p_ref, dtype=float)
        if P.shape == (nc, 3):
            P = np.broadcast_to(P, (N, nc, 3)).copy()
        if P.shape != (N, nc, 3):
            raise ValueError(f"p_ref has shape {np.shape(p_ref)}; expected (N, n_contacts, 3) = ({N}, {nc}, 3)")
        if not np.isfinite(P).all():
            raise ValueError("p_ref contains NaN or inf")
        R = None
        if ns:
            if R_ref is None:
                raise ValueError(f"the problem has {ns} surface contacts: give their target orientations R_ref")
            R = np.array(R_ref, dtype=float)
            if R.shape == (ns, 3, 3):
                R = np.broadcast_to(R, (N, ns, 3, 3)).copy()
            if R.shape != (N, ns, 3, 3):
                raise ValueError(f"R_ref has shape {np.shape(R_ref)}; expected (N, n_surface, 3, 3) = "
                                 f"({N}, {ns}, 3, 3)")
            if not np.isfinite(R).all():
                raise ValueError("R_ref contains NaN or inf")
        elif R_ref is not None:
            raise ValueError("R_ref given but the problem has no surface contact")
        self._stage_p, self._stage_R = P, R

    def stage_targets(self) -> tuple[np.ndarray, np.ndarray | None]:
        """(p_ref (N, n_contacts, 3), R_ref (N, n_surface, 3, 3) or None): each stage's contact targets."""
        if self._stage_p is not None:
            return self._stage_p, self._stage_R
        tg = self.targets
        if tg.p_ref is None:
            raise ValueError("the contact targets are not fixed yet (targets.fix(q) or set_contact_targets)")
        np.copyto(self._P, tg.p_ref)
        if self._R is not None:
            np.copyto(self._R, tg.R_ref)
        return self._P, self._R

    def _masked(self, Q, V, A, F, jac: bool):
        """u, Psi (and Ju, Jpsi with jac) of per-stage sets in one pass of the compiled path of every
        contact: the inactive contacts' forces set to zero (so that they do not enter u, (19)), then their
        force columns of Ju and their rows of Psi and Jpsi set to zero: the numbers of the grouped
        evaluation, without gathering and scattering the groups."""
        fmask, pi, ii, cc = self._mask
        P = self.stage_targets()[0]
        Fm = F * fmask
        if not jac:
            u, psi = self.lin.values(Q, V, A, Fm, P, self.k_v, self.k_q)
            np.put(psi, pi, 0.0)
            return u, psi
        u, psi, Ju, Jpsi = self.lin.linearize(Q, V, A, Fm, P, self.k_v, self.k_q)
        zero_force_entries(ii, cc, 3 * self.nv, psi, Ju, Jpsi)
        return u, psi, Ju, Jpsi

    def _grouped(self, Q, V, A, F, jac: bool):
        """u, Psi (and Ju, Jpsi with jac) in the problem's layout, the stages evaluated by contact set."""
        if self._mask is not None:
            return self._masked(Q, V, A, F, jac)
        N, nv, nf = self.N, self.nv, self.nf
        nz = 3 * nv + nf
        P, R = self.stage_targets()
        u, psi = np.empty((N, nv)), np.zeros((N, nf))
        if jac:
            Ju, Jpsi = np.zeros((N, nv, nz)), np.zeros((N, nf, nz))
        take, put = np.take, np.put
        for ev, idx, fi, pi, ri, jui, jpi in self._group_list(self._groups):
            n = len(idx)
            args = (Q[idx], V[idx], A[idx], take(F, fi).reshape(n, ev.nf), take(P, pi).reshape(n, len(ev.S), 3),
                    None if ri is None else take(R, ri).reshape(n, len(ev.surf), 3, 3))
            if not jac:
                u[idx], pg = ev.values(*args)
                put(psi, fi, pg)
                continue
            u[idx], pg, Jug, Jpg = ev.linearize(*args)
            put(psi, fi, pg)
            put(Ju, jui, Jug)
            put(Jpsi, jpi, Jpg)
        return (u, psi, Ju, Jpsi) if jac else (u, psi)

    # ------------------------------------------------------------------ the stage functions
    def values(self, Q, V, A, F) -> tuple[np.ndarray, np.ndarray]:
        """(u (N, nv), Psi (N, nf)) at the N stages."""
        if not self.nc:
            return self._free_values(Q, V, A), self._no_rows
        u, psi = self._id_values(Q, V, A, F)
        return self._disturbance.apply(u), psi

    def linearize(self, Q, V, A, F):
        """(u, Psi, Ju (N, nv, nz), Jpsi (N, nf, nz)), z = (dq, dv, da, df); a bound d read anew."""
        if not self.nc:
            return self._free_linearize(Q, V, A)
        self._disturbance.refresh()
        u, psi, Ju, Jpsi = self._id_linearize(Q, V, A, F)
        return self._disturbance.apply(u), psi, Ju, Jpsi

    def control(self, q, v, a0, f0) -> np.ndarray:
        """(33): u = ID(q, v, a_0, f_0) - d at one state (stage 0's contact set)."""
        return self._disturbance.apply(self._id_control(q, v, a0, f0))

    def _free_values(self, Q, V, A) -> np.ndarray:
        """u = ID - d (N, nv), a new array, without contacts: rnea on the horizon pieces, each output copied
        (or d subtracted) into u as it comes, in one pass with or without d."""
        nv = self.nv
        u = np.empty((self.N, nv))
        rows = self._disturbance.rows()
        asc = np.ascontiguousarray
        Q, V, A = asc(Q), asc(V), asc(A)
        for s, e, big, bd in self.values_pieces:
            tau = pin.rnea(big, bd, Q[s:e].reshape(-1), V[s:e].reshape(-1), A[s:e].reshape(-1)).reshape(e - s, nv)
            if rows is None:
                u[s:e] = tau
            else:
                np.subtract(tau, rows[s:e], out=u[s:e])
        return u

    def _free_linearize(self, Q, V, A):
        """:meth:`linearize` without contacts: the derivative stacks packed into Ju and u = ID - d (a new
        array) by one compiled pass, which also copies a bound d into the rows of later values."""
        N, nv = self.N, self.nv
        dyn = self.dyn
        dyn.compute(Q, V, A)
        Ju, u = np.empty((N, nv, 3 * nv)), np.empty((N, nv))
        pack_free_stages(dyn.dq, dyn.dv, dyn.M, dyn.tau, *self._disturbance.kernel_operands(), Ju, u)
        return u, self._no_rows, Ju, self._no_rows_z

    def _id_values(self, Q, V, A, F) -> tuple[np.ndarray, np.ndarray]:
        """(ID (N, nv), Psi (N, nf)) of :meth:`values` with contacts, arrays the caller owns."""
        if self._groups is not None:
            return self._grouped(Q, V, A, F, False)
        P, R = self.stage_targets()
        if self.lin is not None:
            return self.lin.values(Q, V, A, F, P, self.k_v, self.k_q)
        cd = self.cd
        cd.compute(Q, V, A, F)
        return cd.tau.copy(), cd.baumgarte(P, R, self.k_v, self.k_q)[0]

    def _id_linearize(self, Q, V, A, F):
        """(ID, Psi, Ju, Jpsi) of :meth:`linearize` with contacts, arrays the caller owns."""
        if self._groups is not None:
            return self._grouped(Q, V, A, F, True)
        P, R = self.stage_targets()
        if self.lin is not None:
            return self.lin.linearize(Q, V, A, F, P, self.k_v, self.k_q)
        cd = self.cd
        cd.compute(Q, V, A, F)
        psi, Ju, Jpsi = stack_jacobians(cd, F, P, R, self.k_v, self.k_q)
        return cd.tau.copy(), psi, Ju, Jpsi

    def _id_control(self, q, v, a0, f0) -> np.ndarray:
        """ID(q, v, a_0, f_0) at one state, an array the caller owns."""
        if not self.nc:
            return pin.rnea(self.robot.model, self._data, q, v, np.ascontiguousarray(a0)).copy()
        a0, f0 = np.ascontiguousarray(a0)[None], np.ascontiguousarray(f0)[None]
        if self._groups is not None:  # stage 0's contact set
            ev = self._evaluator(tuple(int(c) for c in np.flatnonzero(self.active[0])))
            P, R = self.stage_targets()
            return ev.values(q[None], v[None], a0, np.ascontiguousarray(f0[:, ev.cols]), P[:1, ev.S],
                             R[:1, ev.surf] if ev.surf.size else None)[0][0]
        if self.lin1 is not None:
            return self.lin1.values(q[None], v[None], a0, f0, self.stage_targets()[0][:1], self.k_v, self.k_q)[0][0]
        cd = self.cd1
        cd.compute(q[None], v[None], a0, f0)
        return cd.tau[0].copy()
