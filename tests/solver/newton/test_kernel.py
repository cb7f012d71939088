"""The compiled step sqp_step (null space from C_w inside the kernel) against the numpy reference.

The reference is condense / riccati_step / kkt_residual of solver/newton/kkt.py (QR of C_wᵀ, numpy);
the problems are random but well posed (positive weights, full-rank C_w with nr < nw), in the shapes
of the 4-link arm and of a floating base in contact.
"""

from dataclasses import replace

import numpy as np
import pytest

from idmpc.solver.newton import KKTBlocks, condense, kkt_residual, riccati_step
from idmpc.solver.newton.kernel import NO_TERMS, sqp_step, sqp_workspace

RTOL = 1e-9


def _spd(rng, n, scale=1.0, floor=0.1):
    A = rng.standard_normal((n, n))
    return scale * (0.2 * A @ A.T / n + floor * np.eye(n))


def _blocks(rng, N, nv, nf, nr, dtau=0.01, diag=True, zero_wu=0, zero_dw=0, joints=0):
    """Random KKTBlocks: stage weights by their factors, the dynamics' v rows [0, I] (a moves v); ``joints``:
    the last q rows those of joints on a vector space, [e_j, dtau e_j] (sparse rows of A)."""
    nx, nw = 2 * nv, nv + nf
    nz = nx + nw
    Dq, Dv = np.stack([_spd(rng, nv) for _ in range(N)]), _spd(rng, nv)  # Dxx_i = blkdiag(Dq_i, Dv)
    if diag:
        Dww = np.diag(rng.uniform(0.01, 0.2, nw))
        Wu = np.diag(rng.uniform(0.5, 1.5, nv))
    else:
        Dww = _spd(rng, nw, 0.1)
        Wu = _spd(rng, nv)
    if zero_wu:  # e.g. a floating base's passive rows: no torque weight
        Wu[:zero_wu, :] = 0.0
        Wu[:, :zero_wu] = 0.0
    if zero_dw:  # some w without their own weight (the torque rows still weigh them)
        Dww[-zero_dw:, :] = 0.0
        Dww[:, -zero_dw:] = 0.0
    Ax = np.zeros((N, nx, nx))
    Ax[:, :nv, :nv] = np.eye(nv) + 0.01 * rng.standard_normal((N, nv, nv))
    Ax[:, :nv, nv:] = dtau * np.eye(nv) + 0.001 * rng.standard_normal((N, nv, nv))
    Ax[:, nv:, nv:] = np.eye(nv)
    for j in range(nv - joints, nv):
        Ax[:, j, :] = 0.0
        Ax[:, j, j], Ax[:, j, nv + j] = 1.0, dtau
    Cw = rng.standard_normal((N, nr, nw))
    g, HT, gT = rng.standard_normal((N, nz)), _spd(rng, nx), rng.standard_normal(nx)
    Cx = rng.standard_normal((N, nr, nx))
    return KKTBlocks(
        t=0.0, dtau=dtau, Dq=Dq, Dv=Dv, Dww=Dww, Wu=Wu, g=g, HT=HT, gT=gT, Aq=np.ascontiguousarray(Ax[:, :nv]),
        Jc=np.concatenate([Cx, Cw], axis=2), u_con=np.zeros(0, dtype=np.int64), c=rng.standard_normal((N, nr)),
        d0=0.1 * rng.standard_normal(nx), d=0.1 * rng.standard_normal((N, nx)), Ju=rng.standard_normal((N, nv, nz)),
        u=np.zeros((N, nv)), cost=0.0)


def _reference(b):
    cd = condense(b.H, b.g, b.Cx, b.Cw, b.c)
    st = riccati_step(b, cd)
    r, _ = kkt_residual(b, cd)
    N, _nr, nw = b.Cw.shape
    E = r[:N * nw].reshape(N, nw)
    return {"dX": st.dX, "dW": st.dW, "lam": st.lam, "nu": st.nu, "E": E, "sq": np.sum(E * E)}


def _fast(b, ws=None):
    N, nv = b.u.shape
    nx, nw, nr = 2 * nv, b.Cw.shape[2], b.Cw.shape[1]
    if ws is None:
        ws = sqp_workspace(N, nx, nw, nr, b.Ju.shape[1])
    dww, wu = np.ascontiguousarray(np.diag(b.Dww)), np.ascontiguousarray(np.diag(b.Wu))
    diag_w, diag_u = bool(np.array_equal(b.Dww, np.diag(dww))), bool(np.array_equal(b.Wu, np.diag(wu)))
    out = {"dX": np.empty((N + 1, nx)), "dW": np.empty((N, nw)), "lam": np.empty((N + 1, nx)),
           "nu": np.zeros((N, nr)), "E": np.empty((N, nw))}
    out["sq"] = sqp_step(b.Dq, b.Dv, b.Dww, dww, diag_w, b.Wu, wu, diag_u, b.u_con, b.Ju, b.Jc, b.g, b.HT, b.gT, b.Aq, b.c,
                         b.d0, b.d, float(b.dtau), nv, out["dX"], out["dW"], out["lam"], out["nu"], out["E"], ws,
                         b.g, b.gT, *NO_TERMS)
    return out, (diag_w, diag_u)


def _assert_equal(out, ref):
    for key, r in ref.items():
        r = np.asarray(r)
        assert np.shape(out[key]) == r.shape, key
        if r.size == 0:
            continue
        scale = max(float(np.abs(r).max()), 1e-12)
        assert np.abs(np.asarray(out[key]) - r).max() <= RTOL * scale, key


CASES = {  # N, nv, nf, nr, options
    "arm": (6, 4, 0, 1, {}),
    "arm, dtau 0": (5, 4, 0, 1, {"dtau": 0.0}),
    "floating base in contact": (5, 9, 6, 12, {"zero_wu": 6}),
    "floating base, non-diagonal weights": (4, 9, 6, 12, {"diag": False, "zero_wu": 6}),
    "forces without own weight": (4, 9, 6, 12, {"zero_dw": 6}),
    "odd number of constraints": (4, 9, 6, 11, {"zero_wu": 6}),
    "ANYmal's shapes": (3, 18, 12, 18, {"zero_wu": 6}),
    "ANYmal's shapes, its joints' dynamics": (3, 18, 12, 18, {"zero_wu": 6, "joints": 12}),
    "no constraint": (5, 4, 0, 0, {}),
    "no constraint, non-diagonal weights": (4, 4, 2, 0, {"diag": False}),
}


@pytest.mark.parametrize("case", list(CASES))
def test_sqp_step_equals_the_numpy_reference(case):
    N, nv, nf, nr, kw = CASES[case]
    rng = np.random.default_rng(list(CASES).index(case))
    b = _blocks(rng, N, nv, nf, nr, **kw)
    out, (diag_w, diag_u) = _fast(b)
    assert diag_w == kw.get("diag", True) and diag_u == kw.get("diag", True)
    _assert_equal(out, _reference(b))
    # the workspace is reused as is: a second problem of the same shapes
    b2 = _blocks(rng, N, nv, nf, nr, **kw)
    ws = sqp_workspace(N, 2 * nv, nv + nf, nr)
    _fast(b, ws)
    out2, _ = _fast(b2, ws)
    _assert_equal(out2, _reference(b2))


@pytest.mark.parametrize("how", ["duplicate row", "zero row", "combination of rows", "duplicate of an earlier row"])
def test_rank_deficient_constraint_raises(how):
    rng = np.random.default_rng(1)
    b = _blocks(rng, 4, 9, 6, 12)
    C = b.Jc[2, :, 18:]  # C_w of stage 2 (nx = 18)
    if how == "duplicate row":
        C[5] = C[1]
    elif how == "zero row":
        C[7] = 0.0
    elif how == "duplicate of an earlier row":
        C[6] = C[3]
    else:
        C[11] = 0.3 * C[0] - 2.0 * C[4] + C[9]
    with pytest.raises(np.linalg.LinAlgError, match="stage 2 is rank deficient"):
        _fast(b)


def test_workspace_rejects_nr_not_below_nw():
    with pytest.raises(ValueError, match="nr < nw"):
        sqp_workspace(3, 8, 4, 4)


@pytest.mark.parametrize("diag", [True, False])
def test_weighted_constraint_rows_of_ju_are_left_out_exactly(diag):
    """As the solver builds them: the constraint's first rows are Ju's passive rows (C_x, C_w, c = u_p),
    and Wu weighs those rows too (ANYmal's Q_u). Their rows of G = Ju T vanish on null(C_w), so the step
    that leaves them out of the factor rows (u_con, diagonal Wu) equals the reference that keeps them;
    with a non-diagonal Wu the kernel keeps them (the same comparison)."""
    rng = np.random.default_rng(11)
    N, nv, nf, nr, n_p = 4, 9, 6, 12, 6
    b = _blocks(rng, N, nv, nf, nr, diag=diag)
    b.u[:] = rng.standard_normal(b.u.shape)
    b = replace(b, u_con=np.arange(n_p), Jc=np.ascontiguousarray(b.Jc[:, n_p:]))
    b.c[:, :n_p] = b.u[:, :n_p]
    np.testing.assert_array_equal(b.C[:, :n_p], b.Ju[:, :n_p])
    assert np.all(np.diag(b.Wu)[:n_p] > 0)
    out, _ = _fast(b)
    _assert_equal(out, _reference(b))


@pytest.mark.parametrize("diag", [True, False])
def test_per_stage_weights_and_blocks_equal_their_factor_rows(diag):
    """The per-stage additions to Ju's rows' weights (wadd) and the 3 x 3 blocks in w (Mb, zero at one stage,
    singular at another) against the reference with the same Hessian by more factor rows of unit weight:
    sqrt(wadd_d) Ju_d and the blocks' square roots. Two rows of Ju in x alone (a task term's; with a
    diagonal Wu added to P directly), one of them with a weight added."""
    rng = np.random.default_rng(5)
    N, nv, nf, nr = 4, 9, 6, 12
    b = _blocks(rng, N, nv, nf, nr, diag=diag)
    nx, nw, nu = 2 * nv, nv + nf, nv
    b.Ju[:, [0, 2], nx:] = 0.0
    b.Ju[:, 0, [1, 4, 5, 11]] = 0.0  # sparse in x
    rows = np.array([2, 5, 7])
    wadd = np.zeros((N, nu))
    wadd[:, rows] = rng.uniform(0.5, 3.0, (N, len(rows)))
    bcols = np.array([[nv, nv + 1, nv + 2], [nv + 3, nv + 4, nv + 5], [1, 4, 6]], dtype=np.int64)
    Mb = np.empty((N, len(bcols), 3, 3))
    for i in range(N):
        for q in range(len(bcols)):
            A = rng.standard_normal((5, 3))
            Mb[i, q] = A.T @ A
    Mb[2, 1] = 0.0  # an inactive block
    Mb[1, 0] = np.outer([1.0, 2.0, 0.5], [1.0, 2.0, 0.5])  # a singular one
    nb = 3 * len(bcols)
    Ju = np.concatenate([b.Ju, np.zeros((N, nb, nx + nw)), np.sqrt(wadd[:, rows, None]) * b.Ju[:, rows]], axis=1)
    for i in range(N):
        for q, cols in enumerate(bcols):
            w, V = np.linalg.eigh(Mb[i, q])
            Ju[i, nu + 3 * q:nu + 3 * q + 3][:, nx + cols] = (V * np.sqrt(np.maximum(w, 0.0))).T
    Wu = np.eye(Ju.shape[1])
    Wu[:nu, :nu] = b.Wu
    ref = _reference(replace(b, Ju=Ju, Wu=Wu))
    ws = sqp_workspace(N, nx, nw, nr, nu, len(bcols))
    dww, wu = np.ascontiguousarray(np.diag(b.Dww)), np.ascontiguousarray(np.diag(b.Wu))
    out = {"dX": np.empty((N + 1, nx)), "dW": np.empty((N, nw)), "lam": np.empty((N + 1, nx)),
           "nu": np.zeros((N, nr)), "E": np.empty((N, nw))}
    out["sq"] = sqp_step(b.Dq, b.Dv, b.Dww, dww, diag, b.Wu, wu, diag, b.u_con, b.Ju, b.Jc, b.g, b.HT, b.gT, b.Aq, b.c,
                         b.d0, b.d, float(b.dtau), nv, out["dX"], out["dW"], out["lam"], out["nu"], out["E"], ws,
                         b.g, b.gT, wadd, Mb, bcols)
    _assert_equal(out, ref)
