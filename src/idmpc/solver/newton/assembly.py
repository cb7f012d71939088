"""Compiled assembly of the Gauss-Newton linearisation and of the line search's merit terms.

What :meth:`idmpc.solver.newton.NewtonRiccati.linearize` and its line search compute
beyond the Pinocchio calls, in a few compiled calls over the horizon (a numpy call
costs the same whatever its size, which at these sizes would dominate). The Euclidean cost terms enter fused per variable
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

import numpy as np
from numba import njit

#: the fused variables' order in the kernels' tuples
VARS = ("q", "v", "a", "u", "f")


@njit(cache=True, inline="always")
def _grad_diag(x, i, c0, n, w, k, offs, g, gc0):  # pragma: no cover - compiled
    """g[i, gc0:gc0 + n] += W[k] y - c_i for y = x[i, c0:c0 + n] and a diagonal W[k] = diag(w[k]); returns
    0.5 yᵀ W y - yᵀ c_i."""
    val = 0.0
    for r in range(n):
        y = x[i, c0 + r]
        gk = w[k, r] * y
        c = offs[i, k, r]
        val += y * (0.5 * gk - c)
        g[i, gc0 + r] += gk - c
    return val


@njit(cache=True, inline="always")
def _grad_full(x, i, c0, n, W, w, k, diag, offs, g, gc0):  # pragma: no cover - compiled
    """:func:`_grad_diag` for any W[k] (``diag``: W[k] is diagonal, :func:`_grad_diag` itself)."""
    if diag:
        return _grad_diag(x, i, c0, n, w, k, offs, g, gc0)
    val = 0.0
    for r in range(n):
        gk = 0.0
        for l in range(n):
            gk += W[k, r, l] * x[i, c0 + l]
        c = offs[i, k, r]
        val += x[i, c0 + r] * (0.5 * gk - c)
        g[i, gc0 + r] += gk - c
    return val


@njit(cache=True, inline="always")
def _change_diag(x0, x1, i, c0, n, w, k, offs):  # pragma: no cover - compiled
    """(y1 - y0)ᵀ (W[k] (y0 + y1)/2 - c_i) for y = x[i, c0:c0 + n] and a diagonal W[k] = diag(w[k])."""
    out = 0.0
    for r in range(n):
        gm = w[k, r] * (0.5 * (x0[i, c0 + r] + x1[i, c0 + r]))
        out += (x1[i, c0 + r] - x0[i, c0 + r]) * (gm - offs[i, k, r])
    return out


@njit(cache=True, inline="always")
def _change_full(x0, x1, i, c0, n, W, w, k, diag, offs):  # pragma: no cover - compiled
    """:func:`_change_diag` for any W[k] (``diag``: W[k] is diagonal, :func:`_change_diag` itself)."""
    if diag:
        return _change_diag(x0, x1, i, c0, n, w, k, offs)
    out = 0.0
    for r in range(n):
        gm = 0.0
        for l in range(n):
            gm += W[k, r, l] * (0.5 * (x0[i, c0 + l] + x1[i, c0 + l]))
        out += (x1[i, c0 + r] - x0[i, c0 + r]) * (gm - offs[i, k, r])
    return out


@njit(cache=True, inline="always")
def _torque_gradient(U, i, nv, W, w, diag, offs, Ju, g, nz):  # pragma: no cover - compiled
    """g[i] += Ju_iᵀ (W u_i - c_i) (the torque term through u's Jacobian); returns 0.5 uᵀ W u - uᵀ c_i."""
    val = 0.0
    for r in range(nv):
        if diag:
            gr = w[3, r] * U[i, r]
        else:
            gr = 0.0
            for l in range(nv):
                gr += W[3, r, l] * U[i, l]
        c = offs[i, 3, r]
        val += U[i, r] * (0.5 * gr - c)
        gr -= c
        if gr != 0.0:
            for j in range(nz):
                g[i, j] += Ju[i, r, j] * gr
    return val


@njit(cache=True)
def _all_diagonal(flags) -> bool:  # pragma: no cover - compiled
    """Whether every present fused term has a diagonal weight."""
    for k in range(flags.shape[0]):
        if flags[k, 0] and not flags[k, 1]:
            return False
    return True


@njit(cache=True)
def fused_gradient(X, A, U, F, Ju, W, w, flags, offs, nq, nv, g):  # pragma: no cover - compiled
    """g (K, nz) = the fused terms' gradients in z = (dq, dv, da, df) (u through Ju: Juᵀ (W u - c));
    returns sum_i sum_k (0.5 yᵀ W y - yᵀ c_i) (the constants of the terms excluded).

    K = g.shape[0] stages; X (>= K, nq + nv) (rows of the states), A, U (K, nv), F (K, nf);
    per variable k of VARS: W[k] (n, n) padded, w[k] its diagonal, flags[k] = (present, diagonal),
    offs[i, k] the offset c_i. Ju (K, nv, nz) is read only when u is present. Each entry is accumulated
    where it goes, and diagonal weights (the common case) have a loop of their own: scratch arrays, numba
    functions returning or slicing arrays, and the full weights' loops beside the diagonal ones all cost
    more than the arithmetic at these sizes.
    """
    K, nz = g.shape
    nf = F.shape[1]
    val = 0.0
    if _all_diagonal(flags):
        for i in range(K):
            for j in range(nz):
                g[i, j] = 0.0
            if flags[0, 0]:
                val += _grad_diag(X, i, 0, nq, w, 0, offs, g, 0)
            if flags[1, 0]:
                val += _grad_diag(X, i, nq, nv, w, 1, offs, g, nv)
            if flags[2, 0]:
                val += _grad_diag(A, i, 0, nv, w, 2, offs, g, 2 * nv)
            if flags[3, 0]:
                val += _torque_gradient(U, i, nv, W, w, True, offs, Ju, g, nz)
            if flags[4, 0]:
                val += _grad_diag(F, i, 0, nf, w, 4, offs, g, 3 * nv)
        return val
    for i in range(K):
        for j in range(nz):
            g[i, j] = 0.0
        if flags[0, 0]:
            val += _grad_full(X, i, 0, nq, W, w, 0, flags[0, 1] != 0, offs, g, 0)
        if flags[1, 0]:
            val += _grad_full(X, i, nq, nv, W, w, 1, flags[1, 1] != 0, offs, g, nv)
        if flags[2, 0]:
            val += _grad_full(A, i, 0, nv, W, w, 2, flags[2, 1] != 0, offs, g, 2 * nv)
        if flags[3, 0]:
            val += _torque_gradient(U, i, nv, W, w, flags[3, 1] != 0, offs, Ju, g, nz)
        if flags[4, 0]:
            val += _grad_full(F, i, 0, nf, W, w, 4, flags[4, 1] != 0, offs, g, 3 * nv)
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
    if _all_diagonal(flags):  # a loop of its own (:func:`fused_gradient`)
        for i in range(K):
            if flags[0, 0]:
                out += _change_diag(X0, X1, i, 0, nq, w, 0, offs)
            if flags[1, 0]:
                out += _change_diag(X0, X1, i, nq, nv, w, 1, offs)
            if flags[2, 0]:
                out += _change_diag(A0, A1, i, 0, nv, w, 2, offs)
            if flags[3, 0]:
                out += _change_diag(U0, U1, i, 0, nv, w, 3, offs)
            if flags[4, 0]:
                out += _change_diag(F0, F1, i, 0, nf, w, 4, offs)
        return out
    for i in range(K):
        if flags[0, 0]:
            out += _change_full(X0, X1, i, 0, nq, W, w, 0, flags[0, 1] != 0, offs)
        if flags[1, 0]:
            out += _change_full(X0, X1, i, nq, nv, W, w, 1, flags[1, 1] != 0, offs)
        if flags[2, 0]:
            out += _change_full(A0, A1, i, 0, nv, W, w, 2, flags[2, 1] != 0, offs)
        if flags[3, 0]:
            out += _change_full(U0, U1, i, 0, nv, W, w, 3, flags[3, 1] != 0, offs)
        if flags[4, 0]:
            out += _change_full(F0, F1, i, 0, nf, W, w, 4, flags[4, 1] != 0, offs)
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
def shifted_forces(F, old, new, delta, n_last, out, fresh):  # pragma: no cover - compiled
    """The forces of the stages at the fractional row j + delta (:func:`interpolate_rows`) under the
    contact sets ``new`` (K, n_f) bool, from F whose active columns were ``old`` (K, n_f) (1.0 / 0.0):
    each force active now interpolated over the previous rows where it was active, out = I(F old) / I(old)
    where I(old) > 0, zero elsewhere; fresh[j, c]: active now but active at neither row it is interpolated
    from (its value is the caller's). Returns the number of fresh entries."""
    K, n = out.shape
    FO = F * old
    Fi, Mi = np.empty_like(out), np.empty_like(out)
    interpolate_rows(FO, delta, n_last, 0, Fi)
    interpolate_rows(old, delta, n_last, 0, Mi)
    count = 0
    for j in range(K):
        for c in range(n):
            seen = new[j, c] and Mi[j, c] > 0.0
            out[j, c] = Fi[j, c] / Mi[j, c] if seen else 0.0
            fresh[j, c] = new[j, c] and not seen
            if fresh[j, c]:
                count += 1
    return count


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
