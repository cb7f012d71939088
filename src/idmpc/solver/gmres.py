"""Matrix-free GMRES with a fixed number of iterations (Saad & Schultz)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np


def gmres(matvec: Callable[[np.ndarray], np.ndarray], b: np.ndarray, x0: np.ndarray, kmax: int,
          r0: np.ndarray | None = None) -> tuple[np.ndarray, float, int]:
    """Minimise |b - A x| over x0 + Krylov(A, r0) of dimension at most ``kmax``.

    ``matvec(w)`` returns ``A w``; ``r0`` may be passed when ``b - A x0`` is known.
    Arnoldi with classical Gram-Schmidt (one matrix product each way, a second
    pass when cancellation is detected). The small Hessenberg least-squares
    problem is reduced by Givens rotations on Python floats, which costs less
    than any numpy call at these sizes. Stops early on a (happy) breakdown.
    Returns ``(x, |b - A x|, iterations)``.
    """
    if r0 is None:
        r0 = b - matvec(x0)
    beta = math.sqrt(float(r0 @ r0))
    if beta == 0.0 or not math.isfinite(beta):
        return x0, beta, 0
    V = np.empty((kmax + 1, b.size))
    V[0] = r0 / beta
    R: list[list[float]] = []  # columns of the rotated (upper-triangular) Hessenberg matrix
    cs: list[float] = []
    sn: list[float] = []
    g = [beta]
    m = 0
    for k in range(kmax):
        w = matvec(V[k])
        Vk = V[:k + 1]
        h = Vk @ w
        w -= h @ Vk
        hn = math.sqrt(float(w @ w))
        col = h.tolist()
        h2sum = sum(x * x for x in col)
        if hn * hn < 0.25 * (h2sum + hn * hn):  # cancellation: reorthogonalise once
            h2 = Vk @ w
            w -= h2 @ Vk
            col = [a + c for a, c in zip(col, h2.tolist())]
            hn = math.sqrt(float(w @ w))
        for j in range(k):
            a, c = col[j], col[j + 1]
            col[j] = cs[j] * a + sn[j] * c
            col[j + 1] = -sn[j] * a + cs[j] * c
        r = math.hypot(col[k], hn)
        if r == 0.0:
            break
        c_k, s_k = col[k] / r, hn / r
        cs.append(c_k)
        sn.append(s_k)
        col[k] = r
        R.append(col)
        g.append(-s_k * g[k])
        g[k] = c_k * g[k]
        m = k + 1
        if hn <= 1e-14 * beta:
            break
        V[k + 1] = w / hn
    if m == 0:
        return x0, beta, 0
    y = [0.0] * m
    for i in range(m - 1, -1, -1):
        s = g[i]
        for j in range(i + 1, m):
            s -= R[j][i] * y[j]
        y[i] = s / R[i][i]
    return x0 + np.asarray(y) @ V[:m], abs(g[m]), m
