"""Matrix-free GMRES with a fixed number of iterations (Saad & Schultz)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numba import njit

#: Krylov bases and Hessenberg storage kept between calls, by shape (C/GMRES calls GMRES with the
#: same sizes at every update: for ANYmal a 3 MB basis)
_WORK: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}


def _workspace(kmax: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    work = _WORK.get((kmax, n))
    if work is None:
        if len(_WORK) > 8:
            _WORK.clear()
        work = _WORK[(kmax, n)] = (np.empty((kmax + 1, n)), np.empty((kmax, kmax)))
    return work


@njit(cache=True)
def _arnoldi_step(V, k, w, R, cs, sn, g, beta):  # pragma: no cover - compiled
    """Orthogonalise w = A v_k against v_0..v_k (classical Gram-Schmidt, a second pass when
    cancellation is detected), rotate the new Hessenberg column by the previous Givens rotations,
    make the next rotation and update the residual vector g. Column k goes to R[k, :k + 1].

    Returns (h_{k+1,k}, ok): ok is False on a zero column (nothing stored).
    """
    Vk = V[:k + 1]
    h = Vk @ w
    w -= h @ Vk
    hn2 = w @ w
    if hn2 < 0.25 * (h @ h + hn2):  # cancellation: reorthogonalise once
        h2 = Vk @ w
        w -= h2 @ Vk
        h += h2
        hn2 = w @ w
    hn = math.sqrt(hn2)
    for j in range(k):
        a, c = h[j], h[j + 1]
        h[j] = cs[j] * a + sn[j] * c
        h[j + 1] = -sn[j] * a + cs[j] * c
    r = math.hypot(h[k], hn)
    if r == 0.0:
        return hn, False
    c_k, s_k = h[k] / r, hn / r
    cs[k], sn[k] = c_k, s_k
    h[k] = r
    R[k, :k + 1] = h
    g[k + 1] = -s_k * g[k]
    g[k] = c_k * g[k]
    if hn > 1e-14 * beta:
        V[k + 1] = w / hn
    return hn, True


@njit(cache=True)
def _solution(x0, V, R, g, m):  # pragma: no cover - compiled
    """x0 + V_mᵀ y with R y = g (back substitution; R stored by columns as rows)."""
    y = np.empty(m)
    for i in range(m - 1, -1, -1):
        s = g[i]
        for j in range(i + 1, m):
            s -= R[j, i] * y[j]
        y[i] = s / R[i, i]
    return x0 + y @ V[:m]


def gmres(matvec: Callable[[np.ndarray], np.ndarray], b: np.ndarray, x0: np.ndarray, kmax: int,
          r0: np.ndarray | None = None) -> tuple[np.ndarray, float, int]:
    """Minimise |b - A x| over x0 + Krylov(A, r0) of dimension at most ``kmax``.

    ``matvec(w)`` returns ``A w``; ``r0`` may be passed when ``b - A x0`` is known.
    Arnoldi with classical Gram-Schmidt (one matrix product each way, a second
    pass when cancellation is detected); the small Hessenberg least-squares
    problem is reduced by Givens rotations. Each iteration's algebra is one
    compiled call (``_arnoldi_step``): with kmax = 400 the rotations alone were
    ~80k Python-level operations per solve. Stops early on a (happy) breakdown.
    Returns ``(x, |b - A x|, iterations)``.
    """
    if r0 is None:
        r0 = b - matvec(x0)
    r0 = np.ascontiguousarray(r0, dtype=float)
    beta = math.sqrt(float(r0 @ r0))
    if beta == 0.0 or not math.isfinite(beta):
        return x0, beta, 0
    # R: column k of the rotated (upper-triangular) Hessenberg matrix in row k (only j <= k is read)
    V, R = _workspace(kmax, b.size)
    V[0] = r0 / beta
    cs = np.empty(kmax)
    sn = np.empty(kmax)
    g = np.zeros(kmax + 1)
    g[0] = beta
    m = 0
    for k in range(kmax):
        w = np.array(matvec(V[k]), dtype=float)
        hn, ok = _arnoldi_step(V, k, w, R, cs, sn, g, beta)
        if not ok:
            break
        m = k + 1
        if not hn > 1e-14 * beta:  # happy breakdown (or NaN)
            break
    if m == 0:
        return x0, beta, 0
    x = _solution(np.ascontiguousarray(x0, dtype=float), V, R, g, m)
    return x, abs(float(g[m])), m
