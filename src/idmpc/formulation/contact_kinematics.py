"""Inverse dynamics with world-aligned contact forces, and Baumgarte's contact constraint, over a horizon.

Per stage only Pinocchio calls run, their results copied into stacks; all the
algebra is whole-horizon numpy (:class:`ContactDynamicsStack`).

Per stage i (``per_stage`` backend, one ``Data``):

1. ``forwardKinematics(q_i)`` and the placements ``oMi`` of the contact bodies,
   which turn the world-aligned forces into the joint-local spatial forces
   ``fext`` that RNEA takes (all stages at once, numpy);
2. ``computeRNEADerivatives(q_i, v_i, a_i, fext_i)``: ``ID`` and its derivatives,
   with ``fext`` held fixed *in the joint frames*;
3. ``getJointAccelerationDerivatives(joint, WORLD)`` per contact body (RNEA's
   derivatives fill the kinematic terms it needs): the derivatives of the body's
   world spatial velocity ``ov`` and acceleration ``oa`` (and ``J``).

Everything else is derived from these world quantities (no LOCAL_WORLD_ALIGNED
getter: NOTES.md). For a point ``p`` on a body with ``ov = (u, w)``, ``oa = (au, aw)``:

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
``y^T M`` are formed as one batched matmul of 6-vector coefficients with the
stacked matrices ``(Vq, Aq, Av, J)``.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin


def _cross(a, b):
    """a x b for stacks of 3-vectors (last axis), broadcasting."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    np.subtract(a1 * b2, a2 * b1, out=out[..., 0])
    np.subtract(a2 * b0, a0 * b2, out=out[..., 1])
    np.subtract(a0 * b1, a1 * b0, out=out[..., 2])
    return out


#: slots of the stacked matrices: d ov/dq, d oa/dq, d oa/dv, J (world, 6 x nv each)
VQ, AQ, AV, JJ = 0, 1, 2, 3


class ContactDynamicsStack:
    """``u = ID(q_i, v_i, a_i, f_i)``, its derivatives and the contact kinematics for N stages.

    After :meth:`compute`: ``tau`` (N, nv), ``dq``, ``dv``, ``M`` (N, nv, nv) as
    Pinocchio gives them (fext fixed in the joint frames; see
    :meth:`id_q_force_term` for the world-aligned correction), ``mats``
    (N, nc, 4, 6, nv) the world body-derivative matrices per contact, and the
    contact kinematics ``p`` (N, nc, 3), ``R`` (N, nc, 3, 3), ``w``, ``aw``,
    ``vp``, ``ap`` (N, nc, 3).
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
        self.fext = pin.StdVec_Force()
        for _ in range(self.model.njoints):
            self.fext.append(pin.Force.Zero())
        self._fref = [self.fext[j] for j in self.joints]  # references into fext (modified in place)
        nv = self.nv
        self.tau = np.zeros((N, nv))
        self.dq = np.zeros((N, nv, nv))
        self.dv = np.zeros((N, nv, nv))
        self.M = np.zeros((N, nv, nv))
        self.H = np.zeros((N, self.nj, 4, 4))
        self._rows = [(self.tau[i], self.dq[i], self.dv[i], self.M[i]) for i in range(N)]
        self._Hrows = [self.H[i] for i in range(N)]
        self.mats = np.zeros((N, self.nc, 4, 6, nv))
        self._mats_rows = self.mats.reshape(-1, nv)  # a view
        self._cj = [c.joint_id for c in self.contacts]

    # ------------------------------------------------------------------ Pinocchio pass
    def local_forces(self, R_joint: np.ndarray, F: np.ndarray) -> np.ndarray:
        """Joint-local spatial forces (N, nj, 6) from world-aligned contact forces F (N, nf)."""
        Rj = R_joint[:, self._jidx]  # (N, nc, 3, 3)
        f_w = F[:, self.lin_rows]  # (N, nc, 3)
        f_l = np.einsum("ncji,ncj->nci", Rj, f_w)  # R^T f
        lin = f_l
        ang = _cross(self.p_local[None], f_l)
        if self.any_surface:
            t_w = F[:, self.ang_rows]
            ang = ang.copy()
            ang[:, self.surface] += np.einsum("ncji,ncj->nci", Rj[:, self.surface], t_w)
        phi = np.concatenate([lin, ang], axis=-1)  # (N, nc, 6)
        if self.nj == self.nc and np.array_equal(self._jidx, np.arange(self.nc)):
            return phi
        return np.einsum("jc,ncr->njr", self._inc, phi)

    def compute(self, Q: np.ndarray, V: np.ndarray, A: np.ndarray, F: np.ndarray) -> None:
        """Evaluate at the (N, nq) configurations Q, (N, nv) V and A, and (N, nf) world-aligned forces F."""
        m, d = self.model, self.data
        oMi = d.oMi
        joints = self.joints
        fk = pin.forwardKinematics
        for i, Hi in enumerate(self._Hrows):
            fk(m, d, Q[i])
            for k, j in enumerate(joints):
                Hi[k] = oMi[j].homogeneous
        R_joint = self.H[:, :, :3, :3]
        phi = self.local_forces(R_joint, F)
        fref = self._fref
        rnea_d, getter, WORLD = pin.computeRNEADerivatives, pin.getJointAccelerationDerivatives, pin.WORLD
        copy = np.copyto
        tau_d = d.tau
        out = []
        extend = out.extend
        cj = self._cj
        fext = self.fext
        for i, (tau, dq, dv, M) in enumerate(self._rows):
            phi_i = phi[i]
            for k, fr in enumerate(fref):
                fr.vector = phi_i[k]
            dq_i, dv_i, M_i = rnea_d(m, d, Q[i], V[i], A[i], fext)
            copy(tau, tau_d)
            copy(dq, dq_i)
            copy(dv, dv_i)
            copy(M, M_i)
            for j in cj:
                extend(getter(m, d, j, WORLD))
        # the getters' (6, nv) blocks, in (stage, contact, slot) order, into the stack in one copy
        np.concatenate(out, axis=0, out=self._mats_rows)
        self._kinematics(V, A)

    def _kinematics(self, V, A):
        mats = self.mats
        J = mats[:, :, JJ]  # (N, nc, 6, nv)
        Hc = self.H[:, self._jidx]  # (N, nc, 4, 4)
        Rj, tj = Hc[..., :3, :3], Hc[..., :3, 3]
        self.p = np.einsum("ncij,cj->nci", Rj, self.p_local) + tj
        self.R = np.matmul(Rj, self.R_local[None]) if self.any_surface else None
        ov = np.matmul(J, V[:, None, :, None])[..., 0]  # (N, nc, 6)
        oa = np.matmul(J, A[:, None, :, None])[..., 0] + 0.5 * np.matmul(mats[:, :, AV], V[:, None, :, None])[..., 0]
        self.w, self.aw = ov[..., 3:], oa[..., 3:]
        self.vp = ov[..., :3] + _cross(self.w, self.p)
        self.ap = oa[..., :3] + _cross(self.aw, self.p) + _cross(self.w, self.vp)

    # ------------------------------------------------------------------ contact quantities
    def point_jacobian_times(self, x: np.ndarray) -> np.ndarray:
        """(J_p x, J_ang x) for a stack x (N, nv): (N, nc, 3) each."""
        Jx = np.matmul(self.mats[:, :, JJ], x[:, None, :, None])[..., 0]
        return Jx[..., :3] - _cross(self.p, Jx[..., 3:]), Jx[..., 3:]

    def rotation_error(self, R_ref: np.ndarray):
        """psi_R = vee(E - E^T)/2 with E = R R_ref^T, and D = d psi_R / d theta_world = (tr(E) I - E)/2."""
        R = self.R[:, self.surface]
        E = np.matmul(R, np.swapaxes(R_ref, -1, -2)[None])
        psi = 0.5 * np.stack([E[..., 2, 1] - E[..., 1, 2], E[..., 0, 2] - E[..., 2, 0],
                              E[..., 1, 0] - E[..., 0, 1]], axis=-1)
        tr = np.trace(E, axis1=-2, axis2=-1)
        D = 0.5 * (tr[..., None, None] * np.eye(3) - E)
        return psi, D
