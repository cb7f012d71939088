"""Inverse dynamics with world-aligned contact forces, and Baumgarte's contact constraint, over a horizon.

Per stage only Pinocchio calls run, their results copied into stacks; all the
algebra is whole-horizon numpy (:class:`ContactDynamicsStack`). This is the numpy
path of the contact residual, its reference; the compiled path of
:mod:`idmpc.formulation._id_kernels` does the same maths without the copies, in numba.

Per stage i (``per_stage`` backend, one ``Data``):

1. ``forwardKinematics(q_i)`` and the placements ``oMi`` (one copy of a view of
   Pinocchio's storage), which turn the world-aligned forces into the joint-local
   spatial forces ``fext`` that RNEA takes (all stages at once, numpy);
2. ``computeRNEADerivatives(q_i, v_i, a_i, fext_i)``: ``ID`` and its derivatives,
   with ``fext`` held fixed *in the joint frames*, and the world ``J``, ``dJ``
   (and ``dAdq``, ``dAdv``) it fills, copied out;
3. no getter: what ``getJointAccelerationDerivatives(joint, WORLD)`` would return
   per contact body (the derivatives of the body's world spatial velocity ``ov``
   and acceleration ``oa``, and ``J``) is rebuilt for the whole horizon from those
   stacks (:meth:`ContactDynamicsStack._derivatives`), and only its products with
   coefficients are formed (:meth:`ContactDynamicsStack.products`).

Everything else is derived from these world quantities (not Pinocchio's
frame-acceleration derivatives in LOCAL_WORLD_ALIGNED, which are not the derivatives of the
world-aligned velocity or classical acceleration). For a point ``p`` on a body with ``ov = (u, w)``, ``oa = (au, aw)``:

* ``v_p = u + w x p``; classical acceleration ``a_p = au + aw x p + w x v_p``;
* ``dp/dq = J_lin - [p]x J_ang =: J_p`` (also ``dv_p/dv`` and ``da_p/da``);
* ``dv_p/dq = Vq_lin - [p]x Vq_ang + [w]x J_p``;
* ``da_p/dq = Aq_lin - [p]x Aq_ang + [aw]x J_p - [v_p]x Vq_ang + [w]x dv_p/dq``;
* ``da_p/dv = Av_lin - [p]x Av_ang - [v_p]x J_ang + [w]x J_p``;
* the values come from the derivatives: ``ov = J v``, ``oa = J a + Av v / 2``
  (``oa - J a`` is quadratic in v).

Since RNEA's derivatives hold ``fext`` fixed in the joint frames, world-aligned
forces add ``-J_p^T [f]x J_ang`` (and ``-J_ang^T [tau]x J_ang`` for a moment) to
``dID/dq``. The residual needs only products with multipliers, so the products
``y^T M`` of 6-vector coefficients with ``(Vq, Aq, Av, J)`` are taken directly
from the stacks (one batched matmul), the matrices themselves never formed.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.lib.stride_tricks import as_strided


def _levi_civita() -> np.ndarray:
    e = np.zeros((3, 3, 3))
    e[0, 1, 2] = e[1, 2, 0] = e[2, 0, 1] = 1.0
    e[0, 2, 1] = e[2, 1, 0] = e[1, 0, 2] = -1.0
    return np.ascontiguousarray(e.transpose(1, 2, 0).reshape(9, 3))  # (a_i b_j) -> (a x b)_k


_EPS = _levi_civita()


def cross(a, b):
    """a x b for stacks of 3-vectors (last axis), broadcasting: the outer products times the Levi-Civita map.

    Three numpy calls whatever the stack's shape (the componentwise formula takes ten).
    """
    o = a[..., :, None] * b[..., None, :]
    return np.matmul(o.reshape(o.shape[:-2] + (9,)), _EPS)


#: slots of the stacked matrices: d ov/dq, d oa/dq, d oa/dv, J (world, 6 x nv each)
VQ, AQ, AV, JJ = 0, 1, 2, 3


class ContactDynamicsStack:
    """``u = ID(q_i, v_i, a_i, f_i)``, its derivatives and the contact kinematics for N stages.

    After :meth:`compute`: ``tau`` (N, nv), ``dq``, ``dv``, ``M`` (N, nv, nv) as
    Pinocchio gives them (fext fixed in the joint frames; the formulation adds the
    world-aligned correction), :meth:`products` with the world body-derivative
    matrices per contact (:attr:`mats`, (N, nc, 4, 6, nv), for diagnostics), and the
    contact kinematics ``p`` (N, nc, 3), ``R`` (N, nc, 3, 3), ``w``, ``aw``,
    ``vp``, ``ap`` (N, nc, 3).

    Per stage only three Pinocchio calls run (``forwardKinematics``, setting
    ``fext``, ``computeRNEADerivatives``) and a few ``np.copyto`` of their outputs:
    the placements ``oMi`` and the forces ``fext`` are read and written through
    (N-independent) numpy views of Pinocchio's own storage, and the world Jacobian
    ``J`` and its time variation ``dJ`` that RNEA's derivatives fill are copied
    out. The kinematic derivatives that ``getJointAccelerationDerivatives(WORLD)``
    would return per contact body are rebuilt from ``J``, ``dJ`` for the whole
    horizon at once (:meth:`_derivatives`), term by term as Pinocchio forms them.
    """

    def __init__(self, robot, contacts, N: int):
        self.model = robot.model
        self.data = robot.model.createData()
        self.N, self.nv = N, robot.nv
        self.contacts = list(contacts)
        self.nc = len(self.contacts)
        self.dims = np.array([c.dim for c in self.contacts])
        self.nf = int(self.dims.sum())
        self.surface = np.array([c.dim == 6 for c in self.contacts])
        self.any_surface = bool(self.surface.any())
        self.joints = sorted({c.joint_id for c in self.contacts})
        self._jidx = np.array([self.joints.index(c.joint_id) for c in self.contacts])
        self.nj = len(self.joints)
        self.p_local = np.array([c.placement.translation for c in self.contacts])  # (nc, 3)
        self.R_local = np.array([c.placement.rotation for c in self.contacts])  # (nc, 3, 3)
        # force rows of each contact in f: linear [k, k+3), angular [k+3, k+6) for surfaces
        off = np.concatenate([[0], np.cumsum(self.dims)[:-1]]).astype(int)
        self.lin_rows = (off[:, None] + np.arange(3)[None, :])  # (nc, 3)
        self.ang_rows = off[self.surface][:, None] + 3 + np.arange(3)[None, :]
        # joint -> contacts incidence, to accumulate forces per joint
        self._inc = np.zeros((self.nj, self.nc))
        self._inc[self._jidx, np.arange(self.nc)] = 1.0
        self._one_per_joint = self.nj == self.nc and np.array_equal(self._jidx, np.arange(self.nc))
        m = self.model
        self.fext = pin.StdVec_Force()
        for _ in range(m.njoints):
            self.fext.append(pin.Force.Zero())
        nv, nJ = self.nv, m.njoints
        self.tau = np.zeros((N, nv))
        self.dq = np.zeros((N, nv, nv))
        self.dv = np.zeros((N, nv, nv))
        self.M = np.zeros((N, nv, nv))
        self.JdJ = np.zeros((N, 6, 4 * nv))  # [J | dJ | dAdq | dAdv] of every stage, world frame
        self.oMi = np.zeros((N, nJ, 3, 4))  # [R | t] of every joint and stage
        self._phi = np.zeros((N, nJ, 6))  # joint-local external forces of every joint and stage
        self._rows = [(self.tau[i], self.dq[i], self.dv[i], self.M[i], self.JdJ[i, :, :nv], self.JdJ[i, :, nv:2 * nv],
                       self.oMi[i], self._phi[i], self.JdJ[i, :, 2 * nv:3 * nv], self.JdJ[i, :, 3 * nv:])
                      for i in range(N)]
        self._cols = np.zeros((N, 2, 6, nv))
        self._Mstack = np.zeros((N, 6, 6, nv))
        self._pick_m, self._pick_y, self._P3_blocks = [0, 0, 1], [0, 1, 0], [0, 4, 1]
        self._cj = np.array([c.joint_id for c in self.contacts])
        # Structure of the kinematic derivatives of each contact body (see _derivatives):
        # support[i, k] = 1 if dof k moves joint i; parent joint of each dof's joint.
        support = np.zeros((nJ, nv))
        dof_parent = np.zeros(nv, dtype=int)
        for j in range(1, nJ):
            for i in m.supports[j][1:]:
                support[j, m.idx_vs[i]:m.idx_vs[i] + m.nvs[i]] = 1.0
            dof_parent[m.idx_vs[j]:m.idx_vs[j] + m.nvs[j]] = m.parents[j]
        self._supT = support.T.copy()  # (nv, njoints)
        mask = support[self._cj]  # (nc, nv): the columns each contact body's derivatives fill
        self._mask = mask[:, None, :]
        self._mask2 = mask
        # the dJ term of d oa/dq is skipped by Pinocchio on the columns of a root joint (parent 0)
        self._not_root = (dof_parent > 0).astype(float)
        self._dof_parent = dof_parent
        # Every joint below the root(s) with one dof (revolute, prismatic): then Pinocchio's
        # dAdv = dJ + ov_P x J and dAdq + g x J = oa_P x J + ov_P x dJ column by column (see _derivatives).
        self._one_dof = all(m.nvs[j] == 1 for j in range(1, nJ) if m.parents[j] > 0)
        # X(m) = [[w]x, [u]x; 0, [w]x] of a motion m = (u, w) as a linear map: X = (m @ G).reshape(6, 6)
        G = np.zeros((6, 6, 6))
        for blk_r, blk_c, comp in ((0, 0, 3), (3, 3, 3), (0, 3, 0)):
            for k in range(3):
                e = np.zeros(3)
                e[k] = 1.0
                G[comp + k, blk_r:blk_r + 3, blk_c:blk_c + 3] = pin.skew(e)
        self._G = G.reshape(6, 36)
        # the same bilinear maps on outer products o = m y^T (flattened a * 6 + b):
        # X(m) y = o @ G36, X(m)^T y = o @ G36T
        self._G36 = np.ascontiguousarray(G.transpose(0, 2, 1).reshape(36, 6))
        self._G36T = np.ascontiguousarray(G.reshape(36, 6))
        self._bind_views()
        if self._one_dof:
            self._check_one_dof()

    def _check_one_dof(self) -> None:
        """Keep the dAdq / dAdv shortcut only if it reproduces the general column terms at a random state."""
        N, nv = self.N, self.nv
        m = self.model
        rng = np.random.default_rng(1)
        Q = np.array([pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq)) for _ in range(N)])
        V, A = rng.standard_normal((N, nv)), rng.standard_normal((N, nv))
        F = rng.standard_normal((N, self.nf))
        self.compute(Q, V, A, F)
        fast = self._Mstack.copy()
        self._one_dof = False
        self._derivatives(V, A)
        gen = self._Mstack
        scale = max(1.0, float(np.abs(gen).max()))
        ok = (np.abs(fast[:, 0] - gen[:, 0] - gen[:, 2]).max() <= 1e-12 * scale
              and np.abs(fast[:, 1] - gen[:, 1] - gen[:, 4]).max() <= 1e-12 * scale)
        self._one_dof = bool(ok)
        self._Mstack[...] = 0.0

    # ------------------------------------------------------------------ Pinocchio storage
    def _bind_views(self) -> None:
        """Numpy views of data.oMi, fext, data.J and data.dJ; checked once, else per-element access."""
        m, d = self.model, self.data
        nJ = m.njoints
        self._views = False
        try:
            R0 = d.oMi[0].rotation
            addr = [d.oMi[j].rotation.ctypes.data for j in range(nJ)]
            t_off = d.oMi[0].translation.ctypes.data - addr[0]
            f0 = self.fext[0].vector
            faddr = [self.fext[j].vector.ctypes.data for j in range(nJ)]
            so, sf = (addr[1] - addr[0], faddr[1] - faddr[0]) if nJ > 1 else (96, 48)
            ok = (R0.strides == (8, 24) and t_off == 72 and f0.strides == (8,) and f0.flags.writeable
                  and all(b - a == so for a, b in zip(addr, addr[1:]))
                  and all(b - a == sf for a, b in zip(faddr, faddr[1:])))
            if ok:
                self._oMi_view = as_strided(R0, shape=(nJ, 3, 4), strides=(so, 8, 24), writeable=False)
                self._fext_view = as_strided(f0, shape=(nJ, 6), strides=(sf, 8))
                self._J_view, self._dJ_view = d.J, d.dJ
                self._dAdq_view, self._dAdv_view = d.dAdq, d.dAdv
                # check: the views follow Pinocchio's calls
                rng = np.random.default_rng(0)
                q = pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq))
                v, a = rng.standard_normal(m.nv), rng.standard_normal(m.nv)
                phi = rng.standard_normal((nJ, 6))
                np.copyto(self._fext_view, phi)
                pin.forwardKinematics(m, d, q)
                H = np.array([d.oMi[j].homogeneous[:3] for j in range(nJ)])
                ok = np.array_equal(self._oMi_view, H)
                ok &= all(np.array_equal(self.fext[j].vector, phi[j]) for j in range(nJ))
                pin.computeRNEADerivatives(m, d, q, v, a, self.fext)
                ok &= np.array_equal(self._J_view, d.J) and np.array_equal(self._dJ_view, d.dJ)
                ok &= np.array_equal(self._dAdq_view, d.dAdq) and np.array_equal(self._dAdv_view, d.dAdv)
                ok &= not np.array_equal(self._J_view, 0.0) or m.nv == 0
                self._fext_view[...] = 0.0
                self._views = bool(ok)
        except Exception:  # noqa: BLE001 - any binding difference: fall back to per-element access
            self._views = False
        if not self._views:
            for j in range(nJ):
                self.fext[j] = pin.Force.Zero()

    # ------------------------------------------------------------------ Pinocchio pass
    def local_forces(self, R_joint: np.ndarray, F: np.ndarray) -> np.ndarray:
        """Joint-local spatial forces (N, nj, 6) from world-aligned contact forces F (N, nf)."""
        Rj = R_joint[:, self._jidx]  # (N, nc, 3, 3)
        f_w = F[:, self.lin_rows]  # (N, nc, 3)
        f_l = np.matmul(f_w[..., None, :], Rj)[..., 0, :]  # R^T f
        ang = cross(self.p_local[None], f_l)
        if self.any_surface:
            t_w = F[:, self.ang_rows]
            ang[:, self.surface] += np.einsum("ncji,ncj->nci", Rj[:, self.surface], t_w)
        phi = np.concatenate([f_l, ang], axis=-1)  # (N, nc, 6)
        if self._one_per_joint:
            return phi
        return np.einsum("jc,ncr->njr", self._inc, phi)

    def compute(self, Q: np.ndarray, V: np.ndarray, A: np.ndarray, F: np.ndarray) -> None:
        """Evaluate at the (N, nq) configurations Q, (N, nv) V and A, and (N, nf) world-aligned forces F."""
        m, d = self.model, self.data
        fk, rnea_d = pin.forwardKinematics, pin.computeRNEADerivatives
        copy = np.copyto
        rows = self._rows
        views = self._views
        if views:
            oMi_v = self._oMi_view
            for i, row in enumerate(rows):
                fk(m, d, Q[i])
                copy(row[6], oMi_v)
        else:
            oMi = d.oMi
            for i, row in enumerate(rows):
                fk(m, d, Q[i])
                for j in self.joints:
                    row[6][j] = oMi[j].homogeneous[:3]
        self._phi[:, self.joints] = self.local_forces(self.oMi[:, self.joints, :, :3], F)
        fext = self.fext
        tau_d = d.tau
        if views:
            fext_v, J_v, dJ_v = self._fext_view, self._J_view, self._dJ_view
            one = self._one_dof
            dAdq_v, dAdv_v = self._dAdq_view, self._dAdv_view
            for i, (tau, dq, dv, M, J, dJ, _, phi, dAdq, dAdv) in enumerate(rows):
                copy(fext_v, phi)
                dq_i, dv_i, M_i = rnea_d(m, d, Q[i], V[i], A[i], fext)
                copy(tau, tau_d)
                copy(dq, dq_i)
                copy(dv, dv_i)
                copy(M, M_i)
                copy(J, J_v)
                copy(dJ, dJ_v)
                if one:
                    copy(dAdq, dAdq_v)
                    copy(dAdv, dAdv_v)
        else:
            for i, (tau, dq, dv, M, J, dJ, _, phi, dAdq, dAdv) in enumerate(rows):
                for j in self.joints:
                    fext[j].vector = phi[j]
                dq_i, dv_i, M_i = rnea_d(m, d, Q[i], V[i], A[i], fext)
                copy(tau, tau_d)
                copy(dq, dq_i)
                copy(dv, dv_i)
                copy(M, M_i)
                copy(J, d.J)
                copy(dJ, d.dJ)
                if self._one_dof:
                    copy(dAdq, d.dAdq)
                    copy(dAdv, d.dAdv)
        self._derivatives(V, A)

    def _cols2(self, JdJ):
        """(N, nv, 6, 2): the columns (J_k, dJ_k) of every dof k, as a view of the stack [J | dJ]."""
        N, nv = self.N, self.nv
        s0, s1, s2 = JdJ.strides
        return as_strided(JdJ, shape=(N, nv, 6, 2), strides=(s0, s2, s1, nv * s2), writeable=False)

    def _derivatives(self, V, A):
        """The kinematic derivatives of the contact bodies and their kinematics, from the stacked J, dJ.

        ``getJointAccelerationDerivatives(WORLD)`` of a contact body c fills, on each
        column k of its support (P the parent joint of the joint of dof k,
        ``vt = ov_P - ov_c``, ``at = oa_P - oa_c``, ``ov_0 = oa_0 = 0``):
        ``d ov/dq = vt x J_k``, ``d oa/dv = d ov/dq + dJ_k``,
        ``d oa/dq = at x J_k + vt x dJ_k`` (the last term not on a root joint's columns)
        and ``d oa/da = J_k``. By linearity in vt and at they split into terms of the
        columns alone (``Pv = ov_P x J_k``, ``Pa = oa_P x J_k``, ``Pvd = ov_P x dJ_k``,
        shared by all contacts) and ``X(ov_c) [J | dJ]``, ``X(oa_c) J``, whose products
        with coefficients y are taken as ``(X^T y) . [J | dJ]`` (:meth:`products`):
        the (N, nc, 4, 6, nv) matrices are never formed (see :attr:`mats`).
        ``ov_i = sum_k J_k v_k`` and ``oa_i = sum_k (J_k a_k + dJ_k v_k)`` over the support of joint i.
        """
        N, nv = self.N, self.nv
        JdJ = self.JdJ
        J, dJ = JdJ[..., :nv], JdJ[..., nv:2 * nv]
        Vb = V[:, None, :]
        cols = self._cols
        np.multiply(J, Vb, out=cols[:, 0])
        np.multiply(J, A[:, None, :], out=cols[:, 1])
        cols[:, 1] += dJ * Vb
        Z = np.matmul(cols, self._supT).swapaxes(-1, -2)  # (N, 2, njoints, 6): ov_i, oa_i
        Ms = self._Mstack  # (N, 6 blocks, 6, nv): Pv, Pa, dJ, J, Pvd, dJ off the root columns
        if self._one_dof:
            # Pinocchio's forward pass has dAdv = dJ + Pv, and dAdq = Pa + ov_P x (ov_P x J), which is
            # Pa + Pvd with one dof per non-root joint (there dJ_k = ov_k x J_k = ov_P x J_k): block 0
            # holds dAdv, block 1 dAdq, block 4 nothing (see products; checked in _check_one_dof).
            Ms[:, 0] = JdJ[..., 3 * nv:]
            Ms[:, 1] = JdJ[..., 2 * nv:3 * nv]
        else:
            # Pv, Pvd, Pa: bilinear in (ov_P or oa_P, J_k or dJ_k) column by column
            Zp = Z[:, :, self._dof_parent]  # (N, 2, nv, 6)
            mo = Zp[:, self._pick_m]  # (N, 3, nv, 6): ov_P, ov_P, oa_P
            yo = JdJ[..., :2 * nv].swapaxes(1, 2).reshape(N, 2, nv, 6)[:, self._pick_y]  # J_k, dJ_k, J_k
            o = mo[..., :, None] * yo[..., None, :]
            P3 = np.matmul(o.reshape(N, 3, nv, 36), self._G36)  # (N, 3, nv, 6)
            Ms[:, self._P3_blocks] = P3.swapaxes(2, 3)
        Ms[:, 2] = dJ
        Ms[:, 3] = J
        np.multiply(dJ, self._not_root, out=Ms[:, 5])
        # contact kinematics
        Zc = Z[:, :, self._cj]  # (N, 2, nc, 6)
        self.ov, self.oa = Zc[:, 0], Zc[:, 1]
        self._Xc = np.matmul(Zc, self._G).reshape(N, 2, self.nc, 1, 6, 6)  # X(ov_c), X(oa_c)
        Hc = self.oMi[:, self._cj]  # (N, nc, 3, 4)
        Rj, tj = Hc[..., :3], Hc[..., 3]
        self.p = np.matmul(Rj, self.p_local[None, :, :, None])[..., 0] + tj
        self.R = np.matmul(Rj, self.R_local[None]) if self.any_surface else None
        ov, oa = self.ov, self.oa
        self.w, self.aw = ov[..., 3:], oa[..., 3:]
        self.vp = ov[..., :3] + cross(self.w, self.p)
        self.ap = oa[..., :3] + cross(self.aw, self.p) + cross(self.w, self.vp)

    def dual_x(self, m: np.ndarray, y: np.ndarray) -> np.ndarray:
        """X(m)^T y for stacks of motions m and 6-vectors y (last axis, broadcasting)."""
        o = m[..., :, None] * y[..., None, :]
        return np.matmul(o.reshape(o.shape[:-2] + (36,)), self._G36T)

    def products(self, C: np.ndarray) -> np.ndarray:
        """sum_c sum_slot C[:, s, c, slot] . mats[:, c, slot] for coefficients C (N, S, nc, 4, 6): (N, S, nv).

        Slots VQ, AQ, AV, JJ as in :attr:`mats` (d ov/dq, d oa/dq, d oa/dv, J), taken
        without forming mats (see :meth:`_derivatives`).
        """
        N, S, nc = C.shape[:3]
        cvq, caq, cav, cjj = C[:, :, :, VQ], C[:, :, :, AQ], C[:, :, :, AV], C[:, :, :, JJ]
        K = np.empty((N, S, nc, 6, 6))
        a = np.add(cvq, cav, out=K[:, :, :, 0])
        K[:, :, :, 1] = caq
        K[:, :, :, 2] = cav
        K[:, :, :, 4] = caq
        # X(ov_c)^T [a, caq] and X(oa_c)^T caq as row vectors times the X matrices
        Y = np.empty((N, S, nc, 2, 1, 6))
        Y[:, :, :, 0, 0] = a
        Y[:, :, :, 1, 0] = caq
        Xv = np.matmul(Y, self._Xc[:, 0][:, None])[..., 0, :]  # (N, S, nc, 2, 6)
        Xa = np.matmul(Y[:, :, :, 1], self._Xc[:, 1, :, 0][:, None])[..., 0, :]  # (N, S, nc, 6)
        np.subtract(cjj, Xv[:, :, :, 0], out=K[:, :, :, 3])
        K[:, :, :, 3] -= Xa
        np.negative(Xv[:, :, :, 1], out=K[:, :, :, 5])
        if self._one_dof:
            K[:, :, :, 2] = -cvq  # Pv = dAdv - dJ: block 0 is dAdv
            K[:, :, :, 4] = 0.0
        P = np.matmul(K.reshape(N, S * nc, 36), self._Mstack.reshape(N, 36, self.nv))
        return (P.reshape(N, S, nc, self.nv) * self._mask2).sum(axis=2)

    @property
    def mats(self) -> np.ndarray:
        """(N, nc, 4, 6, nv): getJointAccelerationDerivatives(WORLD) of each contact body and stage
        (d ov/dq, d oa/dq, d oa/dv, d oa/da = J). Diagnostics: the residual never forms them."""
        N, nv, nc = self.N, self.nv, self.nc
        Ms = self._Mstack
        Pv, Pa, dJ, J, Pvd, dJr = (Ms[:, k][:, None] for k in range(6))
        Xv, Xa = self._Xc[:, 0, :, 0], self._Xc[:, 1, :, 0]
        if self._one_dof:  # block 0 = dAdv = Pv + dJ, block 1 = dAdq = Pa + Pvd (see _derivatives)
            Pv = Pv - dJ
            Pvd = 0.0
        m = self._mask
        out = np.empty((N, nc, 4, 6, nv))
        out[:, :, VQ] = m * (Pv - np.matmul(Xv, J))
        out[:, :, AQ] = m * (Pa - np.matmul(Xa, J) + Pvd - np.matmul(Xv, dJr))
        out[:, :, AV] = out[:, :, VQ] + m * dJ
        out[:, :, JJ] = m * J
        return out

    # ------------------------------------------------------------------ contact quantities
    def point_jacobian_times(self, x: np.ndarray) -> np.ndarray:
        """(J_p x, J_ang x) for a stack x (N, nv): (N, nc, 3) each."""
        Jx = np.matmul(self.JdJ[:, :, :self.nv], (x[:, None, :] * self._mask2).swapaxes(1, 2)).swapaxes(1, 2)
        return Jx[..., :3] - cross(self.p, Jx[..., 3:]), Jx[..., 3:]

    def baumgarte(self, p_ref: np.ndarray, R_ref: np.ndarray | None, k_v: float, k_q: float):
        """Baumgarte's rows Psi (N, nf) (20) after :meth:`compute` (targets p_ref (nc, 3) or per stage
        (N, nc, 3), R_ref as :meth:`rotation_error`): psi_a + k_v psi_v + k_q psi, the 3
        point rows of every contact and the 3 rotation rows aw + k_v w + k_q psi_R of a surface contact;
        and (psi_R, D) of :meth:`rotation_error` (None without surface contacts)."""
        psi = np.empty((self.N, self.nf))
        p_ref = np.asarray(p_ref)
        psi[:, self.lin_rows] = self.ap + k_v * self.vp + k_q * (self.p - (p_ref if p_ref.ndim == 3 else p_ref[None]))
        rot = None
        if self.any_surface:
            s = self.surface
            psi_R, _D = rot = self.rotation_error(R_ref)
            psi[:, self.ang_rows] = self.aw[:, s] + k_v * self.w[:, s] + k_q * psi_R
        return psi, rot

    def rotation_error(self, R_ref: np.ndarray):
        """psi_R = vee(E - E^T)/2 with E = R R_ref^T, and D = d psi_R / d theta_world = (tr(E) I - E)/2;
        R_ref: the surface contacts' target orientations (n_surface, 3, 3), or per stage (N, n_surface, 3, 3)."""
        R = self.R[:, self.surface]
        Rt = np.swapaxes(np.asarray(R_ref), -1, -2)
        E = np.matmul(R, Rt if Rt.ndim == 4 else Rt[None])
        psi = 0.5 * np.stack([E[..., 2, 1] - E[..., 1, 2], E[..., 0, 2] - E[..., 2, 0],
                              E[..., 1, 0] - E[..., 0, 1]], axis=-1)
        tr = np.trace(E, axis1=-2, axis2=-1)
        D = 0.5 * (tr[..., None, None] * np.eye(3) - E)
        return psi, D
