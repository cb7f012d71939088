"""The compiled core of one Gauss-Newton iteration: null space, condensation, Riccati recursion, KKT residual.

One call per iteration (:func:`sqp_step`), so that the per-call overhead of numpy
(the same whatever the size) is paid once. It computes what
:func:`.kkt.condense`, :func:`.kkt.riccati_step` and :func:`.kkt.kkt_residual`
compute (their numpy code, with a QR null space, is the reference; the tests
check that they agree), finding each stage's
null space by a pivoted Gauss-Jordan elimination inside the kernel, in a
workspace allocated once by :func:`sqp_workspace` (no temporary arrays; the
products of two matrices go to BLAS by np.dot into the workspace, the rest are
loops). Any basis of the null space gives the same step; the multipliers nu and
the stationarity residual are those of the least-squares formula.

Per stage i (notation of solver/newton.py; w = (a, f), s the null-space variable):

* condensation: w = K_c x + k_c + Z s, Pnu = -(C_w C_wᵀ)^{-1} C_w; the condensed Hessian
  and gradient through the structure T = [[I, 0], [K_c, Z]] (no product with its zero
  and identity blocks); C_B = C_w[:, basic], Z = [-C_B^{-1} C_N; I] and
  [K_c, k_c] = [-C_B^{-1} [C_x, c]; 0] on the rows (basic; free),
  Pnu e = -C_B^{-T} (e - Z (ZᵀZ)^{-1} Zᵀ e)_B;
* dynamics of the condensed stage: A' = A + B K_c, B̃Z (B = dtau B̃, a moves v), d' = d + B k_c;
* Riccati: Q_xx = dtau H_xx + A'ᵀ P A', Q_sx = H_sx + (B̃Z)ᵀ P A',
  Q_ss = H_ss + dtau (B̃Z)ᵀ P (B̃Z) (the s-blocks scaled by 1/dtau), K = -Q_ss^{-1} Q_sx
  (Cholesky), P = Q_xx + dtau Q_sxᵀ K;
* KKT residual with least-squares multipliers of the current iterate: the costates
  lambda_i = dtau (g_x + C_xᵀ Pnu e_i) + Aᵀ lambda_{i+1}, e_i = g_w + B̃ᵀ lambda_{i+1},
  stationarity residual Z Zᵀ e_i (the orthogonal projection of e_i on null(C_w)).

Also here: the contact Jacobians of the numpy fallback path (:func:`contact_jacobians`, from
:attr:`~idmpc.stage.ContactDynamicsStack.mats`).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from ...stage.kernels import FASTMATH as _FM

_RANK_RTOL = 1e-12  # a pivot below this times its row's scale (growth included) is a rank deficiency
_PIVOT_TAU = 0.1  # threshold pivoting: a pivot is at least this fraction of its row's largest (equilibrated)
_GEMM_MIN = 150  # products with fewer multiply-adds run as loops; larger ones by np.dot into workspace (BLAS)
_SPARSE_ROW = 4  # a row of Ap with at most this many nonzeros enters P Ap and Apᵀ P Ap by loops, not BLAS
_SPARSE_NX = 16  # ... from this state dimension on (below it the products are too small for the split to pay)

#: :func:`sqp_step`'s (wadd, Mb, bcols) of a Hessian without per-stage weights and blocks
NO_TERMS = (np.zeros((0, 0)), np.zeros((0, 0, 3, 3)), np.zeros((0, 3), dtype=np.int64))


def sqp_workspace(N: int, nx: int, nw: int, nr: int, nu: int | None = None, nb: int = 0) -> tuple:
    """Allocate the workspace of :func:`sqp_step` once (none of it needs initialising).

    ``nu``: the rows of Ju (default nx // 2 = nv); ``nb``: the 3 x 3 blocks of the Hessian in w (``Mb`` of
    :func:`sqp_step`). Per stage it keeps the null-space factors and the
    Cholesky factors of the Riccati step; the value function (P, p) only for the stage in hand and the
    next (the costates come from the QP's stationarity, not from P); the rest is one stage's scratch
    (ANYmal, N = 20: 16 kB per stage and 0.13 MB of scratch, 0.45 MB in all).
    """
    if not 0 <= nr < nw:
        raise ValueError(f"sqp_workspace: need 0 <= nr < nw (got nr={nr}, nw={nw})")
    nv = nx // 2
    nu = nv if nu is None else nu
    ns = nw - nr
    nF = nw + nu + 3 * nb  # at most: the factor rows of the condensed Hessian
    return _allocate([
        # per stage
        ("basic", (N, nr), True),  # the pivot columns of C_w (w indices); C_B = C_w[:, basic]
        ("nonb", (N, ns), True),  # the free w indices, s = w[nonb]
        ("Binv", (N, nr, nr), False),  # Binv = C_B^{-1}
        ("ZB", (N, nr, ns), False),  # ZB = -C_B^{-1} C_N: Z = [ZB; I] on the rows (basic; nonb)
        ("KB", (N, nr, nx + 1), False),  # KB = -C_B^{-1} [C_x, c] = [Kc, kc] on the basic rows (zero on the free ones)
        ("Lz", (N, ns, ns), False),  # Cholesky factor of Zᵀ Z
        ("Lq", (N, ns, ns), False),  # Cholesky factor of Q_ss
        ("Yc", (N, ns, nx + 1), False),  # Yc = Lq^{-1} [Q_sx, q_s]
        ("Ps", (2, nx, nx), False),  # P_i, P_{i+1} (the recursion's value function, in turns)
        ("ps", (2, nx), False),  # p_i, p_{i+1}
        # one stage
        ("Aw", (nr, nw + nr), False),  # elimination of [C_w, I]
        ("Cr", (nr, nx + 1), False),  # Cr = -[C_x, c]
        ("Uc", (nr, nw), False),  # the compacted [U_N, L^{-1}] of the backward pass
        ("pos", (nw,), True),  # position of w_j in basic (>= 0) or -1 - its position in nonb
        ("rscale", (max(nr, 1),), False),  # the rows' scales of the rank test
        ("cnt", (nw,), True),  # the columns' nonzero counts in C_w (the pivots' preference)
        ("cmax", (nw,), False),  # the columns' largest entries in C_w (the pivots' scaling)
        ("Jb", (nu, nr), False),  # Ju's basic w columns on the weighted rows
        ("Gk", (nu, nx + 1), False),  # Gk = Jb KB
        ("Gz", (nu, ns), False),  # Gz = Jb ZB
        ("X1", (nx + nF + ns, nx), False),  # X1 = [Ap; dt F_x; -dt Yc_x]
        ("X2", (nx + nF + ns, nx), False),  # X2 = [P Ap; Omega F_x; Yc_x]
        ("Y1", (2 * nv + nF, ns), False),  # Y1 = [Za; F_s; dt Za]
        ("Y1w", (nF + nv, ns), False),  # Y1w = [Omega F_s; P_vv Za]
        ("Qsx", (ns, nx), False),
        ("Qss", (ns, ns), False),
        ("Pvv", (nv, nv), False),  # the v-block of the next stage's P
        ("ueff", (nu,), True),  # the rows of Ju with a weight
        ("ufac", (nu,), True),  # those of them in the factor rows
        ("Wue_flat", (nu * nu,), False),  # Wue (flat): Wu on those rows
        ("sv", (nx,), False), ("gcx", (nx,), False), ("lk", (nx,), False), ("lk2", (nx,), False), ("qx", (nx,), False),
        ("zv", (nx + nw,), False),  # (dx, dw) of a stage
        ("gcs", (ns,), False), ("S", (ns,), False),
        ("ev", (nw,), False), ("Ev", (nw,), False),
        ("tv", (max(nr, 1),), False), ("mu", (max(nr, 1),), False),
        ("ru", (nu,), False), ("uv", (nu,), False),
        ("fv", (nF,), False),
        ("gix", (nu,), True),  # the row of Gk, Gz of each factor row of G (-1: its Jw is zero, and so are they)
        ("inblk", (nw,), True),  # the w columns of the stage's nonzero blocks of Mb (their weights enter the blocks)
        ("Lb", (3, 3), False),  # a block's Cholesky factor
        ("wst", (nu,), False),  # the stage's weights of Ju's rows (Wu's diagonal + wadd; on the rows ueff)
        # the rows of G in x alone: columns, values, counts, weights
        ("xoc", (nu, nx), True), ("xov", (nu, nx), False), ("xon", (nu,), True), ("xow", (nu,), False),
        ("Mf", (nx, nx), False),  # Mf = P Ap
        ("Pd_flat", (nx * nx,), False),  # Pd (flat): P's columns of Ap's dense rows
        ("Ad", (nx, nx), False),  # Ap's dense rows
        ("dro", (nx,), True),  # their indices
        # Ap's sparse rows: row, columns, values, counts
        ("spr", (nx,), True), ("spc", (nx, _SPARSE_ROW), True), ("spv", (nx, _SPARSE_ROW), False),
        ("spn", (nx,), True),
    ])


def _allocate(specs) -> tuple:
    """The workspace's arrays in two flat buffers (float, int64; each array at a multiple of 8 entries) and
    their table (offset and up to 3 dimensions per array, in the order of ``specs``): a tuple of three
    arrays, which numba unboxes at a call far faster than a tuple of sixty."""
    lay = np.ones((len(specs), 4), dtype=np.int64)
    size = [0, 0]
    for k, (_, shape, is_int) in enumerate(specs):
        n = int(np.prod(shape))
        lay[k, 0] = size[is_int]
        lay[k, 1:1 + len(shape)] = shape
        size[is_int] += -(-n // 8) * 8
    return np.empty(size[0]), np.empty(size[1], dtype=np.int64), lay


@njit(cache=True, inline="always")
def _v1(buf, lay, k):  # pragma: no cover - compiled
    """Array k of the workspace's table (1-d)."""
    o = lay[k, 0]
    return buf[o:o + lay[k, 1]]


@njit(cache=True, inline="always")
def _v2(buf, lay, k):  # pragma: no cover - compiled
    """Array k of the workspace's table (2-d)."""
    o = lay[k, 0]
    return buf[o:o + lay[k, 1] * lay[k, 2]].reshape((lay[k, 1], lay[k, 2]))


@njit(cache=True, inline="always")
def _v3(buf, lay, k):  # pragma: no cover - compiled
    """Array k of the workspace's table (3-d)."""
    o = lay[k, 0]
    return buf[o:o + lay[k, 1] * lay[k, 2] * lay[k, 3]].reshape((lay[k, 1], lay[k, 2], lay[k, 3]))


@njit(cache=True, fastmath=_FM, error_model="numpy")
def _mm(A, B, C):  # pragma: no cover - compiled
    """C = A B: BLAS (np.dot into C) but for the tiniest products (loops)."""
    n, m = A.shape
    p = B.shape[1]
    if n * m * p < _GEMM_MIN:
        for i in range(n):
            for j in range(p):
                acc = 0.0
                for k in range(m):
                    acc += A[i, k] * B[k, j]
                C[i, j] = acc
    else:
        np.dot(A, B, C)


@njit(cache=True, fastmath=_FM, error_model="numpy")
def _chol(A, L, n, i, what):  # pragma: no cover - compiled
    """L Lᵀ = (A + Aᵀ)/2, L lower with its strict upper part zeroed (A may be L itself); what: for the error."""
    for j in range(n):
        acc = A[j, j]
        for t in range(j):
            acc -= L[j, t] * L[j, t]
        if not acc > 0.0:
            raise np.linalg.LinAlgError(what + " of stage " + str(i) + " is not positive definite")
        dj = np.sqrt(acc)
        inv = 1.0 / dj
        for r in range(j + 1, n):
            acc = 0.5 * (A[r, j] + A[j, r])
            for t in range(j):
                acc -= L[r, t] * L[j, t]
            L[r, j] = acc * inv
        L[j, j] = dj
        for r in range(j):
            L[r, j] = 0.0


@njit(cache=True, fastmath=_FM, error_model="numpy")
def _lower_solve(L, B, n, m):  # pragma: no cover - compiled
    """B[:n, :m] <- L^{-1} B (forward substitution by rows)."""
    for r in range(n):
        for t in range(r):
            lrt = L[r, t]
            for j in range(m):
                B[r, j] -= lrt * B[t, j]
        inv = 1.0 / L[r, r]
        for j in range(m):
            B[r, j] *= inv


@njit(cache=True, inline="always")
def _constraint_row(Ju, u_con, Jc, i, r):  # pragma: no cover - compiled
    """Row r of stage i's constraint Jacobian [C_x, C_w]: Ju's row u_con[r], else Jc's row r - len(u_con)."""
    n_u = u_con.shape[0]
    return Ju[i, u_con[r]] if r < n_u else Jc[i, r - n_u]


@njit(cache=True, inline="always")
def _costate(i, h, mu, nr, lam1, Ju, u_con, Jc, Aq, dt, out):  # pragma: no cover - compiled
    """out = dt h + C_xᵀ (-dt mu) + Axᵀ lam1 at stage i (Ax = [Aq; 0, I], the rows of C_x by
    :func:`_constraint_row`): the costate from the stationarity in x_i, h its gradient part (first nx
    entries), mu[:nr] the least-squares multipliers (out must not be lam1)."""
    nv, nx = Aq.shape[1], Aq.shape[2]
    for a in range(nx):
        out[a] = dt * h[a]
    for m in range(nr):
        cm = -dt * mu[m]
        row = _constraint_row(Ju, u_con, Jc, i, m)
        for a in range(nx):
            out[a] += cm * row[a]
    for r in range(nv):
        lr = lam1[r]
        if lr != 0.0:
            for a in range(nx):
                out[a] += lr * Aq[i, r, a]
    for r in range(nv, nx):
        out[r] += lam1[r]


@njit(cache=True, fastmath=_FM, error_model="numpy")
def _null_space(i, Ju, u_con, Jc, c, nx, basic, nonb, Binv, ZB, KB, Aw, Uc, Cr, pos, rscale, cnt,
                cmax):  # pragma: no cover - compiled
    """Stage i's constraint C_w w + C_x x + c = 0: Gauss-Jordan elimination of [C_w, I] with column pivoting.

    The rows of [C_x, C_w] are Ju's rows u_con (the passive torques) and Jc's (the contacts' Psi, then C's):
    :func:`_constraint_row`.

    Row k's pivot: with the columns scaled by their largest entries in C_w (``cmax``), among its entries
    of at least _PIVOT_TAU times its largest (threshold pivoting of the equilibrated C_wᵀ: the columns
    already chosen are zero in it), the one whose column has the fewest nonzeros in C_w (``cnt``), the
    largest of those on a tie; so |U[k, j]| / cmax_j <= |U[k, k]| / (_PIVOT_TAU cmax_k) in C_w[:, perm] =
    L [U_B, U_N]. The preference keeps the elimination sparse: a floating base's passive rows take a
    contact force (whose columns only they fill), the contact rows a joint of their own leg, and the
    eliminations skip the rows with a zero in the pivot's column (on a dense C_w of balanced columns it
    is partial pivoting). The forward pass leaves [U, L^{-1}] (only the lower L^{-1} is touched). The
    backward pass on the compacted [U_N, L^{-1}] leaves C_B^{-1} [C_N, I], C_B = C_w[:, basic]:
    ZB = -C_B^{-1} C_N, Binv = C_B^{-1}, and KB = -Binv [C_x, c] (BLAS). On the rows (basic; nonb),
    w = [KB (x, 1) + ZB s; s]. A pivot below _RANK_RTOL times its row's scale (its largest entry, or
    the largest entry eliminated from it, whichever is larger) is a rank deficiency.
    """
    nr = c.shape[1]
    nw = Ju.shape[2] - nx
    ns = nw - nr
    for r in range(nr):
        row = _constraint_row(Ju, u_con, Jc, i, r)
        s = 0.0
        for j in range(nw):
            a = row[nx + j]
            Aw[r, j] = a
            s = max(s, abs(a))
        for j in range(nr):
            Aw[r, nw + j] = 0.0
        Aw[r, nw + r] = 1.0
        rscale[r] = s
        for j in range(nx):
            Cr[r, j] = -row[j]
        Cr[r, nx] = -c[i, r]
    for j in range(nw):
        pos[j] = -1
        n = 0
        cj = 0.0
        for r in range(nr):
            a = abs(Aw[r, j])
            if a != 0.0:
                n += 1
            if a > cj:  # noqa: PLR1730 - comparisons, not max(): a NaN entry is skipped, never a pivot
                cj = a
        cnt[j] = n
        cmax[j] = 1.0 / cj if cj > 0.0 else 0.0  # (its inverse)
    for k in range(nr):
        am = 0.0
        sm = 0.0
        for j in range(nw):
            a = abs(Aw[k, j])
            if a > am:  # noqa: PLR1730 - a NaN entry is never a pivot: it propagates to the caller's checks
                am = a
            a *= cmax[j]
            if a > sm:  # noqa: PLR1730 - as above
                sm = a
        jm = 0
        bm = -1.0
        cm = nr + 1
        lim = _PIVOT_TAU * sm
        for j in range(nw):
            a = abs(Aw[k, j]) * cmax[j]
            if a >= lim and a > 0.0 and (cnt[j] < cm or (cnt[j] == cm and a > bm)):
                jm, bm, cm = j, a, cnt[j]
        if not am > _RANK_RTOL * rscale[k]:  # also a zero row, and NaN
            raise np.linalg.LinAlgError("C_w of stage " + str(i) + " is rank deficient (its constraint row "
                                        + str(k) + " depends on the rows before it)")
        pos[jm] = k
        basic[i, k] = jm
        inv = 1.0 / Aw[k, jm]
        W = nw + k + 1  # row k of L^{-1} is zero beyond k
        for r in range(k + 1, nr):
            a = Aw[r, jm]
            if a != 0.0:
                rscale[r] = max(rscale[r], abs(a))
                l = a * inv
                for t in range(W):
                    Aw[r, t] -= l * Aw[k, t]
                Aw[r, jm] = 0.0
    nl = 0
    for j in range(nw):
        if pos[j] < 0:
            nonb[i, nl] = j
            pos[j] = -1 - nl
            nl += 1
    W = ns + nr
    for k in range(nr):
        for l in range(ns):
            Uc[k, l] = Aw[k, nonb[i, l]]
        for j in range(nr):
            Uc[k, ns + j] = Aw[k, nw + j]
    for k in range(nr - 1, -1, -1):  # the columns chosen after k are already zero in row k
        jk = basic[i, k]
        inv = 1.0 / Aw[k, jk]
        for t in range(W):
            Uc[k, t] *= inv
        for r in range(k):
            a = Aw[r, jk]
            if a != 0.0:
                for t in range(W):
                    Uc[r, t] -= a * Uc[k, t]
    for k in range(nr):
        for l in range(ns):
            ZB[i, k, l] = -Uc[k, l]
        for j in range(nr):
            Binv[i, k, j] = Uc[k, ns + j]
    _mm(Binv[i], Cr, KB[i])


@njit(cache=True, fastmath=_FM, error_model="numpy")
def _least_squares(i, e, Ev, mu, ZB, basic, nonb, Lz, Binv, zt, tv):  # pragma: no cover - compiled
    """For a stationarity e in w: Ev = its projection on null(C_w), mu = (C_w C_wᵀ)^{-1} C_w e.

    With the basis Z = [ZB; I] (rows basic; nonb): Ev = Z (ZᵀZ)^{-1} Zᵀ e; then e - Ev = C_wᵀ mu
    exactly, so mu = C_B^{-T} (e - Ev)_B. The QP's Pnu e is -mu. (zt: scratch of ns.)
    """
    nr, ns = ZB.shape[1], ZB.shape[2]
    for l in range(ns):
        zt[l] = e[nonb[i, l]]
    for m in range(nr):
        em = e[basic[i, m]]
        for l in range(ns):
            zt[l] += ZB[i, m, l] * em
    for r in range(ns):  # (L Lᵀ)^{-1} zt
        acc = zt[r]
        for t in range(r):
            acc -= Lz[i, r, t] * zt[t]
        zt[r] = acc / Lz[i, r, r]
    for r in range(ns - 1, -1, -1):
        acc = zt[r]
        for t in range(r + 1, ns):
            acc -= Lz[i, t, r] * zt[t]
        zt[r] = acc / Lz[i, r, r]
    for l in range(ns):
        Ev[nonb[i, l]] = zt[l]
    for m in range(nr):
        acc = 0.0
        for l in range(ns):
            acc += ZB[i, m, l] * zt[l]
        j = basic[i, m]
        Ev[j] = acc
        tv[m] = e[j] - acc
    for a in range(nr):
        mu[a] = 0.0
    for m in range(nr):  # mu = Binvᵀ t
        tm = tv[m]
        for a in range(nr):
            mu[a] += Binv[i, m, a] * tm


@njit(cache=True, fastmath=_FM, error_model="numpy")
def _p_ap(P, X1, X2, nv, Mf, Pd_flat, Ad, dro, spr, spc, spv, spn):  # pragma: no cover - compiled
    """Mf = P Ap (Ap = X1[:nx]) by BLAS on Ap's dense rows (the floating base's q rows, the basic a's v rows:
    Ad, their indices dro) and by loops on its rows of at most _SPARSE_ROW nonzeros (a joint's q row
    [e_j, dt e_j], a free a's v row e_j: spr, spc, spv, spn); M's v rows into X2[nv:nx] (for Q_sx).
    Returns (the dense rows' count, the sparse rows' count); all rows dense: Mf = X2[:nx] = P Ap at once."""
    nx = P.shape[0]
    nd = 0
    nsp = 0
    for r in range(nx):
        n = 0
        for b in range(nx):
            n += X1[r, b] != 0.0
        if n > _SPARSE_ROW:
            dro[nd] = r
            for b in range(nx):
                Ad[nd, b] = X1[r, b]
            nd += 1
        else:
            n = 0
            for b in range(nx):
                v = X1[r, b]
                if v != 0.0:
                    spc[nsp, n] = b
                    spv[nsp, n] = v
                    n += 1
            spr[nsp] = r
            spn[nsp] = n
            nsp += 1
    if nsp == 0:
        _mm(P, X1[:nx], X2[:nx])
        for r in range(nx):
            for b in range(nx):
                Mf[r, b] = X2[r, b]
        return nd, nsp
    Pd = Pd_flat[:nx * nd].reshape((nx, nd))
    for a in range(nx):
        for t in range(nd):
            Pd[a, t] = P[a, dro[t]]
    _mm(Pd, Ad[:nd], Mf)
    for k in range(nsp):
        r = spr[k]
        for p in range(spn[k]):
            b = spc[k, p]
            v = spv[k, p]
            for a in range(nx):
                Mf[a, b] += P[a, r] * v
    for r in range(nv, nx):
        for b in range(nx):
            X2[r, b] = Mf[r, b]
    return nd, nsp


@njit(cache=True, fastmath=_FM, error_model="numpy")
def sqp_step(Dq, Dv, Dww, dww, diag_w, Wu, wu, diag_u, u_con, Ju, Jc, g, HT, gT, Aq, c, d0, d, dt, nv,
             dX, dW, lam, nu, E, ws, gr, gTr, wadd, Mb, bcols):  # pragma: no cover - compiled
    """The SQP step: fills the step (dX, dW), the QP multipliers (lam, nu) and the stationarity residual E
    (N, nw); returns |E|² (the KKT error's stationarity block).

    The Gauss-Newton Hessian enters by its factors, H_i = blkdiag(Dq_i, Dv, Dww) + Ju_iᵀ (Wu + diag(wadd_i))
    Ju_i + sum_b E_bᵀ Mb_ib E_b (``dww``, ``wu``: the diagonals, used when ``diag_w`` / ``diag_u``); ``Ju``
    (N, nu, nx + nw); ``wadd`` (N, nu) per-stage additions to the weights of Ju's rows (the barrier's
    Sigma of a torque limit; (0, nu): none), on rows that Wu already weighs; ``Mb`` (N, nb, 3, 3) positive
    semidefinite blocks in w on the columns ``bcols`` (nb, 3) (w indices, disjoint blocks: a friction
    cone's Gᵀ Sigma G on its contact's force; nb = 0: none). With a diagonal Dww a nonzero block and
    Dww's diagonal on its columns enter as 3 factor rows, L_bᵀ T_b (L_b L_bᵀ = Mb_ib + diag(dww_b), T_b the
    block's rows of T), in place of the columns' own weights (a zero block: the columns as without it).
    The dynamics' Jacobian in x_i by its q rows ``Aq`` (N, nv, nx) (its v rows are [0, I]). The stage
    constraints C_x x + C_w w + c = 0 (c (N, nr)) have as rows [C_x, C_w] Ju's rows ``u_con`` (the
    passive torques S̄ᵀ u) and then those of ``Jc`` (N, nr - len(u_con), nx + nw) (the contacts' Psi, then
    the general constraints C): Ju's rows u_con of G = Ju T vanish, so that with a diagonal Wu they add
    nothing to the condensed Hessian and gradient and are left out of the factor rows (they still enter
    the multipliers).
    ``ws`` = :func:`sqp_workspace` (N, nx, nw, nr, nu), allocated once. ``gr``, ``gTr``: the gradients
    of the KKT residual (E and the least-squares costates); g, gT themselves but with inequality rows,
    where the step's gradient carries the barrier's primal-dual terms and the residual's the
    Lagrangian's Gᵀ zeta (:mod:`.interior_point`). Raises
    ``np.linalg.LinAlgError`` if a stage's C_w is (numerically) rank deficient or a condensed Hessian
    Q_ss is not positive definite.

    * Null space (:func:`_null_space`): Gauss-Jordan elimination of [C_w, I] with column pivoting
      gives C_B^{-1}, the basis Z = [-C_B^{-1} C_N; I] and the particular solution [Kc, kc] =
      [-C_B^{-1} [C_x, c]; 0]: they are zero / the identity on the free rows, which the products
      skip. The step does not depend on the basis; the multipliers nu and the stationarity residual
      E are those of the least-squares formula (:func:`_least_squares`, through Zᵀ Z), as the
      reference's (C_w⁺ from the QR).
    * Condensed Hessian by its factor rows F (the weighted basic rows of [Kc, Z], the blocks' rows
      L_bᵀ T_b and the weighted rows of G = Ju T; rows of zero weight, in Wu or a diagonal Dww, are
      skipped), stacked under the dynamics so that Qxx = dt Hxx + Apᵀ P Ap - dt Qsxᵀ Qss^{-1} Qsx (the
      Riccati update itself, with Yc = Lq^{-1} Qsx), Qsx = Hsx + (B̃Z)ᵀ P Ap and Qss = Hss + dt (B̃Z)ᵀ P B̃Z
      are one BLAS product each (besides M = P Ap and P_vv B̃Z). With a diagonal Wu a row of G in x alone
      (a task term's: its Jw is zero) adds dt w J_xᵀ J_x to P on its nonzero columns instead, and from
      nx = _SPARSE_NX on the rows of Ap with at most _SPARSE_ROW nonzeros enter P Ap and Apᵀ P Ap by
      loops, the others by BLAS (:func:`_p_ap`).
    * One backward sweep: stage i's null space, its KKT-residual costate and its Riccati step; the
      rollout then needs neither Ap nor K: s = K dx + k = -Lq^{-T} Yc (dx, 1),
      dw = Kc dx + kc + Z s, dx_{i+1} = A dx + d + dt B̃ dw.
    * One backward pass for the QP's multipliers: nu_i by least squares on its stationarity in w_i
      (exact at its solution), and the costate lam_i from its stationarity in x_i, which equals the
      recursion's P_i dx_i + p_i: P is kept for two stages only (10 kB each for ANYmal, instead of N + 1).
    * P is not symmetrised (the reference averages it with its transpose; here it stays symmetric to
      rounding, and nothing relies on its symmetry).
    """
    fb, ib, lay = ws  # the arrays of the table of sqp_workspace, in its order
    basic = _v2(ib, lay, 0)
    nonb = _v2(ib, lay, 1)
    Binv = _v3(fb, lay, 2)
    ZB = _v3(fb, lay, 3)
    KB = _v3(fb, lay, 4)
    Lz = _v3(fb, lay, 5)
    Lq = _v3(fb, lay, 6)
    Yc = _v3(fb, lay, 7)
    Ps = _v3(fb, lay, 8)
    ps = _v2(fb, lay, 9)
    Aw = _v2(fb, lay, 10)
    Cr = _v2(fb, lay, 11)
    Uc = _v2(fb, lay, 12)
    pos = _v1(ib, lay, 13)
    rscale = _v1(fb, lay, 14)
    cnt = _v1(ib, lay, 15)
    cmax = _v1(fb, lay, 16)
    Jb = _v2(fb, lay, 17)
    Gk = _v2(fb, lay, 18)
    Gz = _v2(fb, lay, 19)
    X1 = _v2(fb, lay, 20)
    X2 = _v2(fb, lay, 21)
    Y1 = _v2(fb, lay, 22)
    Y1w = _v2(fb, lay, 23)
    Qsx = _v2(fb, lay, 24)
    Qss = _v2(fb, lay, 25)
    Pvv = _v2(fb, lay, 26)
    ueff = _v1(ib, lay, 27)
    ufac = _v1(ib, lay, 28)
    Wue_flat = _v1(fb, lay, 29)
    sv = _v1(fb, lay, 30)
    gcx = _v1(fb, lay, 31)
    lk = _v1(fb, lay, 32)
    lk2 = _v1(fb, lay, 33)
    qx = _v1(fb, lay, 34)
    zv = _v1(fb, lay, 35)
    gcs = _v1(fb, lay, 36)
    S = _v1(fb, lay, 37)
    ev = _v1(fb, lay, 38)
    Ev = _v1(fb, lay, 39)
    tv = _v1(fb, lay, 40)
    mu = _v1(fb, lay, 41)
    ru = _v1(fb, lay, 42)
    uv = _v1(fb, lay, 43)
    fv = _v1(fb, lay, 44)
    gix = _v1(ib, lay, 45)
    inblk = _v1(ib, lay, 46)
    Lb = _v2(fb, lay, 47)
    wst = _v1(fb, lay, 48)
    xoc = _v2(ib, lay, 49)
    xov = _v2(fb, lay, 50)
    xon = _v1(ib, lay, 51)
    xow = _v1(fb, lay, 52)
    Mf = _v2(fb, lay, 53)
    Pd_flat = _v1(fb, lay, 54)
    Ad = _v2(fb, lay, 55)
    dro = _v1(ib, lay, 56)
    spr = _v1(ib, lay, 57)
    spc = _v2(ib, lay, 58)
    spv = _v2(fb, lay, 59)
    spn = _v1(ib, lay, 60)
    N, nr = c.shape
    nx = Aq.shape[2]
    nw = Ju.shape[2] - nx
    nuj = Ju.shape[1]
    ns = nw - nr
    # the rows of Ju that carry a weight (a zero row of Wu contributes nothing to Gᵀ Wu G)
    nue = 0
    for u in range(nuj):
        keep = False
        if diag_u:
            keep = wu[u] != 0.0
        else:
            for v in range(nuj):
                if Wu[u, v] != 0.0:
                    keep = True
        if keep:
            ueff[nue] = u
            nue += 1
    Wue = Wue_flat[:nue * nue].reshape((nue, nue))
    nwa = wadd.shape[0] > 0
    nbk = Mb.shape[1]
    # the factor rows of G = Ju T: with a diagonal Wu, not the constraint's rows (G_c = 0 on null(C_w):
    # C_w, C_x hold them, and their f0 = Ju_c,w kc meets a zero row of Omega G): ufac[:nuf]
    nuf = 0
    for a in range(nue):
        skip = False
        if diag_u:
            for r in range(u_con.shape[0]):
                if u_con[r] == ueff[a]:
                    skip = True
        if not skip:
            ufac[nuf] = ueff[a]
            nuf += 1
    if not diag_u:
        for a in range(nue):
            for b in range(nue):
                Wue[a, b] = Wu[ueff[a], ueff[b]]
    else:
        for a in range(nue):
            wst[ueff[a]] = wu[ueff[a]]
    for a in range(nx):
        for b in range(nx):
            Ps[N & 1, a, b] = HT[a, b]
        ps[N & 1, a] = gT[a]
        lk[a] = gTr[a]
    for a in range(nv):
        for b in range(nv):
            Pvv[a, b] = HT[nv + a, nv + b]
    sq = 0.0
    for i in range(N - 1, -1, -1):
        # ---- null space of C_w
        if nr > 0:
            _null_space(i, Ju, u_con, Jc, c, nx, basic, nonb, Binv, ZB, KB, Aw, Uc, Cr, pos, rscale, cnt, cmax)
        else:
            for j in range(nw):
                nonb[i, j] = j
                pos[j] = -1 - j
        _mm(ZB[i].T, ZB[i], Lz[i])  # Zᵀ Z = I + ZBᵀ ZB
        for a in range(ns):
            Lz[i, a, a] += 1.0
        _chol(Lz[i], Lz[i], ns, i, "Z^T Z of the null-space basis")
        # ---- KKT residual of the iterate: the least-squares costates
        for j in range(nw):
            ev[j] = gr[i, nx + j]
        for j in range(nv):
            ev[j] += lk[nv + j]
        _least_squares(i, ev, Ev, mu, ZB, basic, nonb, Lz, Binv, S, tv)
        for j in range(nw):
            E[i, j] = Ev[j]
            sq += Ev[j] * Ev[j]
        _costate(i, gr[i], mu, nr, lk, Ju, u_con, Jc, Aq, dt, lk2)
        for a in range(nx):
            lk[a] = lk2[a]
        # ---- condensation: the factor rows F of the Hessian in (x, s), stacked under the dynamics
        if nwa:  # the stage's weights of Ju's rows
            if diag_u:
                for a in range(nue):
                    wst[ueff[a]] = wu[ueff[a]] + wadd[i, ueff[a]]
            else:
                for a in range(nue):
                    Wue[a, a] = Wu[ueff[a], ueff[a]] + wadd[i, ueff[a]]
        for j in range(nw):
            inblk[j] = 0
        if diag_w:  # the columns of the nonzero blocks: their weights enter the blocks' factor rows
            for q in range(nbk):
                if Mb[i, q, 0, 0] != 0.0 or Mb[i, q, 1, 1] != 0.0 or Mb[i, q, 2, 2] != 0.0:
                    for t in range(3):
                        inblk[bcols[q, t]] = 1
        ng = 0  # the factor rows of G whose Jw (on the basic columns) is not zero: the task rows in x alone,
        for a in range(nuf):  # the barrier's rows of an inactive contact's force have a zero one
            u = ufac[a]
            nzj = False
            for m in range(nr):
                v = Ju[i, u, nx + basic[i, m]]
                Jb[ng, m] = v
                nzj = nzj or v != 0.0
            gix[a] = ng if nzj else -1
            ng += nzj
        _mm(Jb[:ng], KB[i], Gk[:ng])  # Jw [Kc, kc]
        _mm(Jb[:ng], ZB[i], Gz[:ng])  # Jw Z - Jw_N
        for a in range(nx):  # gradient [g_x + Kcᵀ g_w; Zᵀ g_w] + Fᵀ Omega f0 (the basic rows' terms with F's)
            gcx[a] = g[i, a]
        for l in range(ns):
            gcs[l] = g[i, nx + nonb[i, l]]
        nF = 0
        if diag_w:  # the basic rows of [Kc, Z] with a weight (the free rows add diag(d_N) to Hss)
            for m in range(nr):
                w = 0.0 if inblk[basic[i, m]] else dww[basic[i, m]]
                cf = g[i, nx + basic[i, m]] + w * KB[i, m, nx]  # the linear term and f0 (Omega F)
                if w != 0.0:
                    row = nx + nF
                    nzr = False
                    for a in range(nx):
                        v = KB[i, m, a]
                        X1[row, a] = dt * v
                        X2[row, a] = w * v
                        gcx[a] += cf * v
                        nzr = nzr or v != 0.0
                    row = nv + nF
                    for l in range(ns):
                        v = ZB[i, m, l]
                        Y1[row, l] = v
                        Y1w[nF, l] = w * v
                        gcs[l] += cf * v
                        nzr = nzr or v != 0.0
                    fv[nF] = 0.0  # done
                    nF += nzr  # a zero row (an inactive contact's force, held at zero) adds nothing
                else:
                    for a in range(nx):
                        gcx[a] += cf * KB[i, m, a]
                    for l in range(ns):
                        gcs[l] += cf * ZB[i, m, l]
        else:  # all rows of [Kc, Z], weighted by Dww
            for m in range(nr):
                gm = g[i, nx + basic[i, m]]
                for a in range(nx):
                    gcx[a] += KB[i, m, a] * gm
                for l in range(ns):
                    gcs[l] += ZB[i, m, l] * gm
            for j in range(nw):
                m = pos[j]
                if m >= 0:
                    for a in range(nx):
                        X1[nx + j, a] = KB[i, m, a]
                    for l in range(ns):
                        Y1[nv + j, l] = ZB[i, m, l]
                    fv[j] = KB[i, m, nx]
                else:
                    for a in range(nx):
                        X1[nx + j, a] = 0.0
                    for l in range(ns):
                        Y1[nv + j, l] = 0.0
                    Y1[nv + j, -1 - m] = 1.0
                    fv[j] = 0.0
            _mm(Dww, X1[nx:nx + nw], X2[nx:nx + nw])
            _mm(Dww, Y1[nv:nv + nw], Y1w[:nw])
            for j in range(nw):
                for a in range(nx):
                    X1[nx + j, a] *= dt
            nF = nw
        for q in range(nbk):  # the blocks' factor rows L_bᵀ T_b (unit weight; f0 = L_bᵀ kc_b)
            if not (Mb[i, q, 0, 0] != 0.0 or Mb[i, q, 1, 1] != 0.0 or Mb[i, q, 2, 2] != 0.0):
                continue
            for a in range(3):
                for b in range(3):
                    Lb[a, b] = Mb[i, q, a, b]
                if diag_w:
                    Lb[a, a] += dww[bcols[q, a]]
            for a in range(3):  # Cholesky in place (lower, from the lower part); a zero pivot: a zero column
                acc = Lb[a, a]
                for t in range(a):
                    acc -= Lb[a, t] * Lb[a, t]
                dd = np.sqrt(acc) if acc > 0.0 else 0.0
                Lb[a, a] = dd
                for b in range(a + 1, 3):
                    acc = Lb[b, a]
                    for t in range(a):
                        acc -= Lb[b, t] * Lb[a, t]
                    Lb[b, a] = acc / dd if dd > 0.0 else 0.0
            for r in range(3):
                row = nx + nF
                yr = nv + nF
                for b in range(nx):
                    X2[row, b] = 0.0
                for l in range(ns):
                    Y1[yr, l] = 0.0
                f0 = 0.0
                for t in range(r, 3):
                    lt = Lb[t, r]
                    if lt != 0.0:
                        m = pos[bcols[q, t]]
                        if m >= 0:
                            for b in range(nx):
                                X2[row, b] += lt * KB[i, m, b]
                            for l in range(ns):
                                Y1[yr, l] += lt * ZB[i, m, l]
                            f0 += lt * KB[i, m, nx]
                        else:
                            Y1[yr, -1 - m] += lt
                nzr = False
                for b in range(nx):
                    v = X2[row, b]
                    X1[row, b] = dt * v
                    nzr = nzr or v != 0.0
                for l in range(ns):
                    v = Y1[yr, l]
                    Y1w[nF, l] = v
                    nzr = nzr or v != 0.0
                fv[nF] = f0
                nF += nzr
        base = nF  # the rows of G = Ju T
        nxo = 0  # those in x alone (a task term's, Jw = 0), with a diagonal Wu: w J_xᵀ J_x added to P's Hxx directly
        for a in range(nuf):
            u = ufac[a]
            row = nx + nF
            ga = gix[a]
            if ga < 0:  # Jw = 0 on the basic columns: the row is Ju's own (J_x; J_w on the free columns)
                xonly = diag_u
                for l in range(ns):
                    v = Ju[i, u, nx + nonb[i, l]]
                    S[l] = v
                    xonly = xonly and v == 0.0
                if xonly:  # its sparse J_x (f0 = 0: no gradient term)
                    n = 0
                    for b in range(nx):
                        v = Ju[i, u, b]
                        if v != 0.0:
                            xoc[nxo, n] = b
                            xov[nxo, n] = v
                            n += 1
                    xon[nxo] = n
                    xow[nxo] = dt * wst[u]
                    nxo += n > 0
                    continue
                for b in range(nx):
                    qx[b] = Ju[i, u, b]
                f0 = 0.0
            else:
                for b in range(nx):
                    qx[b] = Ju[i, u, b] + Gk[ga, b]
                for l in range(ns):
                    S[l] = Ju[i, u, nx + nonb[i, l]] + Gz[ga, l]
                f0 = Gk[ga, nx]
            if diag_u:
                w = wst[u]
                cf = w * f0
                nzr = False
                for b in range(nx):
                    v = qx[b]
                    X1[row, b] = dt * v
                    X2[row, b] = w * v
                    gcx[b] += cf * v
                    nzr = nzr or v != 0.0
                for l in range(ns):
                    v = S[l]
                    Y1[nv + nF, l] = v
                    Y1w[nF, l] = w * v
                    gcs[l] += cf * v
                    nzr = nzr or v != 0.0
                fv[nF] = 0.0  # done
                nF += nzr  # a zero row (a barrier row of an inactive contact) adds nothing
                continue
            else:
                for b in range(nx):
                    X1[row, b] = qx[b]
                for l in range(ns):
                    Y1[nv + nF, l] = S[l]
            fv[nF] = f0  # Jw kc
            nF += 1
        if not diag_u and nuf > 0:
            _mm(Wue, X1[nx + base:nx + nF], X2[nx + base:nx + nF])
            _mm(Wue, Y1[nv + base:nv + nF], Y1w[base:nF])
            for rho in range(base, nF):
                for b in range(nx):
                    X1[nx + rho, b] *= dt
        for rho in range(nF):  # Fᵀ Omega f0 = sum_rho f0_rho (Omega F)_rho
            cf = fv[rho]
            if cf != 0.0:
                for b in range(nx):
                    gcx[b] += cf * X2[nx + rho, b]
                for l in range(ns):
                    gcs[l] += cf * Y1w[rho, l]
        # ---- condensed dynamics: Ap = A + B Kc, sv = P (d + B kc) + p, Za = B̃ Z (a moves v), dt Za
        for r in range(nv):
            for b in range(nx):
                X1[r, b] = Aq[i, r, b]
                X1[nv + r, b] = 0.0
            X1[nv + r, nv + r] = 1.0
        for r in range(nx):
            sv[r] = d[i, r]  # dp, for now
        for j in range(nv):
            m = pos[j]
            row = nv + nF + j
            if m >= 0:
                for b in range(nx):
                    X1[nv + j, b] += dt * KB[i, m, b]
                sv[nv + j] += dt * KB[i, m, nx]
                for l in range(ns):
                    v = ZB[i, m, l]
                    Y1[j, l] = v
                    Y1[row, l] = dt * v
            else:
                for l in range(ns):
                    Y1[j, l] = 0.0
                    Y1[row, l] = 0.0
                Y1[j, -1 - m] = 1.0
                Y1[row, -1 - m] = dt
        for r in range(nx):
            acc = ps[(i + 1) & 1, r]
            for b in range(nx):
                acc += Ps[(i + 1) & 1, r, b] * sv[b]
            qx[r] = acc
        for r in range(nx):
            sv[r] = qx[r]
        # ---- Riccati
        # M = P Ap (M's rows into X2[:nx]; from _SPARSE_NX on by Ap's dense rows, :func:`_p_ap`)
        Pn = Ps[(i + 1) & 1]
        if nx < _SPARSE_NX:
            _mm(Pn, X1[:nx], X2[:nx])
            nd, nsp = nx, 0
        else:
            nd, nsp = _p_ap(Pn, X1, X2, nv, Mf, Pd_flat, Ad, dro, spr, spc, spv, spn)
        _mm(Y1[:nv + nF].T, X2[nv:nx + nF], Qsx)  # Zaᵀ (P Ap)_v + Hsx
        _mm(Pvv, Y1[:nv], Y1w[nF:nF + nv])  # P_vv Za
        _mm(Y1[nv:2 * nv + nF].T, Y1w[:nF + nv], Qss)  # Hss (- the free rows' weights) + dt Zaᵀ P_vv Za
        if diag_w:
            for l in range(ns):
                if not inblk[nonb[i, l]]:
                    Qss[l, l] += dww[nonb[i, l]]
        for b in range(nx):
            qx[b] = dt * gcx[b]
        for r in range(nx):
            sr = sv[r]
            for b in range(nx):
                qx[b] += X1[r, b] * sr
        for l in range(ns):
            for b in range(nx):
                Yc[i, l, b] = Qsx[l, b]
            Yc[i, l, nx] = gcs[l]
        for j in range(nv):
            sj = sv[nv + j]
            for l in range(ns):
                gcs[l] = Y1[j, l] * sj
            for l in range(ns):
                Yc[i, l, nx] += gcs[l]
        _chol(Qss, Lq[i], ns, i, "the condensed Hessian Q_ss")
        _lower_solve(Lq[i], Yc[i], ns, nx + 1)
        # P = Qxx + dt Qsxᵀ K = Apᵀ P Ap + dt Hxx - dt Yxᵀ Yx (Yx = Yc's first nx columns): one product,
        # Yx's rows stacked under F
        row = nx + nF
        for l in range(ns):
            yl = Yc[i, l, nx]
            for b in range(nx):
                v = Yc[i, l, b]
                X1[row + l, b] = -dt * v
                X2[row + l, b] = v
                qx[b] -= dt * yl * v
        Pi = Ps[i & 1]  # P_i (P_{i+1} read above: two buffers)
        top = nx - nd  # Ap's dense rows and theirs of M just above the factor rows (Ap, M_v read above)
        if nsp > 0:
            for t in range(nd):
                r = dro[t]
                for b in range(nx):
                    X1[top + t, b] = Ad[t, b]
                    X2[top + t, b] = Mf[r, b]
        # Apᵀ P Ap + dt (Hxx - Dxx - the rows in x alone) - dt Yxᵀ Yx, Ap's sparse rows apart
        _mm(X1[top:row + ns].T, X2[top:row + ns], Pi)
        for k in range(nsp):  # + Ap_rᵀ M_r of Ap's sparse rows
            r = spr[k]
            for p in range(spn[k]):
                b = spc[k, p]
                v = spv[k, p]
                for a in range(nx):
                    Pi[b, a] += v * Mf[r, a]
        for k in range(nxo):  # + dt w J_xᵀ J_x of the rows in x alone
            n = xon[k]
            for p in range(n):
                cv = xow[k] * xov[k, p]
                ap = xoc[k, p]
                for t in range(n):
                    Pi[ap, xoc[k, t]] += cv * xov[k, t]
        for a in range(nv):  # + dt Dxx, Dxx = blkdiag(Dq, Dv)
            for b in range(nv):
                Pi[a, b] += dt * Dq[i, a, b]
                Pi[nv + a, nv + b] += dt * Dv[a, b]
        for a in range(nx):
            ps[i & 1, a] = qx[a]
        for a in range(nv):
            for b in range(nv):
                Pvv[a, b] = Pi[nv + a, nv + b]
    # ---- forward rollout: s = K dx + k = -Lq^{-T} Yc (dx, 1), w = Kc dx + kc + Z s, dx' = A dx + d + dt B̃ w
    for a in range(nx):
        dX[0, a] = d0[a]
    for i in range(N):
        for l in range(ns):
            acc = Yc[i, l, nx]
            for b in range(nx):
                acc += Yc[i, l, b] * dX[i, b]
            S[l] = acc
        for r in range(ns - 1, -1, -1):
            acc = S[r]
            for t in range(r + 1, ns):
                acc -= Lq[i, t, r] * S[t]
            S[r] = acc / Lq[i, r, r]
        for m in range(nr):
            acc = KB[i, m, nx]
            for b in range(nx):
                acc += KB[i, m, b] * dX[i, b]
            for l in range(ns):
                acc -= ZB[i, m, l] * S[l]
            dW[i, basic[i, m]] = acc
        for l in range(ns):
            dW[i, nonb[i, l]] = -S[l]
        for r in range(nv):
            acc = d[i, r]
            for b in range(nx):
                acc += Aq[i, r, b] * dX[i, b]
            dX[i + 1, r] = acc
        for j in range(nv):
            dX[i + 1, nv + j] = d[i, nv + j] + dX[i, nv + j] + dt * dW[i, j]
    # ---- costates and the QP's stage multipliers, backwards (the recursion kept only two P): the QP's
    # stationarity in w_i, e_i = g_w + (H dz)_w + B̃ᵀ lam_{i+1} = C_wᵀ mu (exact at its solution), gives
    # nu_i = -dt mu by least squares; its stationarity in x_i the costate (= P_i dx_i + p_i)
    # lam_i = dt (g_x + (H dz)_x) + C_xᵀ nu_i + Axᵀ lam_{i+1}, H = blkdiag(Dq, Dv, Dww) + Juᵀ Wu Ju (+ the blocks)
    for r in range(nx):
        acc = gT[r]
        for b in range(nx):
            acc += HT[r, b] * dX[N, b]
        lam[N, r] = acc
    for i in range(N - 1, -1, -1):
        for b in range(nx):
            zv[b] = dX[i, b]
        for j in range(nw):
            zv[nx + j] = dW[i, j]
        for a in range(nue):
            u = ueff[a]
            acc = 0.0
            for b in range(nx + nw):
                acc += Ju[i, u, b] * zv[b]
            ru[a] = acc
        if diag_u:
            for a in range(nue):
                uv[a] = (wu[ueff[a]] + wadd[i, ueff[a]] if nwa else wu[ueff[a]]) * ru[a]
        else:
            if nwa:
                for a in range(nue):
                    Wue[a, a] = Wu[ueff[a], ueff[a]] + wadd[i, ueff[a]]
            for a in range(nue):
                acc = 0.0
                for b in range(nue):
                    acc += Wue[a, b] * ru[b]
                uv[a] = acc
        if diag_w:
            for j in range(nw):
                ev[j] = g[i, nx + j] + dww[j] * dW[i, j]
        else:
            for j in range(nw):
                acc = g[i, nx + j]
                for k in range(nw):
                    acc += Dww[j, k] * dW[i, k]
                ev[j] = acc
        for q in range(nbk):  # + the blocks' Mb dw
            for a in range(3):
                acc = 0.0
                for b in range(3):
                    acc += Mb[i, q, a, b] * dW[i, bcols[q, b]]
                ev[bcols[q, a]] += acc
        for a in range(nv):  # g_x + blkdiag(Dq, Dv) dx
            acc, acc2 = g[i, a], g[i, nv + a]
            for b in range(nv):
                acc += Dq[i, a, b] * dX[i, b]
                acc2 += Dv[a, b] * dX[i, nv + b]
            qx[a], qx[nv + a] = acc, acc2
        for a in range(nue):  # + Juᵀ Wu Ju dz
            ca = uv[a]
            row = Ju[i, ueff[a]]
            for b in range(nx):
                qx[b] += ca * row[b]
            for j in range(nw):
                ev[j] += ca * row[nx + j]
        for j in range(nv):
            ev[j] += lam[i + 1, nv + j]
        _least_squares(i, ev, Ev, mu, ZB, basic, nonb, Lz, Binv, S, tv)
        for m in range(nr):
            nu[i, m] = -dt * mu[m]
        _costate(i, qx, mu, nr, lam[i + 1], Ju, u_con, Jc, Aq, dt, lam[i])
    return sq
