"""The compiled cost assembly (:mod:`idmpc.solver.newton.assembly`) against plain numpy sums of its formulas."""

import numpy as np
import pytest

from idmpc.solver.newton.assembly import fused_change, fused_gradient

NQ, NV, NF, K = 3, 3, 6, 5
NZ = 3 * NV + NF
DIMS = (NQ, NV, NV, NV, NF)  # q, v, a, u, f


def tables(rng, kinds):
    """Weight tables as the solver builds them: W (5, n, n) zero-padded, diagonals, flags (present, diagonal);
    kinds[k] in (None, "diag", "full")."""
    n = max(DIMS)
    W, w, flags = np.zeros((5, n, n)), np.zeros((5, n)), np.zeros((5, 2), dtype=np.int64)
    for k, (kind, nk) in enumerate(zip(kinds, DIMS)):
        if kind is None:
            continue
        if kind == "diag":
            Wk = np.diag(rng.uniform(0.5, 2.0, nk))
        else:
            B = rng.standard_normal((nk, nk))
            Wk = B @ B.T + nk * np.eye(nk)
        W[k, :nk, :nk] = Wk
        w[k, :nk] = np.diag(Wk)
        flags[k] = (1, kind == "diag")
    return W, w, flags


def reference(X, A, U, F, Ju, W, flags, offs):
    """(g, value) by numpy: y_k per variable, W y - c, u's gradient through Juᵀ."""
    g, val = np.zeros((K, NZ)), 0.0
    cols = (slice(0, NV), slice(NV, 2 * NV), slice(2 * NV, 3 * NV), None, slice(3 * NV, NZ))
    for i in range(K):
        ys = (X[i, :NQ], X[i, NQ:], A[i], U[i], F[i])
        for k, (y, col) in enumerate(zip(ys, cols)):
            if not flags[k, 0]:
                continue
            n = DIMS[k]
            gk = W[k, :n, :n] @ y - offs[i, k, :n]
            val += 0.5 * y @ W[k, :n, :n] @ y - y @ offs[i, k, :n]
            if col is None:
                g[i] += Ju[i].T @ gk
            else:
                g[i, col] += gk
    return g, val


def change(X0, A0, U0, F0, X1, A1, U1, F1, W, flags, offs):
    out = 0.0
    for i in range(K):
        for k, (y0, y1) in enumerate(zip((X0[i, :NQ], X0[i, NQ:], A0[i], U0[i], F0[i]),
                                         (X1[i, :NQ], X1[i, NQ:], A1[i], U1[i], F1[i]))):
            if flags[k, 0]:
                n = DIMS[k]
                Wk, c = W[k, :n, :n], offs[i, k, :n]
                out += (0.5 * y1 @ Wk @ y1 - y1 @ c) - (0.5 * y0 @ Wk @ y0 - y0 @ c)
    return out


def point(rng):
    return (rng.standard_normal((K + 1, NQ + NV)), rng.standard_normal((K, NV)), rng.standard_normal((K, NV)),
            rng.standard_normal((K, NF)))


@pytest.mark.parametrize("kinds", [("diag",) * 5, ("full",) * 5, ("diag", "full", None, "diag", "full"),
                                   (None, "diag", "diag", "full", None), (None,) * 5],
                         ids=["diagonal", "full", "mixed", "full-torque", "none"])
def test_fused_gradient_and_change_match_numpy(kinds, rng):
    W, w, flags = tables(rng, kinds)
    offs = rng.standard_normal((K, 5, max(DIMS)))
    X, A, U, F = point(rng)
    Ju = rng.standard_normal((K, NV, NZ))
    g = np.full((K, NZ), np.nan)  # every entry is written
    val = fused_gradient(X, A, U, F, Ju, W, w, flags, offs, NQ, NV, g)
    g_ref, val_ref = reference(X, A, U, F, Ju, W, flags, offs)
    np.testing.assert_allclose(g, g_ref, rtol=1e-12, atol=1e-12)
    assert val == pytest.approx(val_ref, rel=1e-12, abs=1e-12)
    X1, A1, U1, F1 = point(rng)
    dJ = fused_change(X, A, U, F, X1, A1, U1, F1, W, w, flags, offs, NQ)
    assert dJ == pytest.approx(change(X, A, U, F, X1, A1, U1, F1, W, flags, offs), rel=1e-11, abs=1e-11)
