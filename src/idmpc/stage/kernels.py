"""The compiled stage functions: u = ID(q, v, a, f), Baumgarte's contact rows Psi (20) and their
Jacobians in z = (dq, dv, da, df), over a range of stages.

Two paths compute the same functions of point contacts with world-aligned forces:

* :func:`contact_linearization` / :func:`contact_values` read one stage's results in
  Pinocchio's storage (the addresses of :func:`.buffers.address_table`) right after
  ``computeRNEADerivatives`` / ``rnea`` with fext, and write u, Psi and their Jacobians
  into the (N, ...) stacks;
* :func:`contact_jacobians` takes the stacks of :class:`.contact_kinematics.ContactDynamicsStack`
  (the numpy path, any joint types).

With ``ov = (u, w)``, ``oa = (au, aw)`` the world velocity and classical acceleration
of a contact body and p its contact point:
J_p = J_lin - [p]x J_ang, dv_p/dq = Vq_lin - [p]x Vq_ang + [w]x J_p,
da_p/dq = Aq_lin - [p]x Aq_ang + [aw]x J_p - [v_p]x Vq_ang + [w]x dv_p/dq,
da_p/dv = Av_lin - [p]x Av_ang - [v_p]x J_ang + [w]x J_p, dv_p/dv = da_p/da = J_p,
and dID/dq gains -J_pᵀ [f]x J_ang (the forces are world-aligned; RNEA's derivatives
hold them fixed in the joint frames).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .buffers import DADQ, DADV, DJAC, DQ, DV, JAC, MASS, OMI, TAU, cross3, view_at

#: numba fastmath flags of the contact kernels and of the Newton step: no "nnan"/"ninf", so that a NaN
#: reaches the callers' checks
FASTMATH = {"reassoc", "contract", "nsz", "arcp"}


@njit(cache=True, fastmath=FASTMATH)
def contact_linearization(addr, dq_rows, nJ, cj, p_loc, sup, nsup, root, V, A, F, p_ref, k_v, k_q, tau,
                          Ju, Jpsi, psi, i0, i1):  # pragma: no cover - compiled
    """u, Ju = dID/d(q, v, a, f) (world-aligned forces), Baumgarte's Psi (20) and its Jacobian at stages
    i0 to i1, read in place from the stage's Pinocchio ``Data`` after ``computeRNEADerivatives`` (with fext).

    ``addr`` (N, 10): the buffers' addresses of stage i's Data (:func:`.buffers.address_table`:
    tau, dtau_dq, dtau_dv, M, J, dJ, dAdq, dAdv column-major, oMi [R col-major | t], fext).
    Contact c on joint cj[c] at p_loc[c]; sup[c, :nsup[c]] the dofs of its support; root[k] = 1 on the
    dofs of a root joint. Every non-root joint has one dof, so that Pinocchio's dAdv, dAdq give the
    world kinematic derivatives of the contact body column by column (k in its support, (u, w) = ov_c,
    (au, aw) = oa_c, m x y the motion cross product):
    d ov/dq = dAdv - dJ - ov x J, d oa/dv = dAdv - ov x J, d oa/dq = dAdq - oa x J - ov x dJ (no dJ
    term on root columns), d oa/da = J; then for the point p = R p_loc + t (J_p = J_lin - p x J_ang):
    dv_p/dq = Vq_lin - p x Vq_ang + w x J_p,
    da_p/dq = Aq_lin - p x Aq_ang + aw x J_p - v_p x Vq_ang + w x dv_p/dq,
    da_p/dv = Av_lin - p x Av_ang - v_p x J_ang + w x J_p, and dID/dq gains -J_pᵀ [f]x J_ang
    (RNEA's derivatives hold fext fixed in the joint frames). p_ref (N, nc, 3): stage i's contact targets.
    """
    nv = V.shape[1]
    nc = cj.shape[0]
    nz = Ju.shape[2]
    smax = sup.shape[1]
    Jp = np.empty((smax, 3))
    fJ = np.empty((smax, 3))
    p = np.empty(3)  # one contact's world point and its body's world spatial velocity and acceleration
    ov = np.empty(6)
    oa = np.empty(6)
    for i in range(i0, i1):
        t_ = view_at(addr[i, TAU], nv)
        dq = view_at(addr[i, DQ], nv * nv)
        dv = view_at(addr[i, DV], nv * nv)
        M = view_at(addr[i, MASS], nv * nv)
        J = view_at(addr[i, JAC], 6 * nv)
        dJ = view_at(addr[i, DJAC], 6 * nv)
        dAq = view_at(addr[i, DADQ], 6 * nv)
        dAv = view_at(addr[i, DADV], 6 * nv)
        oM = view_at(addr[i, OMI], 12 * nJ)
        Ji = Ju[i]
        for a in range(nv):
            tau[i, a] = t_[a]
            for b in range(nv):
                if dq_rows:
                    Ji[a, b] = dq[a * nv + b]
                    Ji[a, nv + b] = dv[a * nv + b]
                else:
                    Ji[a, b] = dq[b * nv + a]
                    Ji[a, nv + b] = dv[b * nv + a]
                Ji[a, 2 * nv + b] = M[a * nv + b]  # symmetric
            for b in range(3 * nv, nz):
                Ji[a, b] = 0.0
        Pi = Jpsi[i]
        for r in range(Pi.shape[0]):
            for b in range(nz):
                Pi[r, b] = 0.0
        vi, ai, fi = V[i], A[i], F[i]
        for c in range(nc):
            j = cj[c]
            o = 12 * j
            # the contact point in the world; the body's world spatial velocity and acceleration
            pl = p_loc[c]
            for r in range(3):
                p[r] = oM[o + 9 + r] + oM[o + r] * pl[0] + oM[o + 3 + r] * pl[1] + oM[o + 6 + r] * pl[2]
            for r in range(6):
                ov[r] = 0.0
                oa[r] = 0.0
            ns = nsup[c]
            for s in range(ns):
                k = sup[c, s]
                vk, ak = vi[k], ai[k]
                for r in range(6):
                    ov[r] += J[6 * k + r] * vk
                    oa[r] += J[6 * k + r] * ak + dJ[6 * k + r] * vk
            w0, w1, w2 = ov[3], ov[4], ov[5]
            e0, e1, e2 = oa[3], oa[4], oa[5]
            c0, c1, c2 = cross3(w0, w1, w2, p[0], p[1], p[2])
            vp0, vp1, vp2 = ov[0] + c0, ov[1] + c1, ov[2] + c2
            c0, c1, c2 = cross3(e0, e1, e2, p[0], p[1], p[2])
            d0, d1, d2 = cross3(w0, w1, w2, vp0, vp1, vp2)
            ap0, ap1, ap2 = oa[0] + c0 + d0, oa[1] + c1 + d1, oa[2] + c2 + d2
            row = 3 * c
            psi[i, row] = ap0 + k_v * vp0 + k_q * (p[0] - p_ref[i, c, 0])
            psi[i, row + 1] = ap1 + k_v * vp1 + k_q * (p[1] - p_ref[i, c, 1])
            psi[i, row + 2] = ap2 + k_v * vp2 + k_q * (p[2] - p_ref[i, c, 2])
            f0, f1, f2 = fi[row], fi[row + 1], fi[row + 2]
            for s in range(ns):
                k = sup[c, s]
                b = 6 * k
                jv0, jv1, jv2 = J[b], J[b + 1], J[b + 2]
                jw0, jw1, jw2 = J[b + 3], J[b + 4], J[b + 5]
                # ov x J_k and oa x J_k: (w x J_v + u x J_w, w x J_w)
                a0, a1, a2 = cross3(w0, w1, w2, jv0, jv1, jv2)
                b0, b1, b2 = cross3(ov[0], ov[1], ov[2], jw0, jw1, jw2)
                g0, g1, g2 = cross3(w0, w1, w2, jw0, jw1, jw2)
                oxv0, oxv1, oxv2, oxw0, oxw1, oxw2 = a0 + b0, a1 + b1, a2 + b2, g0, g1, g2
                a0, a1, a2 = cross3(e0, e1, e2, jv0, jv1, jv2)
                b0, b1, b2 = cross3(oa[0], oa[1], oa[2], jw0, jw1, jw2)
                g0, g1, g2 = cross3(e0, e1, e2, jw0, jw1, jw2)
                aq0 = dAq[b] - a0 - b0
                aq1 = dAq[b + 1] - a1 - b1
                aq2 = dAq[b + 2] - a2 - b2
                aq3, aq4, aq5 = dAq[b + 3] - g0, dAq[b + 4] - g1, dAq[b + 5] - g2
                if root[k] == 0:  # - ov x dJ_k
                    u0, u1, u2 = dJ[b], dJ[b + 1], dJ[b + 2]
                    y0, y1, y2 = dJ[b + 3], dJ[b + 4], dJ[b + 5]
                    a0, a1, a2 = cross3(w0, w1, w2, u0, u1, u2)
                    b0, b1, b2 = cross3(ov[0], ov[1], ov[2], y0, y1, y2)
                    g0, g1, g2 = cross3(w0, w1, w2, y0, y1, y2)
                    aq0 -= a0 + b0
                    aq1 -= a1 + b1
                    aq2 -= a2 + b2
                    aq3 -= g0
                    aq4 -= g1
                    aq5 -= g2
                av0, av1, av2 = dAv[b] - oxv0, dAv[b + 1] - oxv1, dAv[b + 2] - oxv2
                av3, av4, av5 = dAv[b + 3] - oxw0, dAv[b + 4] - oxw1, dAv[b + 5] - oxw2
                vq0, vq1, vq2 = av0 - dJ[b], av1 - dJ[b + 1], av2 - dJ[b + 2]
                vq3, vq4, vq5 = av3 - dJ[b + 3], av4 - dJ[b + 4], av5 - dJ[b + 5]
                # the point: J_p = J_lin - p x J_ang
                x0, x1, x2 = cross3(p[0], p[1], p[2], jw0, jw1, jw2)
                jp0, jp1, jp2 = jv0 - x0, jv1 - x1, jv2 - x2
                # dv_p/dq = Vq_lin - p x Vq_ang + w x J_p
                x0, x1, x2 = cross3(p[0], p[1], p[2], vq3, vq4, vq5)
                y0, y1, y2 = cross3(w0, w1, w2, jp0, jp1, jp2)
                dvq0, dvq1, dvq2 = vq0 - x0 + y0, vq1 - x1 + y1, vq2 - x2 + y2
                # da_p/dq = Aq_lin - p x Aq_ang + aw x J_p - v_p x Vq_ang + w x dv_p/dq
                x0, x1, x2 = cross3(p[0], p[1], p[2], aq3, aq4, aq5)
                y0, y1, y2 = cross3(e0, e1, e2, jp0, jp1, jp2)
                z0, z1, z2 = cross3(vp0, vp1, vp2, vq3, vq4, vq5)
                h0, h1, h2 = cross3(w0, w1, w2, dvq0, dvq1, dvq2)
                daq0, daq1, daq2 = aq0 - x0 + y0 - z0 + h0, aq1 - x1 + y1 - z1 + h1, aq2 - x2 + y2 - z2 + h2
                # da_p/dv = Av_lin - p x Av_ang - v_p x J_ang + w x J_p
                x0, x1, x2 = cross3(p[0], p[1], p[2], av3, av4, av5)
                z0, z1, z2 = cross3(vp0, vp1, vp2, jw0, jw1, jw2)
                y0, y1, y2 = cross3(w0, w1, w2, jp0, jp1, jp2)
                dav0, dav1, dav2 = av0 - x0 - z0 + y0, av1 - x1 - z1 + y1, av2 - x2 - z2 + y2
                Pi[row, k] = daq0 + k_v * dvq0 + k_q * jp0
                Pi[row + 1, k] = daq1 + k_v * dvq1 + k_q * jp1
                Pi[row + 2, k] = daq2 + k_v * dvq2 + k_q * jp2
                Pi[row, nv + k] = dav0 + k_v * jp0
                Pi[row + 1, nv + k] = dav1 + k_v * jp1
                Pi[row + 2, nv + k] = dav2 + k_v * jp2
                Pi[row, 2 * nv + k] = jp0
                Pi[row + 1, 2 * nv + k] = jp1
                Pi[row + 2, 2 * nv + k] = jp2
                Ji[k, 3 * nv + row] = -jp0
                Ji[k, 3 * nv + row + 1] = -jp1
                Ji[k, 3 * nv + row + 2] = -jp2
                Jp[s, 0], Jp[s, 1], Jp[s, 2] = jp0, jp1, jp2
                fJ[s, 0], fJ[s, 1], fJ[s, 2] = cross3(f0, f1, f2, jw0, jw1, jw2)
            for s in range(ns):  # dID/dq -= J_pᵀ [f]x J_ang on the support
                ka = sup[c, s]
                for s2 in range(ns):
                    kb = sup[c, s2]
                    Ji[ka, kb] -= Jp[s, 0] * fJ[s2, 0] + Jp[s, 1] * fJ[s2, 1] + Jp[s, 2] * fJ[s2, 2]


# ------------------------------------------------------------------ dynamics defects, norms, the shift
@njit(cache=True)
def contact_values(addr, vaddr, aaddr, nJ, cj, p_loc, grav, p_ref, k_v, k_q, tau, psi, i0,
                   i1):  # pragma: no cover - compiled
    """u (RNEA's tau, at addr[i, TAU]) and Psi (20) of point contacts at stages i0 to i1, after
    ``forwardKinematics(q)`` and ``rnea`` on the stage's Data (oMi [R col-major | t] at addr[i, OMI]; RNEA's
    local joint velocities v and accelerations a_gf = a - X g (gravity ``grav`` folded in) as contiguous
    6-vectors at vaddr[i], aaddr[i]). In the joint frame the point p_l moves at v_l + w x p_l with
    classical acceleration a_l + dw x p_l + w x (v_l + w x p_l), rotated to the world, where
    a_l = a_gf + (Rᵀ g, 0) adds g. p_ref (N, nc, 3): stage i's contact targets.
    """
    nc = cj.shape[0]
    nv = tau.shape[1]
    for i in range(i0, i1):
        t_ = view_at(addr[i, TAU], nv)
        for a in range(nv):
            tau[i, a] = t_[a]
        oM = view_at(addr[i, OMI], 12 * nJ)
        vl = view_at(vaddr[i], 6 * nJ)
        al = view_at(aaddr[i], 6 * nJ)
        for c in range(nc):
            j = cj[c]
            o, b = 12 * j, 6 * j
            pl = p_loc[c]
            w0, w1, w2 = vl[b + 3], vl[b + 4], vl[b + 5]
            x0, x1, x2 = cross3(w0, w1, w2, pl[0], pl[1], pl[2])
            vp0, vp1, vp2 = vl[b] + x0, vl[b + 1] + x1, vl[b + 2] + x2
            x0, x1, x2 = cross3(al[b + 3], al[b + 4], al[b + 5], pl[0], pl[1], pl[2])
            y0, y1, y2 = cross3(w0, w1, w2, vp0, vp1, vp2)
            ap0, ap1, ap2 = al[b] + x0 + y0, al[b + 1] + x1 + y1, al[b + 2] + x2 + y2
            row = 3 * c
            for r in range(3):  # R[r, k] = oM[o + 3 k + r]
                R0, R1, R2 = oM[o + r], oM[o + 3 + r], oM[o + 6 + r]
                pw = oM[o + 9 + r] + R0 * pl[0] + R1 * pl[1] + R2 * pl[2]
                psi[i, row + r] = (R0 * ap0 + R1 * ap1 + R2 * ap2 + grav[r]
                                   + k_v * (R0 * vp0 + R1 * vp1 + R2 * vp2) + k_q * (pw - p_ref[i, c, r]))


@njit(cache=True)
def zero_force_entries(ii, cc, c0, psi, Ju, Jpsi):  # pragma: no cover - compiled
    """For each (stage ii[t], force column cc[t]): psi[i, c] = 0, column c0 + c of Ju[i] and row c of
    Jpsi[i] zero (an inactive contact's force, which does not enter u or Psi)."""
    nv, nz = Ju.shape[1], Ju.shape[2]
    for t in range(ii.shape[0]):
        i, c = ii[t], cc[t]
        psi[i, c] = 0.0
        for r in range(nv):
            Ju[i, r, c0 + c] = 0.0
        for j in range(nz):
            Jpsi[i, c, j] = 0.0


@njit(cache=True)
def pack_torque_jacobian(dq, dv, M, Ju):  # pragma: no cover - compiled
    """Ju = [dID/dq, dID/dv, M, 0] (N, nv, nz) from the derivative stacks (no contacts)."""
    N, nv, nz = Ju.shape
    for i in range(N):
        for a in range(nv):
            for b in range(nv):
                Ju[i, a, b] = dq[i, a, b]
                Ju[i, a, nv + b] = dv[i, a, b]
                Ju[i, a, 2 * nv + b] = M[i, a, b]
            for b in range(3 * nv, nz):
                Ju[i, a, b] = 0.0


@njit(cache=True)
def pack_free_stages(dq, dv, M, tau, d, rows, Ju, u):  # pragma: no cover - compiled
    """Without contacts: Ju of :func:`pack_torque_jacobian`, u = tau - d (N, nv), and d (nv,) copied into each
    of the ``rows`` (N, nv) (d zero: u = tau, rows zero)."""
    pack_torque_jacobian(dq, dv, M, Ju)
    N, nv = u.shape
    for i in range(N):
        for a in range(nv):
            u[i, a] = tau[i, a] - d[a]
            rows[i, a] = d[a]


@njit(cache=True)
def _cross_rows(x, M, out, sign):  # pragma: no cover - compiled
    """out += sign [x]x M for a 3-vector x and a (3, n) M."""
    n = M.shape[1]
    for k in range(n):
        m0, m1, m2 = M[0, k], M[1, k], M[2, k]
        out[0, k] += sign * (x[1] * m2 - x[2] * m1)
        out[1, k] += sign * (x[2] * m0 - x[0] * m2)
        out[2, k] += sign * (x[0] * m1 - x[1] * m0)


@njit(cache=True)
def contact_jacobians(mats, p, w, aw, vp, ap, F, p_ref, k_v, k_q, dq, dv, M, off, sidx, psi_R, D, Ju, Jpsi,
                      psi):  # pragma: no cover
    """Ju = dID/d(q, v, a, f) with world-aligned forces and Baumgarte's Psi (20) with its Jacobian.

    ``mats`` (N, nc, 4, 6, nv): the world kinematic derivatives of the contact bodies
    (d ov/dq, d oa/dq, d oa/dv, J; :mod:`.contact_kinematics`). For a point p with
    ``ov = (u, w)``, ``oa = (au, aw)``: J_p = J_lin - [p]x J_ang,
    dv_p/dq = Vq_lin - [p]x Vq_ang + [w]x J_p,
    da_p/dq = Aq_lin - [p]x Aq_ang + [aw]x J_p - [v_p]x Vq_ang + [w]x dv_p/dq,
    da_p/dv = Av_lin - [p]x Av_ang - [v_p]x J_ang + [w]x J_p; dID/dq gains -sum_c J_pᵀ [f_c]x J_ang
    (RNEA's derivatives hold fext fixed in the joint frames). p_ref (N, nc, 3): stage i's contact targets.

    Contact c's rows in f and Psi start at ``off[c]``: 3 linear rows, and for a surface contact
    (``sidx[c]`` >= 0, its index in ``psi_R`` (N, ns, 3) and ``D`` (N, ns, 3, 3) of
    :meth:`.contact_kinematics.ContactDynamicsStack.rotation_error`) 3 rotation rows
    Psi_R = aw + k_v w + k_q psi_R with the Jacobian [Aq_ang + k_v Vq_ang + k_q D J_ang,
    Av_ang + k_v J_ang, J_ang]; its moment t adds -J_angᵀ to Ju's f columns and -J_angᵀ [t]x J_ang to
    dID/dq.
    """
    N, nc = mats.shape[0], mats.shape[1]
    nv = mats.shape[4]
    Jp = np.empty((3, nv))
    dvq = np.empty((3, nv))
    daq = np.empty((3, nv))
    dav = np.empty((3, nv))
    fJ = np.empty((3, nv))
    pack_torque_jacobian(dq, dv, M, Ju)  # the f columns are all written below
    for i in range(N):
        for c in range(nc):
            J = mats[i, c, 3]
            Vq = mats[i, c, 0]
            Aq = mats[i, c, 1]
            Av = mats[i, c, 2]
            Jang = J[3:]
            for r in range(3):
                for k in range(nv):
                    Jp[r, k] = J[r, k]
                    dvq[r, k] = Vq[r, k]
                    daq[r, k] = Aq[r, k]
                    dav[r, k] = Av[r, k]
                    fJ[r, k] = 0.0
            pc, wc, awc, vpc = p[i, c], w[i, c], aw[i, c], vp[i, c]
            _cross_rows(pc, Jang, Jp, -1.0)
            _cross_rows(pc, Vq[3:], dvq, -1.0)
            _cross_rows(wc, Jp, dvq, 1.0)
            _cross_rows(pc, Aq[3:], daq, -1.0)
            _cross_rows(awc, Jp, daq, 1.0)
            _cross_rows(vpc, Vq[3:], daq, -1.0)
            _cross_rows(wc, dvq, daq, 1.0)
            _cross_rows(pc, Av[3:], dav, -1.0)
            _cross_rows(vpc, Jang, dav, -1.0)
            _cross_rows(wc, Jp, dav, 1.0)
            o = off[c]
            fc = F[i, o:o + 3]
            _cross_rows(fc, Jang, fJ, 1.0)
            for r in range(3):
                row = o + r
                psi[i, row] = ap[i, c, r] + k_v * vpc[r] + k_q * (pc[r] - p_ref[i, c, r])
                for k in range(nv):
                    Jpsi[i, row, k] = daq[r, k] + k_v * dvq[r, k] + k_q * Jp[r, k]
                    Jpsi[i, row, nv + k] = dav[r, k] + k_v * Jp[r, k]
                    Jpsi[i, row, 2 * nv + k] = Jp[r, k]
                    Ju[i, k, 3 * nv + row] = -Jp[r, k]
            for a in range(nv):  # -J_pᵀ [f]x J_ang
                for b in range(nv):
                    Ju[i, a, b] -= Jp[0, a] * fJ[0, b] + Jp[1, a] * fJ[1, b] + Jp[2, a] * fJ[2, b]
            s = sidx[c]
            if s < 0:
                continue
            for r in range(3):  # the rotation rows and the moment's columns
                row = o + 3 + r
                psi[i, row] = awc[r] + k_v * wc[r] + k_q * psi_R[i, s, r]
                for k in range(nv):
                    DJ = D[i, s, r, 0] * Jang[0, k] + D[i, s, r, 1] * Jang[1, k] + D[i, s, r, 2] * Jang[2, k]
                    Jpsi[i, row, k] = Aq[3 + r, k] + k_v * Vq[3 + r, k] + k_q * DJ
                    Jpsi[i, row, nv + k] = Av[3 + r, k] + k_v * Jang[r, k]
                    Jpsi[i, row, 2 * nv + k] = Jang[r, k]
                    Ju[i, k, 3 * nv + row] = -Jang[r, k]
                    fJ[r, k] = 0.0
            _cross_rows(F[i, o + 3:o + 6], Jang, fJ, 1.0)
            for a in range(nv):  # -J_angᵀ [t]x J_ang
                for b in range(nv):
                    Ju[i, a, b] -= Jang[0, a] * fJ[0, b] + Jang[1, a] * fJ[1, b] + Jang[2, a] * fJ[2, b]
