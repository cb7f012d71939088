"""Compiled kernels of the inverse-dynamics residual with contacts: Pinocchio per stage, numba for the rest.

Per residual evaluation :class:`ContactResidualKernels` makes, per stage i, only the
Pinocchio calls (``integrate`` of the rollout (32), ``forwardKinematics``,
``computeRNEADerivatives`` with ``fext``, ``dDifference`` of the costates (24)-(25)),
each on its own ``Data`` so that nothing is copied out: three numba kernels read
and write Pinocchio's storage in place through the addresses of its Eigen buffers
(``tau``, ``dtau_dq``, ``dtau_dv``, ``M``, ``J``, ``dJ``, ``dAdq``, ``dAdv``,
``oMi``, and the ``fext`` vectors), fixed when the ``Data`` are built and checked
then (layout, strides, aliasing). The kernels are

1. :func:`_rollout`: a_i contiguous, (31) v_{i+1} = v_i + a_i dtau, v_i dtau, and
   on a vector space (32) q_{i+1} = q_i + v_i dtau;
2. :func:`joint_forces`: the joint-local ``fext`` of the world-aligned contact
   forces f_i from the placements ``oMi`` that ``forwardKinematics`` filled;
3. :func:`_assemble`: everything else of the TPBVP, stage by stage and contact by
   contact: beta (29); the contact kinematics p, v_p, a_p and the products of
   Baumgarte's Psi (20) and of the world-aligned force correction of dID/dq with
   the kinematic derivatives (without forming them, as
   :meth:`idmpc.stage.ContactDynamicsStack.products`); the cost gradients
   (the coordinate configuration cost through the free flyer's tangent map); the
   costates lambda (24)-(25) (the free flyer's as a reverse sum of world wrenches,
   :meth:`.inverse_dynamics.InverseDynamicsFormulation._free_flyer_lambdas`) and
   gamma (26)-(27); and the rows (28), (30), (20), (21) of F.

The maths is that of :mod:`idmpc.stage.contact_kinematics` and :mod:`.inverse_dynamics`
(whose numpy path stays the reference, and the fallback): see their docstrings
for the identities used. This path needs every non-root joint with one dof
(Pinocchio's ``dAdq``, ``dAdv`` then give the kinematic derivatives), a vector
space or one free flyer as the only Lie-group joint, no general constraint C, and
diagonal quadratic costs (the configuration ones on the coordinates); else the
formulation keeps the numpy path.
"""

from __future__ import annotations

import logging

import numpy as np
import pinocchio as pin
from numba import njit

from ..stage.buffers import (
    DADQ,
    DADV,
    DJAC,
    DQ,
    DV,
    JAC,
    MASS,
    OMI,
    TAU,
    LayoutError,
    address_table,
    cross3,
    joint_forces,
    stage_datas,
    view_at,
)

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------------------------- kernels
@njit(cache=True)
def _rollout(Us, v0, q0, dtau, A, V, Vd, Q, vector_space):
    """A = (a_i) contiguous; (31) V[i+1] = V[i] + dtau a_i; Vd[i] = dtau v_i; (32) on a vector space."""
    N, nv = A.shape
    for k in range(nv):
        V[0, k] = v0[k]
    for i in range(N):
        for k in range(nv):
            a = Us[i, k]
            A[i, k] = a
            Vd[i, k] = dtau * V[i, k]
            V[i + 1, k] = V[i, k] + dtau * a
    if vector_space:
        for k in range(nv):
            Q[0, k] = q0[k]
        for i in range(N):
            for k in range(nv):
                Q[i + 1, k] = Q[i, k] + Vd[i, k]


@njit(cache=True, inline="always")
def _yx(y, m, out):
    """out = y^T X(m) for the motion m = (u, w), X(m) = [[w]x, [u]x; 0, [w]x]: (y1 x w, y1 x u + y2 x w)."""
    a0, a1, a2 = cross3(y[0], y[1], y[2], m[3], m[4], m[5])
    b0, b1, b2 = cross3(y[0], y[1], y[2], m[0], m[1], m[2])
    c0, c1, c2 = cross3(y[3], y[4], y[5], m[3], m[4], m[5])
    out[0], out[1], out[2] = a0, a1, a2
    out[3], out[4], out[5] = b0 + c0, b1 + c1, b2 + c2


@njit(cache=True, inline="always")
def _tangent(g, x, R, ffv, ffq, vec_dofs, vec_cfg, out):
    """out = g^T dq/dtangent at the configuration x for a coordinate gradient g (nq): the free flyer's
    block R^T g_pos and 0.5 [[w, -z, y], [z, w, -x], [-y, x, w], [-x, -y, -z]]^T g_quat, identity elsewhere."""
    for e in range(vec_dofs.shape[0]):
        out[vec_dofs[e]] = g[vec_cfg[e]]
    for k in range(3):
        out[ffv + k] = R[0, k] * g[ffq] + R[1, k] * g[ffq + 1] + R[2, k] * g[ffq + 2]
    gx, gy, gz, gw = g[ffq + 3], g[ffq + 4], g[ffq + 5], g[ffq + 6]
    x_, y_, z_, w_ = x[ffq + 3], x[ffq + 4], x[ffq + 5], x[ffq + 6]
    out[ffv + 3] = 0.5 * (gx * w_ + gy * z_ - gz * y_ - gw * x_)
    out[ffv + 4] = 0.5 * (-gx * z_ + gy * w_ + gz * x_ - gw * y_)
    out[ffv + 5] = 0.5 * (gx * y_ - gy * x_ + gz * w_ - gw * z_)


@njit(cache=True, inline="always")
def _quat_rotation(x, o, R):
    """R of the unit quaternion x[o:o+4] = (x, y, z, w) (Eigen's formula, as _quat_to_rotation)."""
    qx, qy, qz, qw = x[o], x[o + 1], x[o + 2], x[o + 3]
    R[0, 0] = 1.0 - 2.0 * (qy * qy + qz * qz)
    R[1, 1] = 1.0 - 2.0 * (qx * qx + qz * qz)
    R[2, 2] = 1.0 - 2.0 * (qx * qx + qy * qy)
    R[0, 1] = 2.0 * (qx * qy - qz * qw)
    R[1, 0] = 2.0 * (qx * qy + qz * qw)
    R[0, 2] = 2.0 * (qx * qz + qy * qw)
    R[2, 0] = 2.0 * (qx * qz - qy * qw)
    R[1, 2] = 2.0 * (qy * qz - qx * qw)
    R[2, 1] = 2.0 * (qy * qz + qx * qw)


@njit(cache=True)
def _solve_transposed(J, o, b, out):
    """out = (J[o:o+6, o:o+6])^T^-1 b by Gaussian elimination with partial pivoting."""
    Mt = np.empty((6, 7))
    for r in range(6):
        for c in range(6):
            Mt[r, c] = J[o + c, o + r]
        Mt[r, 6] = b[r]
    for c in range(6):
        p = c
        best = abs(Mt[c, c])
        for r in range(c + 1, 6):
            if abs(Mt[r, c]) > best:
                best = abs(Mt[r, c])
                p = r
        if p != c:
            for k in range(c, 7):
                Mt[c, k], Mt[p, k] = Mt[p, k], Mt[c, k]
        inv = 1.0 / Mt[c, c]
        for r in range(c + 1, 6):
            f = Mt[r, c] * inv
            if f != 0.0:
                for k in range(c + 1, 7):
                    Mt[r, k] -= f * Mt[c, k]
    for r in range(5, -1, -1):
        s = Mt[r, 6]
        for k in range(r + 1, 6):
            s -= Mt[r, k] * out[k]
        out[r] = s / Mt[r, r]


@njit(cache=True)
def _assemble(Us, A, V, Q, JP, addr, meta, idx, cj, ci, cf, tree, p_ref, R_ref, wts, offs, kvq, dtau, F):
    """F (N, nx) of (20), (21), (28), (30) with beta (29) and the costates (24)-(27), see the module docstring.

    meta = (nv, nq, nf, nJ, on, n_passive, n_vec, free flyer?, its first dof, its first coordinate,
    dtau_dq / dtau_dv row-major?); idx = [passive dofs, vector-space dofs, their coordinates];
    ci[c] = (row of c in f, its moment row or -1, surface index or -1); cf[c] = (p_local, R_local (row-major));
    tree = (parent, first dof, number of dofs, 1 if a contact is on it or below) per joint (topological order);
    wts rows = diagonal weights (q, v, a, u, f, terminal q, terminal v); offs (N + 1, 5, n) = offsets c(t_i)
    of the gradients W x - c (q, v, a, u, f; row N: terminal q, v); kvq = (k_v, k_q). Pinocchio's J, dJ,
    dAdq, dAdv are column-major (column k at 6 k), M symmetric.
    """
    N = Us.shape[0]
    nv, nq, nf, nJ, on, npas, nvec, has_ff, ffv, ffq = (meta[0], meta[1], meta[2], meta[3], meta[4], meta[5],
                                                        meta[6], meta[7], meta[8], meta[9])
    dq_rows = meta[10] != 0
    passive = idx[:npas]
    vec_dofs = idx[npas:npas + nvec]
    vec_cfg = idx[npas + nvec:npas + 2 * nvec]
    nc = cj.shape[0]
    of, oe = nv, nv + nf
    k_v, k_q = kvq[0], kvq[1]
    Hq = np.zeros((N, nv))  # H_q,i and H_v,i: the stage terms of (25) and (27) over dtau
    Hv = np.zeros((N, nv))
    beta = np.empty(nv)
    ov = np.empty(6)
    oa = np.empty(6)
    Jx = np.empty(6)
    cAQ = np.empty(6)
    cVQ = np.empty(6)
    cJJ = np.empty(6)
    t6 = np.empty(6)
    K30 = np.empty(6)
    K50 = np.empty(6)
    K31 = np.empty(6)
    Rj = np.empty((3, 3))
    p = np.empty(3)
    parent, first, ndof, active = tree[:nJ], tree[nJ:2 * nJ], tree[2 * nJ:3 * nJ], tree[3 * nJ:4 * nJ]
    # per joint: its world spatial velocity ov_j = sum over its support of J_k v_k, oa_j = sum (J_k a_k + dJ_k v_k),
    # (J beta)_j; and the coefficients (cAQ, cVQ, K30, K50, K31) summed over the contacts on it or below
    OV = np.zeros((nJ, 6))
    OA = np.zeros((nJ, 6))
    JX = np.zeros((nJ, 6))
    CO = np.zeros((nJ, 5, 6))
    for i in range(N):
        tau = view_at(addr[i, TAU], nv)
        dq = view_at(addr[i, DQ], nv * nv)
        dv = view_at(addr[i, DV], nv * nv)
        M = view_at(addr[i, MASS], nv * nv)
        J = view_at(addr[i, JAC], 6 * nv)
        dJ = view_at(addr[i, DJAC], 6 * nv)
        dAdq = view_at(addr[i, DADQ], 6 * nv)
        dAdv = view_at(addr[i, DADV], 6 * nv)
        oM = view_at(addr[i, OMI], 12 * nJ)
        Fi = F[i]
        Hqi = Hq[i]
        Hvi = Hv[i]
        # (29): beta_i = L_u^T + S̄ nu_i = W_u u_i - c_u + S̄ nu_i
        for k in range(nv):
            beta[k] = wts[3, k] * tau[k] - offs[i, 3, k]
        for e in range(npas):
            beta[passive[e]] += Us[i, on + e]
        # (28) without gamma and Psi_a^T eta: L_a^T + M_i beta_i (M symmetric: a sum of its rows)
        for k in range(nv):
            Fi[k] = wts[2, k] * A[i, k] - offs[i, 2, k]
        for r in range(nv):
            br = beta[r]
            for k in range(nv):
                Fi[k] += br * M[r * nv + k]
        # beta^T ID_q, beta^T ID_v (Pinocchio's part) at stages 1..N-1
        if i > 0:
            if dq_rows:
                for r in range(nv):
                    br = beta[r]
                    for k in range(nv):
                        Hqi[k] += br * dq[r * nv + k]
                        Hvi[k] += br * dv[r * nv + k]
            else:
                for k in range(nv):
                    sq = 0.0
                    sv = 0.0
                    for r in range(nv):
                        sq += dq[k * nv + r] * beta[r]
                        sv += dv[k * nv + r] * beta[r]
                    Hqi[k] = sq
                    Hvi[k] = sv
        # (21): S̄^T u_i; (30): L_f^T (+ ID_f^T beta below)
        for e in range(npas):
            Fi[on + e] = tau[passive[e]]
        for r in range(nf):
            Fi[of + r] = wts[4, r] * Us[i, of + r] - offs[i, 4, r]
        # forward over the joints (parents first): ov, oa, J beta of every joint above a contact
        for j in range(1, nJ):
            if active[j] == 0:
                continue
            pj = parent[j]
            for r in range(6):
                OV[j, r] = OV[pj, r]
                OA[j, r] = OA[pj, r]
                JX[j, r] = JX[pj, r]
            for k in range(first[j], first[j] + ndof[j]):
                vk, ak, bk = V[i, k], A[i, k], beta[k]
                b6 = 6 * k
                for r in range(6):
                    jr = J[b6 + r]
                    OV[j, r] += jr * vk
                    OA[j, r] += jr * ak + dJ[b6 + r] * vk
                    JX[j, r] += jr * bk
            for s5 in range(5):
                for r in range(6):
                    CO[j, s5, r] = 0.0
        for c in range(nc):
            j = cj[c]
            o = 12 * j
            for r in range(3):
                for col in range(3):
                    Rj[r, col] = oM[o + r + 3 * col]
            for r in range(3):
                p[r] = Rj[r, 0] * cf[c, 0] + Rj[r, 1] * cf[c, 1] + Rj[r, 2] * cf[c, 2] + oM[o + 9 + r]
            # the body's world spatial velocity ov = J v, acceleration oa = J a + dJ v, and J beta
            for r in range(6):
                ov[r] = OV[j, r]
                oa[r] = OA[j, r]
                Jx[r] = JX[j, r]
            p0, p1, p2 = p[0], p[1], p[2]
            w0, w1, w2 = ov[3], ov[4], ov[5]
            aw0, aw1, aw2 = oa[3], oa[4], oa[5]
            # v_p = u + w x p; a_p = au + aw x p + w x v_p; J_p beta = (J beta)_lin - p x (J beta)_ang
            c0, c1, c2 = cross3(w0, w1, w2, p0, p1, p2)
            vp0, vp1, vp2 = ov[0] + c0, ov[1] + c1, ov[2] + c2
            c0, c1, c2 = cross3(aw0, aw1, aw2, p0, p1, p2)
            d0, d1, d2 = cross3(w0, w1, w2, vp0, vp1, vp2)
            ap0, ap1, ap2 = oa[0] + c0 + d0, oa[1] + c1 + d1, oa[2] + c2 + d2
            c0, c1, c2 = cross3(p0, p1, p2, Jx[3], Jx[4], Jx[5])
            jb0, jb1, jb2 = Jx[0] - c0, Jx[1] - c1, Jx[2] - c2
            lo = ci[c, 0]
            e0, e1, e2 = Us[i, oe + lo], Us[i, oe + lo + 1], Us[i, oe + lo + 2]
            fl0, fl1, fl2 = Us[i, of + lo], Us[i, of + lo + 1], Us[i, of + lo + 2]
            # (20): Psi = a_p + k_v v_p + k_q (p - p_ref); (30): ID_f^T beta = -J_p beta
            Fi[oe + lo] = ap0 + k_v * vp0 + k_q * (p0 - p_ref[c, 0])
            Fi[oe + lo + 1] = ap1 + k_v * vp1 + k_q * (p1 - p_ref[c, 1])
            Fi[oe + lo + 2] = ap2 + k_v * vp2 + k_q * (p2 - p_ref[c, 2])
            Fi[of + lo] -= jb0
            Fi[of + lo + 1] -= jb1
            Fi[of + lo + 2] -= jb2
            # coefficients of eta^T Psi's derivatives (and of the world-aligned force term of beta^T ID_q)
            # on the slots (d ov/dq, d oa/dq, d oa/dv, J), with L(y) = (y, p x y):
            # cAQ = L(el), cVQ = L(el x w + k_v el) + (0, v_p x el),
            # cJJ = L(el x aw + (el x w) x w + k_v el x w + k_q el) + (0, f x J_p beta)
            z0, z1, z2 = cross3(e0, e1, e2, w0, w1, w2)
            y10, y11, y12 = z0 + k_v * e0, z1 + k_v * e1, z2 + k_v * e2
            a0, a1, a2 = cross3(e0, e1, e2, aw0, aw1, aw2)
            b0, b1, b2 = cross3(z0, z1, z2, w0, w1, w2)
            y20 = a0 + b0 + k_v * z0 + k_q * e0
            y21 = a1 + b1 + k_v * z1 + k_q * e1
            y22 = a2 + b2 + k_v * z2 + k_q * e2
            cAQ[0], cAQ[1], cAQ[2] = e0, e1, e2
            cAQ[3], cAQ[4], cAQ[5] = cross3(p0, p1, p2, e0, e1, e2)
            vx0, vx1, vx2 = cross3(vp0, vp1, vp2, e0, e1, e2)
            c0, c1, c2 = cross3(p0, p1, p2, y10, y11, y12)
            cVQ[0], cVQ[1], cVQ[2] = y10, y11, y12
            cVQ[3], cVQ[4], cVQ[5] = c0 + vx0, c1 + vx1, c2 + vx2
            c0, c1, c2 = cross3(p0, p1, p2, y20, y21, y22)
            d0, d1, d2 = cross3(fl0, fl1, fl2, jb0, jb1, jb2)
            cJJ[0], cJJ[1], cJJ[2] = y20, y21, y22
            cJJ[3], cJJ[4], cJJ[5] = c0 + d0, c1 + d1, c2 + d2
            s_idx = ci[c, 2]
            if s_idx >= 0:
                # surface: the rotation rows psi_R = vee(E - E^T) / 2, E = R R_ref^T, D = (tr(E) I - E) / 2
                ao = ci[c, 1]
                r0, r1, r2 = Us[i, oe + ao], Us[i, oe + ao + 1], Us[i, oe + ao + 2]
                t0, t1, t2 = Us[i, of + ao], Us[i, of + ao + 1], Us[i, of + ao + 2]
                E = np.zeros((3, 3))
                for r in range(3):
                    for col in range(3):
                        s = 0.0
                        for k in range(3):
                            # R = R_j R_local, E = R R_ref^T
                            Rrk = Rj[r, 0] * cf[c, 3 + k] + Rj[r, 1] * cf[c, 6 + k] + Rj[r, 2] * cf[c, 9 + k]
                            s += Rrk * R_ref[s_idx, col, k]
                        E[r, col] = s
                tr = E[0, 0] + E[1, 1] + E[2, 2]
                # D^T er
                de0 = 0.5 * (tr * r0 - (E[0, 0] * r0 + E[1, 0] * r1 + E[2, 0] * r2))
                de1 = 0.5 * (tr * r1 - (E[0, 1] * r0 + E[1, 1] * r1 + E[2, 1] * r2))
                de2 = 0.5 * (tr * r2 - (E[0, 2] * r0 + E[1, 2] * r1 + E[2, 2] * r2))
                d0, d1, d2 = cross3(t0, t1, t2, Jx[3], Jx[4], Jx[5])
                cAQ[3] += r0
                cAQ[4] += r1
                cAQ[5] += r2
                cVQ[3] += k_v * r0
                cVQ[4] += k_v * r1
                cVQ[5] += k_v * r2
                cJJ[3] += k_q * de0 + d0
                cJJ[4] += k_q * de1 + d1
                cJJ[5] += k_q * de2 + d2
                Fi[of + ao] -= Jx[3]
                Fi[of + ao + 1] -= Jx[4]
                Fi[of + ao + 2] -= Jx[5]
                Fi[oe + ao] = aw0 + k_v * w0 + k_q * 0.5 * (E[2, 1] - E[1, 2])
                Fi[oe + ao + 1] = aw1 + k_v * w1 + k_q * 0.5 * (E[0, 2] - E[2, 0])
                Fi[oe + ao + 2] = aw2 + k_v * w2 + k_q * 0.5 * (E[1, 0] - E[0, 1])
            # the products with the slots (ContactDynamicsStack.products, every non-root joint with one dof):
            # q: cVQ.(dAdv - dJ) + cAQ.dAdq + K30.J + K50.dJ (off the root columns),
            #    K30 = cJJ - cVQ^T X(ov) - cAQ^T X(oa), K50 = -cAQ^T X(ov);
            # v: cAQ.dAdv + K31.J, K31 = cVQ - cAQ^T X(ov); a: cAQ.J
            _yx(cVQ, ov, K30)
            _yx(cAQ, oa, t6)
            _yx(cAQ, ov, K50)
            for r in range(6):
                K30[r] = cJJ[r] - K30[r] - t6[r]
                K50[r] = -K50[r]
                K31[r] = cVQ[r] + K50[r]
                CO[j, 0, r] += cAQ[r]
                CO[j, 1, r] += cVQ[r]
                CO[j, 2, r] += K30[r]
                CO[j, 3, r] += K50[r]
                CO[j, 4, r] += K31[r]
        # backward over the joints (children first): the products of the summed coefficients with the
        # columns of each joint's dofs (a column k serves every contact below its joint), then up to the parent
        for j in range(nJ - 1, 0, -1):
            if active[j] == 0:
                continue
            nr = parent[j] > 0  # the dJ term of d oa/dq is off the root's columns
            for k in range(first[j], first[j] + ndof[j]):
                b6 = 6 * k
                pa = 0.0
                pq = 0.0
                pd = 0.0
                pv = 0.0
                for r in range(6):
                    jr = J[b6 + r]
                    djr = dJ[b6 + r]
                    avr = dAdv[b6 + r]
                    pa += CO[j, 0, r] * jr
                    pq += CO[j, 1, r] * (avr - djr) + CO[j, 0, r] * dAdq[b6 + r] + CO[j, 2, r] * jr
                    pd += CO[j, 3, r] * djr
                    pv += CO[j, 0, r] * avr + CO[j, 4, r] * jr
                Fi[k] += pa
                if i > 0:
                    Hqi[k] += pq + pd if nr else pq
                    Hvi[k] += pv
            pj = parent[j]
            if pj > 0:
                for s5 in range(5):
                    for r in range(6):
                        CO[pj, s5, r] += CO[j, s5, r]
    # cost gradients on q (through the tangent map on a free flyer) and v at stages 1..N-1, and phi_q, phi_v
    Rb = np.empty((N + 1, 3, 3))  # base rotations at q_1..q_N
    g = np.empty(nq)
    gt = np.empty(nv)
    for s in range(1, N + 1):
        if has_ff:
            _quat_rotation(Q[s], ffq + 3, Rb[s])
        row = min(s, N)  # offsets: stage rows, row N = the terminal ones
        wq = 0 if s < N else 5
        for k in range(nq):
            g[k] = wts[wq, k] * Q[s, k] - offs[row, 0, k]
        if has_ff:
            _tangent(g, Q[s], Rb[s], ffv, ffq, vec_dofs, vec_cfg, gt)
        else:
            for k in range(nv):
                gt[k] = g[k]
        if s < N:
            for k in range(nv):
                Hq[s, k] += gt[k]
                Hv[s, k] += wts[1, k] * V[s, k] - offs[s, 1, k]
    phi_q = gt  # the terminal gradient, last of the loop
    # (24)-(25): lam[k] = lambda_{k+1}; lambda_N = phi_q, lambda_i = lambda_{i+1} + dtau H_q,i on the
    # vector-space dofs; the free flyer's as a reverse sum of world wrenches w_k = M_{k+1} . kappa_k
    lam = np.empty((N, nv))
    for e in range(nvec):
        k = vec_dofs[e]
        lam[N - 1, k] = phi_q[k]
        for kk in range(N - 2, -1, -1):
            lam[kk, k] = lam[kk + 1, k] + dtau * Hq[kk + 1, k]
    if has_ff:
        S = np.zeros(6)
        kap = np.empty(6)
        sol = np.empty(6)
        for kk in range(N - 1, -1, -1):
            R = Rb[kk + 1]
            x0, x1, x2 = Q[kk + 1, ffq], Q[kk + 1, ffq + 1], Q[kk + 1, ffq + 2]
            if kk == N - 1:
                for r in range(6):
                    t6[r] = phi_q[ffv + r]
            else:
                for r in range(6):
                    t6[r] = dtau * Hq[kk + 1, ffv + r]
            l0 = R[0, 0] * t6[0] + R[0, 1] * t6[1] + R[0, 2] * t6[2]
            l1 = R[1, 0] * t6[0] + R[1, 1] * t6[1] + R[1, 2] * t6[2]
            l2 = R[2, 0] * t6[0] + R[2, 1] * t6[1] + R[2, 2] * t6[2]
            m0 = R[0, 0] * t6[3] + R[0, 1] * t6[4] + R[0, 2] * t6[5]
            m1 = R[1, 0] * t6[3] + R[1, 1] * t6[4] + R[1, 2] * t6[5]
            m2 = R[2, 0] * t6[3] + R[2, 1] * t6[4] + R[2, 2] * t6[5]
            c0, c1, c2 = cross3(x0, x1, x2, l0, l1, l2)
            S[0] += l0
            S[1] += l1
            S[2] += l2
            S[3] += m0 + c0
            S[4] += m1 + c1
            S[5] += m2 + c2
            c0, c1, c2 = cross3(x0, x1, x2, S[0], S[1], S[2])
            n0, n1, n2 = S[3] - c0, S[4] - c1, S[5] - c2
            for r in range(3):  # kappa_k = M_{k+1}^-1 . w_k
                kap[r] = R[0, r] * S[0] + R[1, r] * S[1] + R[2, r] * S[2]
                kap[3 + r] = R[0, r] * n0 + R[1, r] * n1 + R[2, r] * n2
            _solve_transposed(JP[kk], ffv, kap, sol)  # lambda = Jp^-T kappa
            for r in range(6):
                lam[kk, ffv + r] = sol[r]
    # (26)-(27): gamma_N = phi_v, gamma_i = gamma_{i+1} + dtau (lambda_{i+1} + H_v,i); (28): F_a += gamma_{i+1}
    gam = np.empty(nv)
    for k in range(nv):
        gam[k] = wts[6, k] * V[N, k] - offs[N, 1, k]
    for kk in range(N - 1, -1, -1):
        Fi = F[kk]
        for k in range(nv):
            Fi[k] += gam[k]
        if kk > 0:
            for k in range(nv):
                gam[k] += dtau * (Hv[kk, k] + lam[kk, k])


# ---------------------------------------------------------------------------------------- driver
class ContactResidualKernels:
    """The residual of an :class:`.inverse_dynamics.InverseDynamicsFormulation` with contacts, compiled.

    Build with :meth:`build`, which returns None when the problem is outside this
    path (see the module docstring) or Pinocchio's storage is not laid out as the
    kernels read it. One ``Data`` and one ``fext`` per stage, kept alive here.
    """

    @classmethod
    def build(cls, formulation):
        f = formulation
        cd = getattr(f, "cdyn", None)
        why = None
        if cd is None or not f.nf:
            why = "no contacts"
        elif not cd._one_dof:
            why = "a non-root joint with several dofs"
        elif f.m:
            why = "general constraints"
        elif not f.vector_space and f._ff is None:
            why = "a Lie-group joint other than one free flyer"
        else:
            why = _cost_support(f)
        if why is not None:
            log.debug("compiled contact residual not used: %s", why)
            return None
        try:
            k = cls(f)
        except LayoutError as e:
            log.info("compiled contact residual not used: %s", e)
            return None
        return k

    def __init__(self, f):
        r = f.robot
        m = self.model = r.model
        N, nv, nq = f.N, f.nv, f.nq
        self.N, self.nv, self.nq, self.nx = N, nv, nq, f.nx
        self.vector_space = bool(f.vector_space)
        cd = f.cdyn
        nJ = m.njoints
        # one Data and fext per stage, Pinocchio's buffers addressed directly
        self.datas, self.fexts = stage_datas(m, N)
        self.addr, dq_rows = address_table(m, self.datas, self.fexts, nv)
        # buffers and their per-stage rows (the arguments of the Pinocchio calls)
        self.A = np.zeros((N, nv))
        self.V = np.zeros((N + 1, nv))
        self.Vd = np.zeros((N, nv))
        self.Qv = np.zeros((N + 1, nq))
        self.A_rows = list(self.A)
        self.V_rows = list(self.V[:N])
        self.Vd_rows = list(self.Vd)
        self.Q_rows = list(self.Qv)
        self._JP0 = np.zeros((1, 1, 1))
        # contact data
        nc = cd.nc
        self.cj = np.ascontiguousarray(cd._cj, dtype=np.int64)
        ci = np.full((nc, 3), -1, dtype=np.int64)
        ci[:, 0] = cd.lin_rows[:, 0]
        s = 0
        for c in range(nc):
            if cd.surface[c]:
                ci[c, 1] = cd.ang_rows[s, 0]
                ci[c, 2] = s
                s += 1
        self.ci = ci
        self.cf = np.ascontiguousarray(np.concatenate([cd.p_local, cd.R_local.reshape(nc, 9)], axis=1))
        active = np.zeros(nJ, dtype=np.int64)  # joints carrying a contact, and their ancestors
        for j in {int(x) for x in self.cj}:
            while j > 0:
                active[j] = 1
                j = m.parents[j]
        self.tree = np.concatenate([np.array(list(m.parents), dtype=np.int64), np.array(list(m.idx_vs), dtype=np.int64),
                                    np.array(list(m.nvs), dtype=np.int64), active])
        if any(m.parents[j] >= j for j in range(1, nJ)):
            raise LayoutError("joints not in topological order")
        self._R_ref0 = np.zeros((1, 3, 3))
        # indices and sizes
        passive = np.asarray(f.passive, dtype=np.int64)
        if f._ff is not None:
            vs, qs = f._ff
            vec, cfg = np.asarray(f._vec_dofs, dtype=np.int64), np.asarray(f._vec_cfg, dtype=np.int64)
            ffv, ffq = vs.start, qs.start
        else:
            vec, cfg = np.arange(nv, dtype=np.int64), np.arange(nv, dtype=np.int64)
            ffv = ffq = 0
        self.idx = np.concatenate([passive, vec, cfg]).astype(np.int64)
        self.meta = np.array([nv, nq, f.nf, nJ, f._on, passive.size, vec.size, int(f._ff is not None), ffv, ffq,
                              int(dq_rows)], dtype=np.int64)
        self.nmax = max(nq, nv, f.nf)
        self.wts = _weights(f, self.nmax)

    # ------------------------------------------------------------------ per time
    def offsets(self, f, srefs, trefs, c, cT):
        """(N + 1, 5, n) offsets of the gradients W x - c: rows 0..N-1 the stage's (q, v, a, u, f), row N the
        terminal (q, v). From the formulation's references at the stage times (cached per t by the caller)."""
        N = self.N
        out = np.zeros((N + 1, 5, self.nmax))
        for slot, var in enumerate(("q", "v", "a", "u", "f")):
            cv = c.get(var)
            if cv is not None:
                out[:N, slot, :cv.shape[-1]] = cv
            for j, term in f._other.get(var, ()):
                ref = srefs[j]
                out[:N, slot, :ref.shape[-1]] += term.weight.diag * ref
        for slot, var in enumerate(("q", "v")):
            cv = cT.get(var)
            if cv is not None:
                out[N, slot, :cv.shape[-1]] = cv
            for j, term in f._other_T.get(var, ()):
                ref = trefs[j]
                out[N, slot, :ref.shape[-1]] += term.weight.diag * ref
        return out

    # ------------------------------------------------------------------ evaluation
    def residual(self, Us, dtau, offs, q0, v0, p_ref, R_ref, kvq):
        """F (N * nx,) at the stage-major decision variables Us (N, nx) and the state (q0, v0)."""
        m = self.model
        A, V = self.A, self.V
        vs = self.vector_space
        _rollout(Us, v0, q0, dtau, A, V, self.Vd, self.Qv, vs)
        fk = pin.forwardKinematics
        datas = self.datas
        if vs:
            qs = self.Q_rows
            for d, q in zip(datas, qs):
                fk(m, d, q)
        else:
            integrate = pin.integrate
            q = q0
            qs = [q]
            for d, vd in zip(datas, self.Vd_rows):  # (32) and the contact bodies' placements
                fk(m, d, q)
                q = integrate(m, q, vd)
                qs.append(q)
        addr = self.addr
        joint_forces(Us, addr, m.njoints, self.cj, self.ci, self.cf, self.nv, 0, Us.shape[0])
        rnea_d = pin.computeRNEADerivatives
        if vs:
            for d, q, v, a, fx in zip(datas, qs, self.V_rows, self.A_rows, self.fexts):
                rnea_d(m, d, q, v, a, fx)
            Q, JP = self.Qv, self._JP0
        else:
            dd, arg1 = pin.dDifference, pin.ARG1
            jp = []
            for d, q, q1, v, a, fx in zip(datas, qs, qs[1:], self.V_rows, self.A_rows, self.fexts):
                rnea_d(m, d, q, v, a, fx)
                jp.append(dd(m, q, q1, arg1))  # d delta(q_{i+1}, q_i) / d q_{i+1} of (24)-(25)
            Q, JP = np.array(qs), np.array(jp)
        F = np.empty((self.N, self.nx))
        _assemble(Us, A, V, Q, JP, addr, self.meta, self.idx, self.cj, self.ci, self.cf, self.tree, p_ref,
                  self._R_ref0 if R_ref is None else R_ref, self.wts, offs, kvq, dtau, F)
        return F.reshape(-1)


def _cost_support(f):
    """None if every cost term has the form this path evaluates, else why not."""
    if f.problem.has_task_costs:
        return "task-space cost terms"
    for fused in (f._fused, f._fused_T):
        for var, term in fused.items():
            if term.w is None:
                return f"a non-diagonal weight on {var}"
    for other in (f._other, f._other_T):
        for var, terms in other.items():
            for _, term in terms:
                if var != "q" or term.mode != "coordinates" or f._ff is None:
                    return "a configuration cost on the Lie-group difference"
                if term.weight.diag is None:
                    return "a non-diagonal configuration weight"
    return None


def _weights(f, n):
    """Rows: the summed diagonal weights of q, v, a, u, f, terminal q, terminal v (zero when absent)."""
    W = np.zeros((7, n))
    for row, (fused, other, var) in enumerate([(f._fused, f._other, v) for v in ("q", "v", "a", "u", "f")]
                                              + [(f._fused_T, f._other_T, v) for v in ("q", "v")]):
        if var in fused:
            w = fused[var].w
            W[row, :w.size] += w
        for _, term in other.get(var, ()):
            W[row, :term.weight.diag.size] += term.weight.diag
    return W


