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


@njit(cache=True)
def _upper_solve(R, B):  # pragma: no cover - compiled
    """R^{-1} B for an upper-triangular R (back substitution; LAPACK's call overhead dominates at this size)."""
    n, m = B.shape
    X = np.empty((n, m))
    for i in range(n - 1, -1, -1):
        inv = 1.0 / R[i, i]
        for j in range(m):
            acc = B[i, j]
            for k in range(i + 1, n):
                acc -= R[i, k] * X[k, j]
            X[i, j] = acc * inv
    return X


@njit(cache=True)
def _cholesky_solve(A, B):  # pragma: no cover - compiled
    """A^{-1} B for a symmetric positive-definite A (Cholesky, in loops; A is small)."""
    n, m = B.shape
    L = np.zeros((n, n))
    for j in range(n):
        acc = A[j, j]
        for k in range(j):
            acc -= L[j, k] * L[j, k]
        if acc <= 0.0:
            raise np.linalg.LinAlgError("the condensed Hessian Q_ss is not positive definite")
        d = np.sqrt(acc)
        L[j, j] = d
        for i in range(j + 1, n):
            acc = 0.5 * (A[i, j] + A[j, i])
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = acc / d
    Y = np.empty((n, m))
    for i in range(n):
        inv = 1.0 / L[i, i]
        for j in range(m):
            acc = B[i, j]
            for k in range(i):
                acc -= L[i, k] * Y[k, j]
            Y[i, j] = acc * inv
    X = np.empty((n, m))
    for i in range(n - 1, -1, -1):
        inv = 1.0 / L[i, i]
        for j in range(m):
            acc = Y[i, j]
            for k in range(i + 1, n):
                acc -= L[k, i] * X[k, j]
            X[i, j] = acc * inv
    return X


@njit(cache=True)
def sqp_kernel(H, g, HT, gT, Ax, Cx, c, d0, d, Qf, R, dt, nv, dX, dW, lam, nu, E):  # pragma: no cover - compiled
    """Fill the step (dX, dW), the QP multipliers (lam, nu) and the stationarity residual E (N, nw).

    Returns the squared norm of E (the KKT error's stationarity block).
    """
    N, nz = H.shape[0], H.shape[1]
    nx = 2 * nv
    nw = nz - nx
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
        Z = np.ascontiguousarray(Qf[i, :, nr:])
        if nr > 0:
            Wt = _upper_solve(R[i], np.ascontiguousarray(Qf[i, :, :nr].T))  # (C_w⁺)ᵀ = R^{-1} Q1ᵀ
            W = np.ascontiguousarray(Wt.T)
            Kc = -(W @ np.ascontiguousarray(Cx[i]))
            kc = -(W @ np.ascontiguousarray(c[i]))
            Pnus[i] = -Wt
        else:
            Kc = np.zeros((nw, nx))
            kc = np.zeros(nw)
        Zs[i], Kcs[i], kcs[i] = Z, Kc, kc
        Hi = H[i]
        Hxx = np.ascontiguousarray(Hi[:nx, :nx])
        Hwx = np.ascontiguousarray(Hi[nx:, :nx])
        Hww = np.ascontiguousarray(Hi[nx:, nx:])
        gx = g[i, :nx]
        gw = g[i, nx:]
        HwwKc = Hww @ Kc
        M = Hwx + HwwKc  # (nw, nx): rows of H T for w, x-columns
        Hxxc = Hxx + Hwx.T @ Kc + Kc.T @ M
        Hxxs[i] = 0.5 * (Hxxc + Hxxc.T)
        Hsxs[i] = Z.T @ M
        Hsss[i] = Z.T @ (Hww @ Z)
        gwo = gw + Hww @ kc
        gxs[i] = gx + Hwx.T @ kc + Kc.T @ gwo
        gss[i] = Z.T @ gwo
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
        K = -np.ascontiguousarray(sol[:, :nx])
        k = -np.ascontiguousarray(sol[:, nx])
        Ks[i] = K
        ks[i] = k
        QsxT = np.ascontiguousarray(Qsx.T)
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
    dz = np.empty(nz)
    for i in range(N):
        dz[:nx] = dX[i]
        dz[nx:] = dW[i]
        e = np.ascontiguousarray(H[i, nx:, :]) @ dz + g[i, nx:]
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
            hx += np.ascontiguousarray(Cx[i].T) @ (Pnus[i] @ e)
        lk = dt * hx + np.ascontiguousarray(Ax[i].T) @ lk
    return sq
