"""The compiled core of one Gauss-Newton iteration: condensation, Riccati recursion, KKT residual.

One call per iteration replaces some 40 whole-horizon numpy calls and a Python
loop over the stages (a numpy call costs ~1-2 us here whatever its size). It
computes exactly what :func:`idmpc.solver.newton.condense`,
:func:`~idmpc.solver.newton.riccati_step` and
:func:`~idmpc.solver.newton.kkt_residual` compute (their numpy code is the
reference; tests/solver/test_newton.py checks the two agree), from the batched
QR factorisation C_wᵀ = Qf [R; 0] made by numpy before the call.

Per stage i (notation of solver/newton.py; w = (a, f), s the null-space variable):

* condensation: C_w⁺ = Q1 R^{-T}; w = K_c x + k_c + Z s with K_c = -C_w⁺ C_x,
  k_c = -C_w⁺ c; Pnu = -R^{-1} Q1ᵀ; the condensed Hessian and gradient through
  the structure T = [[I, 0], [K_c, Z]] (no product with its zero and identity blocks);
* dynamics of the condensed stage: A' = A + B K_c, B̃Z (B = dtau B̃, a moves v), d' = d + B k_c;
* Riccati: Q_xx = dtau H_xx + A'ᵀ P A', Q_sx = H_sx + (B̃Z)ᵀ P A',
  Q_ss = H_ss + dtau (B̃Z)ᵀ P (B̃Z) (the s-blocks scaled by 1/dtau), K = -Q_ss^{-1} Q_sx
  (Cholesky), P = Q_xx + dtau Q_sxᵀ K;
* KKT residual with least-squares multipliers of the current iterate: the costates
  lambda_i = dtau (g_x + C_xᵀ Pnu e_i) + Aᵀ lambda_{i+1}, e_i = g_w + B̃ᵀ lambda_{i+1},
  stationarity residual Z Zᵀ e_i.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, fastmath=True)
def _upper_solve(R, B):  # pragma: no cover - compiled
    """R^{-1} B for an upper-triangular R: back substitution by rows, the inner loop along the right-hand
    sides (measured 2-3x faster than LAPACK through numba at these sizes, whose call overhead dominates)."""
    n, m = B.shape
    X = B.copy()
    for i in range(n - 1, -1, -1):
        for k in range(i + 1, n):
            rik = R[i, k]
            for j in range(m):
                X[i, j] -= rik * X[k, j]
        inv = 1.0 / R[i, i]
        for j in range(m):
            X[i, j] *= inv
    return X


@njit(cache=True, fastmath=True)
def _cholesky_solve(A, B):  # pragma: no cover - compiled
    """A^{-1} B for a symmetric positive-definite A: Cholesky, then two substitutions by rows
    (12 x 12 with 37 right-hand sides: 1.8 us, LAPACK's solve through numba 4.9 us)."""
    n, m = B.shape
    L = np.zeros((n, n))
    for j in range(n):
        acc = A[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if not acc > 0.0:
            raise np.linalg.LinAlgError("the condensed Hessian Q_ss is not positive definite")
        dj = np.sqrt(acc)
        L[j, j] = dj
        for i in range(j + 1, n):
            acc = 0.5 * (A[i, j] + A[j, i])
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / dj
    X = B.copy()
    for i in range(n):  # L Y = B
        for k in range(i):
            lik = L[i, k]
            for j in range(m):
                X[i, j] -= lik * X[k, j]
        inv = 1.0 / L[i, i]
        for j in range(m):
            X[i, j] *= inv
    for i in range(n - 1, -1, -1):  # Lᵀ X = Y
        for k in range(i + 1, n):
            lki = L[k, i]
            for j in range(m):
                X[i, j] -= lki * X[k, j]
        inv = 1.0 / L[i, i]
        for j in range(m):
            X[i, j] *= inv
    return X


@njit(cache=True)
def sqp_kernel(Dxx, Dww, dww, diag_w, Wu, wu, diag_u, Jux, Juw, g, HT, gT, Ax, Cx, c, d0, d, Q1T, Zq, R, dt,
               nv, dX, dW, lam, nu, E):  # pragma: no cover - compiled
    """Fill the step (dX, dW), the QP multipliers (lam, nu) and the stationarity residual E (N, nw).

    The Gauss-Newton Hessian enters by its factors, H_i = blkdiag(Dxx_i, Dww) + Ju_iᵀ Wu Ju_i
    (``dww``, ``wu``: the diagonals, used when ``diag_w`` / ``diag_u``; Ju = [Jux, Juw]), so that
    the condensed Hessian is formed from G = Ju T: Hc = Tᵀ blkdiag(Dxx, Dww) T + Gᵀ Wu G. The QR
    factors of C_wᵀ come as Q1ᵀ (N, nr, nw), Z (N, nw, ns) and R (N, nr, nr). Returns the
    squared norm of E (the KKT error's stationarity block).
    """
    N, nx, nw = Jux.shape[0], Jux.shape[2], Juw.shape[2]
    nz = nx + nw
    nr = Cx.shape[1]
    ns = nw - nr
    Zs = np.empty((N, nw, ns))
    Kcs = np.empty((N, nw, nx))
    kcs = np.empty((N, nw))
    Pnus = np.empty((N, nr, nw))
    Aps = np.empty((N, nx, nx))
    BZs = np.zeros((N, nx, ns))
    dps = np.empty((N, nx))
    Hxxs = np.empty((N, nx, nx))
    Hsxs = np.empty((N, ns, nx))
    Hsss = np.empty((N, ns, ns))
    gxs = np.empty((N, nx))
    gss = np.empty((N, ns))
    for i in range(N):
        Z = Zq[i]
        if nr > 0:
            Wt = _upper_solve(R[i], Q1T[i])  # (C_w⁺)ᵀ = R^{-1} Q1ᵀ
            Kc = -(Wt.T @ Cx[i])
            kc = -(Wt.T @ c[i])
            Pnus[i] = -Wt
        else:
            Kc = np.zeros((nw, nx))
            kc = np.zeros(nw)
        Zs[i], Kcs[i], kcs[i] = Z, Kc, kc
        Jx = Jux[i]
        Jw = Juw[i]
        gx = g[i, :nx]
        gw = g[i, nx:]
        Gx = Jx + Jw @ Kc  # G = Ju T
        Gs = Jw @ Z
        r = Jw @ kc
        if diag_u:
            WGx = Gx * wu[:, None]
            WGs = Gs * wu[:, None]
            Wr = r * wu
        else:
            WGx = Wu @ Gx
            WGs = Wu @ Gs
            Wr = Wu @ r
        if diag_w:
            DKc = Kc * dww[:, None]
            DZ = Z * dww[:, None]
            Dkc = kc * dww
        else:
            DKc = Dww @ Kc
            DZ = Dww @ Z
            Dkc = Dww @ kc
        Zt = Z.T
        Hxxc = Dxx[i] + Kc.T @ DKc + Gx.T @ WGx
        Hxxs[i] = 0.5 * (Hxxc + Hxxc.T)
        Hsxs[i] = Zt @ DKc + Gs.T @ WGx
        Hsss[i] = Zt @ DZ + Gs.T @ WGs
        gwo = gw + Dkc + Jw.T @ Wr
        gxs[i] = gx + Jx.T @ Wr + Kc.T @ gwo
        gss[i] = Zt @ gwo
        Ap = Ax[i].copy()
        for r in range(nv):
            for cc in range(nx):
                Ap[nv + r, cc] += dt * Kc[r, cc]
            for cc in range(ns):
                BZs[i, nv + r, cc] = Z[r, cc]
        Aps[i] = Ap
        dpi = d[i].copy()
        for r in range(nv):
            dpi[nv + r] += dt * kc[r]
        dps[i] = dpi
    # backward Riccati recursion
    Ps = np.empty((N + 1, nx, nx))
    ps = np.empty((N + 1, nx))
    Ks = np.empty((N, ns, nx))
    ks = np.empty((N, ns))
    P = HT.copy()
    p = gT.copy()
    Ps[N] = P
    ps[N] = p
    rhs = np.empty((ns, nx + 1))
    for i in range(N - 1, -1, -1):
        Ap = Aps[i]
        BZ = BZs[i]
        PA = P @ Ap
        sv = P @ dps[i] + p
        BtP = BZ.T @ P
        Qxx = dt * Hxxs[i] + Ap.T @ PA
        Qsx = Hsxs[i] + BtP @ Ap
        Qss = Hsss[i] + dt * (BtP @ BZ)
        qx = dt * gxs[i] + Ap.T @ sv
        qs = gss[i] + BZ.T @ sv
        rhs[:, :nx] = Qsx
        rhs[:, nx] = qs
        sol = _cholesky_solve(Qss, rhs)
        K = Ks[i]
        k = ks[i]
        for r in range(ns):
            for cc in range(nx):
                K[r, cc] = -sol[r, cc]
            k[r] = -sol[r, nx]
        QsxT = Qsx.T
        P = Qxx + dt * (QsxT @ K)
        P = 0.5 * (P + P.T)
        p = qx + dt * (QsxT @ k)
        Ps[i] = P
        ps[i] = p
    # forward rollout of the step, the multipliers
    dX[0] = d0
    for i in range(N):
        S = Ks[i] @ dX[i] + ks[i]
        dX[i + 1] = Aps[i] @ dX[i] + dt * (BZs[i] @ S) + dps[i]
        dW[i] = Kcs[i] @ dX[i] + kcs[i] + Zs[i] @ S
    for i in range(N + 1):
        lam[i] = Ps[i] @ dX[i] + ps[i]
    for i in range(N):
        r = Jux[i] @ dX[i] + Juw[i] @ dW[i]
        if diag_u:
            r = r * wu
        else:
            r = Wu @ r
        dw = dW[i].copy()
        if diag_w:
            dw = dw * dww
        else:
            dw = Dww @ dw
        e = dw + Juw[i].T @ r + g[i, nx:]  # H_w dz + g_w
        for r in range(nv):
            e[r] += lam[i + 1, nv + r]
        if nr > 0:
            nu[i] = dt * (Pnus[i] @ e)
    # KKT residual of the current iterate: least-squares costates, stationarity Z Zᵀ e
    lk = gT.copy()
    sq = 0.0
    for i in range(N - 1, -1, -1):
        e = g[i, nx:].copy()
        for r in range(nv):
            e[r] += lk[nv + r]
        Z = Zs[i]
        ri = Z @ (Z.T @ e)
        E[i] = ri
        for r in range(nw):
            sq += ri[r] * ri[r]
        hx = g[i, :nx].copy()
        if nr > 0:
            hx += Cx[i].T @ (Pnus[i] @ e)
        lk = dt * hx + Ax[i].T @ lk
    return sq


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
def contact_jacobians(mats, p, w, aw, vp, ap, F, p_ref, k_v, k_q, dq, dv, M, Ju, Jpsi, psi):  # pragma: no cover
    """Ju = dID/d(q, v, a, f) with world-aligned forces and Baumgarte's Psi (20) with its Jacobian.

    ``mats`` (N, nc, 4, 6, nv): the world kinematic derivatives of the contact bodies
    (d ov/dq, d oa/dq, d oa/dv, J; formulation/contact_kinematics.py). For a point p with
    ``ov = (u, w)``, ``oa = (au, aw)``: J_p = J_lin - [p]x J_ang,
    dv_p/dq = Vq_lin - [p]x Vq_ang + [w]x J_p,
    da_p/dq = Aq_lin - [p]x Aq_ang + [aw]x J_p - [v_p]x Vq_ang + [w]x dv_p/dq,
    da_p/dv = Av_lin - [p]x Av_ang - [v_p]x J_ang + [w]x J_p; dID/dq gains -sum_c J_pᵀ [f_c]x J_ang
    (RNEA's derivatives hold fext fixed in the joint frames).
    """
    N, nc = mats.shape[0], mats.shape[1]
    nv = mats.shape[4]
    Jp = np.empty((3, nv))
    dvq = np.empty((3, nv))
    daq = np.empty((3, nv))
    dav = np.empty((3, nv))
    fJ = np.empty((3, nv))
    for i in range(N):
        for a in range(nv):
            for b in range(nv):
                Ju[i, a, b] = dq[i, a, b]
                Ju[i, a, nv + b] = dv[i, a, b]
                Ju[i, a, 2 * nv + b] = M[i, a, b]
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
            fc = F[i, 3 * c:3 * c + 3]
            _cross_rows(fc, Jang, fJ, 1.0)
            for r in range(3):
                row = 3 * c + r
                psi[i, row] = ap[i, c, r] + k_v * vpc[r] + k_q * (pc[r] - p_ref[c, r])
                for k in range(nv):
                    Jpsi[i, row, k] = daq[r, k] + k_v * dvq[r, k] + k_q * Jp[r, k]
                    Jpsi[i, row, nv + k] = dav[r, k] + k_v * Jp[r, k]
                    Jpsi[i, row, 2 * nv + k] = Jp[r, k]
                    Ju[i, k, 3 * nv + row] = -Jp[r, k]
            for a in range(nv):  # -J_pᵀ [f]x J_ang
                for b in range(nv):
                    Ju[i, a, b] -= Jp[0, a] * fJ[0, b] + Jp[1, a] * fJ[1, b] + Jp[2, a] * fJ[2, b]


@njit(cache=True)
def point_values(H, Vl, Al, F, p_loc, p_ref, k_v, k_q, jid, psi, phi):  # pragma: no cover - compiled
    """Psi (20) of point contacts and the joint-local forces of world-aligned F, from joint-frame kinematics.

    H (N, njoints, 3, 4) = [R | t] of the joints, Vl, Al (N, njoints, 6) their local spatial
    velocity and acceleration (linear; angular), of which the contact joints jid are read; in the joint frame the point p_l has velocity
    v_l + w x p_l and classical acceleration a_l + dw x p_l + w x (v_l + w x p_l); rotated to the
    world. phi[i, jid[c]] = (Rᵀ f_c, p_l x Rᵀ f_c).
    """
    N, nc = H.shape[0], jid.shape[0]
    for i in range(N):
        for c in range(nc):
            j = jid[c]
            R = H[i, j]
            pl = p_loc[c]
            v, w = Vl[i, j, :3], Vl[i, j, 3:]
            a, dw = Al[i, j, :3], Al[i, j, 3:]
            vp = np.empty(3)
            ap = np.empty(3)
            vp[0] = v[0] + w[1] * pl[2] - w[2] * pl[1]
            vp[1] = v[1] + w[2] * pl[0] - w[0] * pl[2]
            vp[2] = v[2] + w[0] * pl[1] - w[1] * pl[0]
            ap[0] = a[0] + dw[1] * pl[2] - dw[2] * pl[1] + w[1] * vp[2] - w[2] * vp[1]
            ap[1] = a[1] + dw[2] * pl[0] - dw[0] * pl[2] + w[2] * vp[0] - w[0] * vp[2]
            ap[2] = a[2] + dw[0] * pl[1] - dw[1] * pl[0] + w[0] * vp[1] - w[1] * vp[0]
            f = F[i, 3 * c:3 * c + 3]
            fl = np.empty(3)
            for r in range(3):
                pw = R[r, 3] + R[r, 0] * pl[0] + R[r, 1] * pl[1] + R[r, 2] * pl[2]
                vw = R[r, 0] * vp[0] + R[r, 1] * vp[1] + R[r, 2] * vp[2]
                aw = R[r, 0] * ap[0] + R[r, 1] * ap[1] + R[r, 2] * ap[2]
                psi[i, 3 * c + r] = aw + k_v * vw + k_q * (pw - p_ref[c, r])
                fl[r] = R[0, r] * f[0] + R[1, r] * f[1] + R[2, r] * f[2]
            phi[i, j, 0], phi[i, j, 1], phi[i, j, 2] = fl[0], fl[1], fl[2]
            phi[i, j, 3] = pl[1] * fl[2] - pl[2] * fl[1]
            phi[i, j, 4] = pl[2] * fl[0] - pl[0] * fl[2]
            phi[i, j, 5] = pl[0] * fl[1] - pl[1] * fl[0]
