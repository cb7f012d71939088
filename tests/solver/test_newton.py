import itertools

import numpy as np
import pinocchio as pin
import pytest

from idmpc import planar_arm
from idmpc.closedloop import PinocchioPlant, simulate
from idmpc.formulation import InverseDynamicsFormulation
from idmpc.problem import Horizon, quadratic_problem
from idmpc.solver import CGMRES
from idmpc.solver.newton import (
    NewtonRiccati,
    NewtonSettings,
    condense_passive,
    riccati_step,
)
from idmpc.utils.numdiff import numdiff


def _small(N=4):
    robot = planar_arm(3, passive=[2])
    return robot, quadratic_problem(robot, np.zeros(3), 1.0, 0.1, 0.005, 1e-4, Horizon(N=N, Tf=1.0, alpha=None))


def _random_iterate(s, rng, scale=0.5):
    X = scale * rng.standard_normal(s.X.shape)
    A = scale * rng.standard_normal(s.A.shape)
    return X, A


def _arm4(N=10, alpha=None, Tf=1.0):
    robot = planar_arm(4, passive=[3])
    return robot, quadratic_problem(robot, np.zeros(4), 1.0, 0.1, 0.005, 1e-4, Horizon(N=N, Tf=Tf, alpha=alpha))


Q_FIXED = np.array([-2.0, 0.4, -0.3, 0.2])
V_FIXED = np.array([0.5, -0.2, 0.1, 0.3])


@pytest.mark.parametrize("kwargs, message", [
    ({"max_iter_per_update": 0}, "max_iter_per_update"), ({"tol": 0.0}, "tol"), ({"max_iter": -1}, "max_iter"),
    ({"armijo": 0.7}, "armijo"), ({"backtrack": 1.0}, "backtrack"), ({"sampling_period": -1e-3}, "sampling"),
    ({"hessian": "exact"}, "gauss-newton"), ({"rho_factor": 1.0}, "rho_factor"), ({"max_backtracks": 0}, "back"),
])
def test_bad_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        NewtonSettings(**kwargs)


def test_unsupported_problems(floating):
    p = quadratic_problem(floating, np.r_[np.zeros(6), 1.0, np.zeros(2)], 1.0, 0.1, 0.005, 1e-4, Horizon(N=3))
    with pytest.raises(NotImplementedError, match="floating-base"):
        NewtonRiccati(p)


def test_kkt_blocks_match_finite_differences(rng):
    """(a) the cost gradient, the linearised passive torque and dynamics, and the GN Hessian."""
    robot, problem = _small()
    s = NewtonRiccati(problem)
    N, nv = s.N, s.nv
    t = 0.3
    X, A = _random_iterate(s, rng)
    q, v = rng.standard_normal(nv), rng.standard_normal(nv)
    b = s.linearize(t, X, A, q, v)
    nX = X.size

    def split(z):
        return z[:nX].reshape(X.shape), z[nX:].reshape(A.shape)

    z0 = np.concatenate([X.ravel(), A.ravel()])
    assert b.cost == pytest.approx(s.cost(t, X, A), rel=1e-13)
    # cost gradient
    grad = numdiff(lambda z: s.cost(t, *split(z)), z0)
    gX = np.zeros_like(X)
    gX[:N] = b.dtau * b.g[:, :2 * nv]
    gX[N] = b.gT
    gA = b.dtau * b.g[:, 2 * nv:]
    np.testing.assert_allclose(np.concatenate([gX.ravel(), gA.ravel()]), grad, rtol=1e-7, atol=1e-8)
    # constraints: initial state, dynamics defects, passive torque
    Jc = numdiff(lambda z: np.concatenate([x.ravel() for x in s.constraints(t, *split(z), q, v)]), z0)
    d0, d, c = s.constraints(t, X, A, q, v)
    np.testing.assert_allclose(b.d0, d0, atol=1e-14)
    np.testing.assert_allclose(b.d, d, atol=1e-14)
    np.testing.assert_allclose(b.c, c, atol=1e-12)
    nx = 2 * nv
    n0, nd = nx, N * nx
    Ad, Bd = b.A, b.B
    for i in range(N):
        rows = slice(n0 + i * nx, n0 + (i + 1) * nx)
        np.testing.assert_allclose(Jc[rows, i * nx:(i + 1) * nx], Ad, atol=1e-8)
        np.testing.assert_allclose(Jc[rows, (i + 1) * nx:(i + 2) * nx], -np.eye(nx), atol=1e-8)
        np.testing.assert_allclose(Jc[rows, nX + i * nv:nX + (i + 1) * nv], Bd, atol=1e-8)
        prow = slice(n0 + nd + i * s.np_, n0 + nd + (i + 1) * s.np_)
        np.testing.assert_allclose(Jc[prow, i * nx:(i + 1) * nx], b.Cx[i], rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(Jc[prow, nX + i * nv:nX + (i + 1) * nv], b.Ca[i], rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(Jc[:n0, :nx], -np.eye(nx), atol=1e-8)
    # Gauss-Newton Hessian: blkdiag(W) + J_uᵀ W_u J_u with J_u = d ID / d(q, v, a) by finite differences
    data = robot.create_data()
    W = np.diag(np.r_[np.full(nv, 1.0), np.full(nv, 0.1), np.full(nv, 0.005)])
    for i in range(N):
        zi = np.concatenate([X[i], A[i]])
        Ju = numdiff(lambda z: pin.rnea(robot.model, data, z[:nv], z[nv:2 * nv], z[2 * nv:]).copy(), zi)
        np.testing.assert_allclose(b.Ju[i], Ju, rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(b.H[i], W + 1e-4 * Ju.T @ Ju, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(b.HT, np.diag(np.r_[np.full(nv, 1.0), np.full(nv, 0.1)]))


def _dense_kkt(b, N, nv, npass):
    """[[H, Gᵀ], [G, 0]] and [-g; -h] of the QP, z = (x_0..x_N, a_0..a_{N-1}), y = (lam_0..lam_N, nu)."""
    nx = 2 * nv
    nX = (N + 1) * nx
    nz = nX + N * nv
    H = np.zeros((nz, nz))
    g = np.zeros(nz)
    dt = b.dtau
    for i in range(N):
        idx = np.r_[np.arange(i * nx, (i + 1) * nx), np.arange(nX + i * nv, nX + (i + 1) * nv)]
        H[np.ix_(idx, idx)] += dt * b.H[i]
        g[idx] += dt * b.g[i]
    H[N * nx:nX, N * nx:nX] += b.HT
    g[N * nx:nX] += b.gT
    m = nX + N * npass
    G = np.zeros((m, nz))
    h = np.zeros(m)
    G[:nx, :nx] = -np.eye(nx)
    h[:nx] = b.d0
    for i in range(N):
        r = slice((i + 1) * nx, (i + 2) * nx)
        G[r, i * nx:(i + 1) * nx] = b.A
        G[r, (i + 1) * nx:(i + 2) * nx] = -np.eye(nx)
        G[r, nX + i * nv:nX + (i + 1) * nv] = b.B
        h[r] = b.d[i]
        p = slice(nX + i * npass, nX + (i + 1) * npass)
        G[p, i * nx:(i + 1) * nx] = b.Cx[i]
        G[p, nX + i * nv:nX + (i + 1) * nv] = b.Ca[i]
        h[p] = b.c[i]
    K = np.block([[H, G.T], [G, np.zeros((m, m))]])
    return K, np.concatenate([-g, -h]), nX, nz


def test_riccati_step_equals_dense_kkt_solve(rng):
    """(b) the Riccati recursion with the null-space condensation solves the full KKT system."""
    _robot, problem = _small(N=4)
    s = NewtonRiccati(problem)
    N, nv = s.N, s.nv
    X, A = _random_iterate(s, rng)  # infeasible: every defect and passive torque nonzero
    b = s.linearize(0.2, X, A, rng.standard_normal(nv), rng.standard_normal(nv))
    st = riccati_step(b, condense_passive(b.H, b.g, b.Cx, b.Ca, b.c))
    K, rhs, _nX, nz = _dense_kkt(b, N, nv, s.np_)
    sol = np.linalg.solve(K, rhs)
    dz = np.concatenate([st.dX.ravel(), st.dA.ravel()])
    y = np.concatenate([st.lam.ravel(), st.nu.ravel()])
    assert np.abs(dz - sol[:nz]).max() <= 1e-9 * max(1.0, np.abs(sol[:nz]).max())
    assert np.abs(y - sol[nz:]).max() <= 1e-8 * max(1.0, np.abs(sol[nz:]).max())


def test_agrees_with_cgmres_at_a_fixed_state():
    """(c) Gauss-Newton and Newton-GMRES on the ID formulation reach the same KKT point."""
    _robot, problem = _arm4()
    f = InverseDynamicsFormulation(problem)
    cg = CGMRES(f).solve(1.0, Q_FIXED, V_FIXED, tol=1e-10)
    assert cg.converged, cg.message
    s = NewtonRiccati(problem)
    s.X[:] = np.concatenate([Q_FIXED, V_FIXED])
    res = s.solve(1.0, Q_FIXED, V_FIXED, tol=1e-10)
    assert res.converged, res.message
    X, A = s.unpack(res.U)
    a = f.unpack(cg.U)[0]
    tr = f.trajectory(cg.U, 1.0, Q_FIXED, V_FIXED)
    # measured: 8e-10 (a), 5e-11 (q), 2e-10 (v), 1e-14 (cost)
    np.testing.assert_allclose(A, a, atol=1e-8)
    np.testing.assert_allclose(X[:, :4], tr.q, atol=1e-8)
    np.testing.assert_allclose(X[:, 4:], tr.v, atol=1e-8)
    assert s.cost(1.0, X, A) == pytest.approx(tr.cost, rel=1e-10)
    d0, d, c = s.constraints(1.0, X, A, Q_FIXED, V_FIXED)
    assert max(np.abs(d0).max(), np.abs(d).max(), np.abs(c).max()) < 1e-10


def test_gauss_newton_converges_linearly_fast():
    """(d) the KKT error ratio per iteration near the solution (measured: at most 0.46, 0.39 asymptotically)."""
    _robot, problem = _arm4()
    s = NewtonRiccati(problem)
    s.X[:] = np.concatenate([Q_FIXED, V_FIXED])
    res = s.solve(1.0, Q_FIXED, V_FIXED, tol=1e-10)
    assert res.converged and res.iterations <= 30, res.message
    k = np.array([r.kkt for r in s.history] + [res.residual_norm])
    near = k[:-1] < 1e-3
    ratios = (k[1:] / k[:-1])[near]
    assert ratios.size >= 5
    assert ratios.max() < 0.5


def test_line_search_never_accepts_a_merit_increase(rng):
    """(e) from a far, infeasible start: every accepted step decreases the l1 merit (same rho)."""
    _robot, problem = _arm4()
    s = NewtonRiccati(problem)
    X0 = 3.0 * rng.standard_normal(s.X.shape)
    A0 = 100.0 * rng.standard_normal(s.A.shape)
    res = s.solve(1.0, Q_FIXED, V_FIXED, tol=1e-8, U0=s.pack(X0, A0))
    assert res.converged, res.message  # measured: 42 iterations, 17 of them with a step < 1
    recs = s.history
    assert all(r.accepted for r in recs)
    assert sum(r.step_size < 1.0 for r in recs) >= 5  # the line search is exercised
    assert all(r.merit_new < r.merit for r in recs)
    rho = np.array([r.rho for r in recs])
    assert np.all(np.diff(rho) >= 0)
    # with rho fixed the merit values form a decreasing sequence
    for r0, r1 in itertools.pairwise(recs):
        if r1.rho == r0.rho:
            assert r1.merit <= r0.merit_new + 1e-9 * abs(r0.merit_new)


def test_rest_is_solved_by_zero():
    _robot, problem = _arm4(alpha=1.0, Tf=1.5)
    s = NewtonRiccati(problem)
    res = s.init(0.0, np.array([-np.pi, 0, 0, 0]), np.zeros(4))
    assert res.converged and res.iterations == 0 and res.residual_norm < 1e-12


def test_closed_loop_swingup_start():
    """(f) real-time iteration as the controller of the 4-link swing-up, T(t) growing from 0."""
    robot, problem = _arm4(N=15, alpha=1.0, Tf=1.5)
    s = NewtonRiccati(problem)
    run = simulate(PinocchioPlant(robot, dt=5e-4), s, np.array([-np.pi, 0, 0, 0]), np.zeros(4), 0.5, 1e-3)
    assert len(run) == 500
    assert np.all(np.isfinite(run.optimality_error))
    assert run.optimality_error.max() < 0.05
    assert np.all(run.u_applied[:, 3] == 0.0)
    assert np.abs(run.q[-1] - run.q[0]).max() > 1e-3  # it moves
    assert not s.info.line_search_failed
