"""Compiled assembly of the Gauss-Newton linearisation and of the line search's merit terms.

What :meth:`idmpc.solver.newton.NewtonRiccati.linearize` and its line search did
with some 60-100 whole-horizon numpy calls per iteration (a numpy call costs
~1-2 us whatever its size: on the 4-link arm that was most of the update), in a
few compiled calls. The Euclidean cost terms enter fused per variable
(:class:`~idmpc.problem.costs.FusedQuadratic`): on variable y of stage i the
cost is 0.5 yᵀ W y - yᵀ c_i + const, its gradient W y - c_i, and the change
between two points y0, y1 is exactly (y1 - y0)ᵀ (W (y0 + y1)/2 - c_i).

Variables, in this order (``VARS``): q (only when the configuration space is a
vector space: on a Lie group its terms are handled apart), v, a, u, f. The
per-variable data come stacked and zero-padded to n = max(nv, nf): weights
(5, n, n), their diagonals (5, n), flags (5, 2) = (present, diagonal), offsets
(K, 5, n) (few arguments: a numba call unboxes each one).
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit

from ..formulation._id_kernels import _f64_ptr

#: numba fastmath flags of the contact kernel and of the step (_newton_kernel): no "nnan"/"ninf", a NaN must
#: reach the caller's checks
_FM = {"reassoc", "contract", "nsz", "arcp"}

#: the fused variables' order in the kernels' tuples
VARS = ("q", "v", "a", "u", "f")


@njit(cache=True, inline="always")
def _weighted(W, w, k, diag, x, i, c0, n, out):  # pragma: no cover - compiled
    """out[:n] = W[k] x with x = row i of a stack from column c0 (W[k] diagonal: w[k] * x)."""
    if diag:
        for r in range(n):
            out[r] = w[k, r] * x[i, c0 + r]
    else:
        for r in range(n):
            acc = 0.0
            for l in range(n):
                acc += W[k, r, l] * x[i, c0 + l]
            out[r] = acc


@njit(cache=True, inline="always")
def _grad_row(x, i, c0, n, W, w, k, diag, offs, gk):  # pragma: no cover - compiled
    """gk[:n] = W[k] y - c_i for y = x[i, c0:c0 + n]; returns 0.5 yᵀ W y - yᵀ c_i."""
    _weighted(W, w, k, diag, x, i, c0, n, gk)
    val = 0.0
    for r in range(n):
        c = offs[i, k, r]
        val += x[i, c0 + r] * (0.5 * gk[r] - c)
        gk[r] -= c
    return val


@njit(cache=True, inline="always")
def _change_row(x0, x1, i, c0, n, W, w, k, diag, offs, mid, gm):  # pragma: no cover - compiled
    """(y1 - y0)ᵀ (W (y0 + y1)/2 - c_i) for y = x[i, c0:c0 + n]."""
    for r in range(n):
        mid[0, r] = 0.5 * (x0[i, c0 + r] + x1[i, c0 + r])
    _weighted(W, w, k, diag, mid, 0, 0, n, gm)
    out = 0.0
    for r in range(n):
        out += (x1[i, c0 + r] - x0[i, c0 + r]) * (gm[r] - offs[i, k, r])
    return out


@njit(cache=True)
def fused_gradient(X, A, U, F, Ju, W, w, flags, offs, nq, nv, g):  # pragma: no cover - compiled
    """g (K, nz) = the fused terms' gradients in z = (dq, dv, da, df) (u through Ju: Juᵀ (W u - c));
    returns sum_i sum_k (0.5 yᵀ W y - yᵀ c_i) (the constants of the terms excluded).

    K = g.shape[0] stages; X (>= K, nq + nv) (rows of the states), A, U (K, nv), F (K, nf);
    per variable k of VARS: W[k] (n, n) padded, w[k] its diagonal, flags[k] = (present, diagonal),
    offs[i, k] the offset c_i. Ju (K, nv, nz) is read only when u is present. (Written out per
    variable: a numba function returning or slicing arrays costs reference counting, ~10x the
    arithmetic at these sizes.)
    """
    K, nz = g.shape
    nf = F.shape[1]
    val = 0.0
    gk = np.empty(W.shape[1])
    for i in range(K):
        for j in range(nz):
            g[i, j] = 0.0
        if flags[0, 0]:
            val += _grad_row(X, i, 0, nq, W, w, 0, flags[0, 1] != 0, offs, gk)
            for r in range(nq):
                g[i, r] += gk[r]
        if flags[1, 0]:
            val += _grad_row(X, i, nq, nv, W, w, 1, flags[1, 1] != 0, offs, gk)
            for r in range(nv):
                g[i, nv + r] += gk[r]
        if flags[2, 0]:
            val += _grad_row(A, i, 0, nv, W, w, 2, flags[2, 1] != 0, offs, gk)
            for r in range(nv):
                g[i, 2 * nv + r] += gk[r]
        if flags[3, 0]:  # u: Juᵀ gk
            val += _grad_row(U, i, 0, nv, W, w, 3, flags[3, 1] != 0, offs, gk)
            for r in range(nv):
                gr = gk[r]
                if gr != 0.0:
                    for j in range(nz):
                        g[i, j] += Ju[i, r, j] * gr
        if flags[4, 0]:
            val += _grad_row(F, i, 0, nf, W, w, 4, flags[4, 1] != 0, offs, gk)
            for r in range(nf):
                g[i, 3 * nv + r] += gk[r]
    return val


@njit(cache=True)
def reference_offsets(r, W, w, diag, offs, slot):  # pragma: no cover - compiled
    """A time-varying fused term's part of the offsets: offs[:, slot, :n] += W r_i (c_i = sum_j W_j r_j(t_i));
    returns its constant sum_i 0.5 r_iᵀ W r_i (``w``: W's diagonal, used when ``diag``)."""
    K, n = r.shape
    out = 0.0
    for i in range(K):
        for a in range(n):
            if diag:
                wr = w[a] * r[i, a]
            else:
                wr = 0.0
                for b in range(n):
                    wr += W[a, b] * r[i, b]
            offs[i, slot, a] += wr
            out += 0.5 * r[i, a] * wr
    return out


@njit(cache=True)
def fused_change(X0, A0, U0, F0, X1, A1, U1, F1, W, w, flags, offs, nq):  # pragma: no cover - compiled
    """sum_i sum_k (y1 - y0)ᵀ (W (y0 + y1)/2 - c_i): the fused terms' exact change between two points
    (K = A0.shape[0] stages; X0, X1 may have more rows; the tables as :func:`fused_gradient`'s)."""
    K, nv = A0.shape
    nf = F0.shape[1]
    out = 0.0
    mid = np.empty((1, W.shape[1]))
    gm = np.empty(W.shape[1])
    for i in range(K):
        if flags[0, 0]:
            out += _change_row(X0, X1, i, 0, nq, W, w, 0, flags[0, 1] != 0, offs, mid, gm)
        if flags[1, 0]:
            out += _change_row(X0, X1, i, nq, nv, W, w, 1, flags[1, 1] != 0, offs, mid, gm)
        if flags[2, 0]:
            out += _change_row(A0, A1, i, 0, nv, W, w, 2, flags[2, 1] != 0, offs, mid, gm)
        if flags[3, 0]:
            out += _change_row(U0, U1, i, 0, nv, W, w, 3, flags[3, 1] != 0, offs, mid, gm)
        if flags[4, 0]:
            out += _change_row(F0, F1, i, 0, nf, W, w, 4, flags[4, 1] != 0, offs, mid, gm)
    return out


@njit(cache=True)
def stage_constraints(u, psi, passive, c):  # pragma: no cover - compiled
    """c_i = [S̄ᵀ u_i; Psi_i] (their Jacobians are Ju's passive rows and Jpsi, read in place by the step)."""
    N = u.shape[0]
    npas = passive.shape[0]
    nf = psi.shape[1]
    for i in range(N):
        for r in range(npas):
            c[i, r] = u[i, passive[r]]
        for r in range(nf):
            c[i, npas + r] = psi[i, r]


@njit(cache=True)
def lie_dynamics_rows(Jd, J0, J1, dt, Aq, i):  # pragma: no cover - compiled
    """Aq[i] = [Jd J0, dt Jd J1]: the q rows of the Jacobian of (31)-(32) in x_i on a Lie group (its v rows
    are [0, I]; J0, J1 of Pinocchio's dIntegrate, Jd of its dDifference), one stage per call (the loop
    over the stages makes the Pinocchio calls; stacking their results would cost more than these calls)."""
    nv = J0.shape[0]
    A = Aq[i]
    for r in range(nv):
        for j in range(2 * nv):
            A[r, j] = 0.0
        for k in range(nv):
            dk = Jd[r, k]
            if dk != 0.0:
                ek = dt * dk
                for j in range(nv):
                    A[r, j] += dk * J0[k, j]
                    A[r, nv + j] += ek * J1[k, j]


@njit(cache=True)
def penalty(r0, d0, rd, d, rc, u, passive, psi):  # pragma: no cover - compiled
    """sum_j rho_j |h_j| over the rows: the initial state, the defects and [S̄ᵀ u_i, Psi_i]."""
    out = 0.0
    for r in range(d0.shape[0]):
        out += r0[r] * abs(d0[r])
    N = d.shape[0]
    npas = passive.shape[0]
    for i in range(N):
        for r in range(d.shape[1]):
            out += rd[i, r] * abs(d[i, r])
        for r in range(npas):
            out += rc[i, r] * abs(u[i, passive[r]])
        for r in range(psi.shape[1]):
            out += rc[i, npas + r] * abs(psi[i, r])
    return out


@njit(cache=True)
def directional(g, dX, dW, gT, dt):  # pragma: no cover - compiled
    """dtau sum_i g_iᵀ (dx_i, dw_i) + gTᵀ dx_N: the cost's derivative along the step."""
    N, nx = dX.shape[0] - 1, dX.shape[1]
    nw = dW.shape[1]
    out = 0.0
    for i in range(N):
        for j in range(nx):
            out += g[i, j] * dX[i, j]
        for j in range(nw):
            out += g[i, nx + j] * dW[i, j]
    out *= dt
    for j in range(nx):
        out += gT[j] * dX[N, j]
    return out


@njit(cache=True)
def update_penalties(lam, nu, r0, rd, rc, fac, lo, first):  # pragma: no cover - compiled
    """rho_j = max(rho_j, fac |y_j| + lo) in place (= fac |y_j| + lo when first), y = (lam_0, lam_1.., nu).

    Returns (whether some rho_j grew (True when first), the largest rho_j).
    """
    grew = first
    top = 0.0
    nx = lam.shape[1]
    for r in range(nx):
        v = fac * abs(lam[0, r]) + lo
        if first or v > r0[r]:
            r0[r] = v
            grew = True
        top = max(top, r0[r])
    for i in range(rd.shape[0]):
        for r in range(nx):
            v = fac * abs(lam[i + 1, r]) + lo
            if first or v > rd[i, r]:
                rd[i, r] = v
                grew = True
            top = max(top, rd[i, r])
        for r in range(rc.shape[1]):
            v = fac * abs(nu[i, r]) + lo
            if first or v > rc[i, r]:
                rc[i, r] = v
                grew = True
            top = max(top, rc[i, r])
    return grew, top


# ------------------------------------------------------------------ point contacts, read in Pinocchio's storage
@njit(cache=True, inline="always")
def _x3(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True, fastmath=_FM)
def contact_linearization(addr, dq_rows, nJ, cj, p_loc, sup, nsup, root, V, A, F, p_ref, k_v, k_q, tau,
                          Ju, Jpsi, psi, i0, i1):  # pragma: no cover - compiled
    """u, Ju = dID/d(q, v, a, f) (world-aligned forces), Baumgarte's Psi (20) and its Jacobian at stages
    i0 to i1, read in place from the stage's Pinocchio ``Data`` after ``computeRNEADerivatives`` (with fext).

    ``addr`` (N, 10): the buffers' addresses of stage i's Data (:func:`idmpc.formulation._id_kernels._address_table`:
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
    (RNEA's derivatives hold fext fixed in the joint frames).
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
        t_ = numba.carray(_f64_ptr(addr[i, 0]), (nv,))
        dq = numba.carray(_f64_ptr(addr[i, 1]), (nv * nv,))
        dv = numba.carray(_f64_ptr(addr[i, 2]), (nv * nv,))
        M = numba.carray(_f64_ptr(addr[i, 3]), (nv * nv,))
        J = numba.carray(_f64_ptr(addr[i, 4]), (6 * nv,))
        dJ = numba.carray(_f64_ptr(addr[i, 5]), (6 * nv,))
        dAq = numba.carray(_f64_ptr(addr[i, 6]), (6 * nv,))
        dAv = numba.carray(_f64_ptr(addr[i, 7]), (6 * nv,))
        oM = numba.carray(_f64_ptr(addr[i, 8]), (12 * nJ,))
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
            c0, c1, c2 = _x3(w0, w1, w2, p[0], p[1], p[2])
            vp0, vp1, vp2 = ov[0] + c0, ov[1] + c1, ov[2] + c2
            c0, c1, c2 = _x3(e0, e1, e2, p[0], p[1], p[2])
            d0, d1, d2 = _x3(w0, w1, w2, vp0, vp1, vp2)
            ap0, ap1, ap2 = oa[0] + c0 + d0, oa[1] + c1 + d1, oa[2] + c2 + d2
            row = 3 * c
            psi[i, row] = ap0 + k_v * vp0 + k_q * (p[0] - p_ref[c, 0])
            psi[i, row + 1] = ap1 + k_v * vp1 + k_q * (p[1] - p_ref[c, 1])
            psi[i, row + 2] = ap2 + k_v * vp2 + k_q * (p[2] - p_ref[c, 2])
            f0, f1, f2 = fi[row], fi[row + 1], fi[row + 2]
            for s in range(ns):
                k = sup[c, s]
                b = 6 * k
                jv0, jv1, jv2 = J[b], J[b + 1], J[b + 2]
                jw0, jw1, jw2 = J[b + 3], J[b + 4], J[b + 5]
                # ov x J_k and oa x J_k: (w x J_v + u x J_w, w x J_w)
                a0, a1, a2 = _x3(w0, w1, w2, jv0, jv1, jv2)
                b0, b1, b2 = _x3(ov[0], ov[1], ov[2], jw0, jw1, jw2)
                g0, g1, g2 = _x3(w0, w1, w2, jw0, jw1, jw2)
                oxv0, oxv1, oxv2, oxw0, oxw1, oxw2 = a0 + b0, a1 + b1, a2 + b2, g0, g1, g2
                a0, a1, a2 = _x3(e0, e1, e2, jv0, jv1, jv2)
                b0, b1, b2 = _x3(oa[0], oa[1], oa[2], jw0, jw1, jw2)
                g0, g1, g2 = _x3(e0, e1, e2, jw0, jw1, jw2)
                aq0 = dAq[b] - a0 - b0
                aq1 = dAq[b + 1] - a1 - b1
                aq2 = dAq[b + 2] - a2 - b2
                aq3, aq4, aq5 = dAq[b + 3] - g0, dAq[b + 4] - g1, dAq[b + 5] - g2
                if root[k] == 0:  # - ov x dJ_k
                    u0, u1, u2 = dJ[b], dJ[b + 1], dJ[b + 2]
                    y0, y1, y2 = dJ[b + 3], dJ[b + 4], dJ[b + 5]
                    a0, a1, a2 = _x3(w0, w1, w2, u0, u1, u2)
                    b0, b1, b2 = _x3(ov[0], ov[1], ov[2], y0, y1, y2)
                    g0, g1, g2 = _x3(w0, w1, w2, y0, y1, y2)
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
                x0, x1, x2 = _x3(p[0], p[1], p[2], jw0, jw1, jw2)
                jp0, jp1, jp2 = jv0 - x0, jv1 - x1, jv2 - x2
                # dv_p/dq = Vq_lin - p x Vq_ang + w x J_p
                x0, x1, x2 = _x3(p[0], p[1], p[2], vq3, vq4, vq5)
                y0, y1, y2 = _x3(w0, w1, w2, jp0, jp1, jp2)
                dvq0, dvq1, dvq2 = vq0 - x0 + y0, vq1 - x1 + y1, vq2 - x2 + y2
                # da_p/dq = Aq_lin - p x Aq_ang + aw x J_p - v_p x Vq_ang + w x dv_p/dq
                x0, x1, x2 = _x3(p[0], p[1], p[2], aq3, aq4, aq5)
                y0, y1, y2 = _x3(e0, e1, e2, jp0, jp1, jp2)
                z0, z1, z2 = _x3(vp0, vp1, vp2, vq3, vq4, vq5)
                h0, h1, h2 = _x3(w0, w1, w2, dvq0, dvq1, dvq2)
                daq0, daq1, daq2 = aq0 - x0 + y0 - z0 + h0, aq1 - x1 + y1 - z1 + h1, aq2 - x2 + y2 - z2 + h2
                # da_p/dv = Av_lin - p x Av_ang - v_p x J_ang + w x J_p
                x0, x1, x2 = _x3(p[0], p[1], p[2], av3, av4, av5)
                z0, z1, z2 = _x3(vp0, vp1, vp2, jw0, jw1, jw2)
                y0, y1, y2 = _x3(w0, w1, w2, jp0, jp1, jp2)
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
                fJ[s, 0], fJ[s, 1], fJ[s, 2] = _x3(f0, f1, f2, jw0, jw1, jw2)
            for s in range(ns):  # dID/dq -= J_pᵀ [f]x J_ang on the support
                ka = sup[c, s]
                for s2 in range(ns):
                    kb = sup[c, s2]
                    Ji[ka, kb] -= Jp[s, 0] * fJ[s2, 0] + Jp[s, 1] * fJ[s2, 1] + Jp[s, 2] * fJ[s2, 2]


# ------------------------------------------------------------------ dynamics defects, norms, the shift
@njit(cache=True)
def euclidean_defects(X, A, vh, qh, dt, nq, lie, d0, d):  # pragma: no cover - compiled
    """The defects of (31) (and of (32) on a vector space): d_i = x_i (+) dt (v_i, a_i) - x_{i+1},
    d0 = x̂ - x_0; on a Lie group only the v rows (the q rows are Pinocchio's difference)."""
    N, nv = A.shape
    for r in range(nv):
        d0[nv + r] = vh[r] - X[0, nq + r]
    for i in range(N):
        for r in range(nv):
            d[i, nv + r] = X[i, nq + r] + dt * A[i, r] - X[i + 1, nq + r]
    if not lie:
        for r in range(nv):
            d0[r] = qh[r] - X[0, r]
        for i in range(N):
            for r in range(nv):
                d[i, r] = X[i, r] + dt * X[i, nq + r] - X[i + 1, r]


@njit(cache=True)
def constraint_norms(d0, d, c, npas):  # pragma: no cover - compiled
    """(|d0|² + |d|², |S̄ᵀ u|², |Psi|²): the squared norms of the KKT error's feasibility blocks."""
    dyn = 0.0
    for r in range(d0.shape[0]):
        dyn += d0[r] * d0[r]
    for i in range(d.shape[0]):
        for r in range(d.shape[1]):
            dyn += d[i, r] * d[i, r]
    cp = 0.0
    cf = 0.0
    for i in range(c.shape[0]):
        for r in range(c.shape[1]):
            if r < npas:
                cp += c[i, r] * c[i, r]
            else:
                cf += c[i, r] * c[i, r]
    return dyn, cp, cf


@njit(cache=True)
def interpolate_rows(Y, delta, n_last, first_col, out):  # pragma: no cover - compiled
    """out[j] = Y at the fractional row j + delta, clipped to [0, n_last], linearly interpolated
    (columns first_col.. only; the configurations of a Lie group are interpolated by the caller)."""
    K, n = out.shape
    for j in range(K):
        x = max(0.0, min(j + delta, float(n_last)))
        lo = min(int(np.floor(x)), n_last)
        hi = min(lo + 1, n_last)
        w = x - lo
        for r in range(first_col, n):
            out[j, r] = (1.0 - w) * Y[lo, r] + w * Y[hi, r]


@njit(cache=True)
def contact_values(addr, vaddr, aaddr, nJ, cj, p_loc, grav, p_ref, k_v, k_q, tau, psi, i0,
                   i1):  # pragma: no cover - compiled
    """u (RNEA's tau, at addr[i, 0]) and Psi (20) of point contacts at stages i0 to i1, after
    ``forwardKinematics(q)`` and ``rnea`` on the stage's Data (oMi [R col-major | t] at addr[i, 8]; RNEA's
    local joint velocities v and accelerations a_gf = a - X g (gravity ``grav`` folded in) as contiguous
    6-vectors at vaddr[i], aaddr[i]). In the joint frame the point p_l moves at v_l + w x p_l with
    classical acceleration a_l + dw x p_l + w x (v_l + w x p_l), rotated to the world, where
    a_l = a_gf + (Rᵀ g, 0) adds g.
    """
    nc = cj.shape[0]
    nv = tau.shape[1]
    for i in range(i0, i1):
        t_ = numba.carray(_f64_ptr(addr[i, 0]), (nv,))
        for a in range(nv):
            tau[i, a] = t_[a]
        oM = numba.carray(_f64_ptr(addr[i, 8]), (12 * nJ,))
        vl = numba.carray(_f64_ptr(vaddr[i]), (6 * nJ,))
        al = numba.carray(_f64_ptr(aaddr[i]), (6 * nJ,))
        for c in range(nc):
            j = cj[c]
            o, b = 12 * j, 6 * j
            pl = p_loc[c]
            w0, w1, w2 = vl[b + 3], vl[b + 4], vl[b + 5]
            x0, x1, x2 = _x3(w0, w1, w2, pl[0], pl[1], pl[2])
            vp0, vp1, vp2 = vl[b] + x0, vl[b + 1] + x1, vl[b + 2] + x2
            x0, x1, x2 = _x3(al[b + 3], al[b + 4], al[b + 5], pl[0], pl[1], pl[2])
            y0, y1, y2 = _x3(w0, w1, w2, vp0, vp1, vp2)
            ap0, ap1, ap2 = al[b] + x0 + y0, al[b + 1] + x1 + y1, al[b + 2] + x2 + y2
            row = 3 * c
            for r in range(3):  # R[r, k] = oM[o + 3 k + r]
                R0, R1, R2 = oM[o + r], oM[o + 3 + r], oM[o + 6 + r]
                pw = oM[o + 9 + r] + R0 * pl[0] + R1 * pl[1] + R2 * pl[2]
                psi[i, row + r] = (R0 * ap0 + R1 * ap1 + R2 * ap2 + grav[r]
                                   + k_v * (R0 * vp0 + R1 * vp1 + R2 * vp2) + k_q * (pw - p_ref[c, r]))


@njit(cache=True)
def coordinate_terms(Q, ref, W, w, diag, R, g, Dxx):  # pragma: no cover - compiled
    """A configuration cost on the coordinates of a Lie group, r = q - q_ref, through the tangent map
    R = dq/dtangent (K, nq, nv): g[:, :nv] += Rᵀ W r, Dxx[:, :nv, :nv] += Rᵀ W R (Gauss-Newton; Dxx: the
    stages' Dq (K, nv, nv) or the terminal HT);
    returns sum 0.5 rᵀ W r."""
    K, nq, nv = R.shape
    val = 0.0
    r = np.empty(nq)
    Wr = np.empty(nq)
    WR = np.empty((nq, nv))
    for i in range(K):
        for k in range(nq):
            r[k] = Q[i, k] - ref[i, k]
        for k in range(nq):
            if diag:
                Wr[k] = w[k] * r[k]
            else:
                acc = 0.0
                for l in range(nq):
                    acc += W[k, l] * r[l]
                Wr[k] = acc
        for k in range(nq):
            val += 0.5 * r[k] * Wr[k]
        Ri = R[i]
        for c in range(nv):
            acc = 0.0
            for k in range(nq):
                acc += Ri[k, c] * Wr[k]
            g[i, c] += acc
        for k in range(nq):
            if diag:
                for c in range(nv):
                    WR[k, c] = w[k] * Ri[k, c]
            else:
                for c in range(nv):
                    acc = 0.0
                    for l in range(nq):
                        acc += W[k, l] * Ri[l, c]
                    WR[k, c] = acc
        D = Dxx[i]
        for k in range(nq):
            for a in range(nv):
                rka = Ri[k, a]
                if rka != 0.0:
                    for c in range(nv):
                        D[a, c] += rka * WR[k, c]
    return val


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
def euclidean_dynamics_jacobian(dt, Aq):  # pragma: no cover - compiled
    """Aq = [I, dt I]: the q rows of the Jacobian of (31)-(32) in x_i on a vector space (its v rows are
    [0, I])."""
    N, nv = Aq.shape[0], Aq.shape[1]
    for i in range(N):
        for r in range(nv):
            for c in range(2 * nv):
                Aq[i, r, c] = 0.0
            Aq[i, r, r] = 1.0
            Aq[i, r, nv + r] = dt


@njit(cache=True)
def euclidean_step(X, dX, A, F, dW, alpha, nq, lie, Xn, An, Fn):  # pragma: no cover - compiled
    """X + alpha dX on the v columns (and on q on a vector space; on a Lie group the caller integrates q),
    A + alpha dW_a, F + alpha dW_f: the line search's trial point."""
    K, nv = X.shape[0], X.shape[1] - nq
    for i in range(K):
        for r in range(nv):
            Xn[i, nq + r] = X[i, nq + r] + alpha * dX[i, nv + r]
        if not lie:
            for r in range(nq):
                Xn[i, r] = X[i, r] + alpha * dX[i, r]
    N, nf = F.shape
    for i in range(N):
        for r in range(nv):
            An[i, r] = A[i, r] + alpha * dW[i, r]
        for r in range(nf):
            Fn[i, r] = F[i, r] + alpha * dW[i, nv + r]


@njit(cache=True)
def coordinate_change(X0, X1, ref, W, w, diag):  # pragma: no cover - compiled
    """sum_i (q1 - q0)ᵀ W ((q0 + q1)/2 - ref_i) over the K = ref.shape[0] rows of the configuration
    columns of X0, X1: the exact change of a coordinate configuration cost."""
    K, nq = ref.shape
    m = np.empty(nq)
    out = 0.0
    for i in range(K):
        for k in range(nq):
            m[k] = 0.5 * (X0[i, k] + X1[i, k]) - ref[i, k]
        for k in range(nq):
            if diag:
                wm = w[k] * m[k]
            else:
                wm = 0.0
                for l in range(nq):
                    wm += W[k, l] * m[l]
            out += (X1[i, k] - X0[i, k]) * wm
    return out
