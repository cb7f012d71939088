import itertools

import numpy as np
import pinocchio as pin
import pytest
import scipy.linalg

from idmpc import planar_arm
from idmpc.closedloop import PinocchioPlant, simulate
from idmpc.formulation import InverseDynamicsFormulation
from idmpc.problem import (
    Baumgarte,
    Cost,
    EqualityConstraint,
    Horizon,
    PointContact,
    Problem,
    SurfaceContact,
    quadratic_problem,
)
from idmpc.solver import CGMRES
from idmpc.solver.newton import (
    NewtonRiccati,
    NewtonSettings,
    condense,
    kkt_residual,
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


class Coupling(EqualityConstraint):
    """A user-written nonlinear constraint of the 4-link arm, in q, v, a and u (2 rows):
    C_0 = a_1 + 0.5 sin(q_0) a_0 + 0.3 v_0 v_1 + 0.2 q_1² - 0.1 (a joint coupling) and
    C_1 = u_0 - 0.5 u_1 - 0.3 sin(q_1) - 0.2 (a torque relation)."""

    dim = 2
    name = "coupling"

    def calc(self, t, q, v, a, u):
        return np.stack([a[:, 1] + 0.5 * np.sin(q[:, 0]) * a[:, 0] + 0.3 * v[:, 0] * v[:, 1] + 0.2 * q[:, 1] ** 2 - 0.1,
                         u[:, 0] - 0.5 * u[:, 1] - 0.3 * np.sin(q[:, 1]) - 0.2], axis=1)

    def calc_diff(self, t, q, v, a, u):
        K, n = q.shape
        J = {x: np.zeros((K, 2, n)) for x in "qvau"}
        J["q"][:, 0, 0] = 0.5 * np.cos(q[:, 0]) * a[:, 0]
        J["q"][:, 0, 1] = 0.4 * q[:, 1]
        J["q"][:, 1, 1] = -0.3 * np.cos(q[:, 1])
        J["v"][:, 0, 0], J["v"][:, 0, 1] = 0.3 * v[:, 1], 0.3 * v[:, 0]
        J["a"][:, 0, 0], J["a"][:, 0, 1] = 0.5 * np.sin(q[:, 0]), 1.0
        J["u"][:, 1, 0], J["u"][:, 1, 1], J["u"][:, 1, 2] = 1.0, -0.5, 0.0
        return J


def _coupled(N=10):
    """The 4-link arm (joint 3 passive) with the user-written constraint :class:`Coupling`."""
    robot = planar_arm(4, passive=[3])
    return robot, quadratic_problem(robot, np.zeros(4), 1.0, 0.1, 0.005, 1e-4, Horizon(N=N, Tf=1.0, alpha=None),
                                    constraints=[Coupling()])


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


def _contact_problem(N=3, mode="coordinates", contacts="points"):
    """The floating arm of the contact tests, every cost term (ANYmal's shape), on two point contacts
    ("points"), a surface contact at the tip ("surface") or a point contact on the base and the surface
    contact ("mixed": 9 contact rows in the 8 accelerations, C_w rank deficient, for the Jacobians only)."""
    from tests.formulation.test_contacts import OFFSET, contact_robot
    robot = contact_robot()
    contacts = {"points": [PointContact("tip", offset=[0.01, 0.02, 0.03]), PointContact("corner")],
                "surface": [SurfaceContact("tip", offset=OFFSET)],
                "mixed": [PointContact("corner"), SurfaceContact("tip", offset=OFFSET)]}[contacts]
    q_ref = pin.neutral(robot.model)
    nq_res = robot.nq if mode == "coordinates" else robot.nv
    Wq = np.linspace(0.5, 2.0, nq_res)
    stage = (Cost().configuration(Wq, q_ref, mode=mode).velocity(0.1).acceleration(0.01).torque(1e-2)
             .contact_force(1e-3, "gravity"))
    terminal = Cost(terminal=True).configuration(Wq, q_ref, mode=mode).velocity(0.1)
    problem = Problem(robot, stage, terminal, Horizon(N=N, Tf=0.3, alpha=None), contacts=contacts,
                      baumgarte=Baumgarte(k_v=3.0, k_q=7.0))
    return robot, problem


def _iterate_of(case, rng, N=3):
    """(solver, X, A, F, q, v, t): a random infeasible iterate of a small problem."""
    if case in ("arm", "constraint"):
        robot, problem = _small(N) if case == "arm" else _coupled(N)
        s = NewtonRiccati(problem)
        X, A = _random_iterate(s, rng)
        F = np.zeros((N, 0))
        q, v = rng.standard_normal(robot.nv), rng.standard_normal(robot.nv)
    else:
        surface = case in ("surface", "mixed")
        robot, problem = _contact_problem(N, mode="coordinates" if surface else case,
                                          contacts=case if surface else "points")
        s = NewtonRiccati(problem)
        m = robot.model
        X = np.array([np.concatenate([pin.randomConfiguration(m, -np.ones(robot.nq), np.ones(robot.nq)),
                                      0.5 * rng.standard_normal(robot.nv)]) for _ in range(N + 1)])
        A = 0.5 * rng.standard_normal((N, robot.nv))
        F = rng.standard_normal((N, s.nf))
        q = pin.randomConfiguration(m, -np.ones(robot.nq), np.ones(robot.nq))
        v = rng.standard_normal(robot.nv)
        s.stages.targets.fix(pin.randomConfiguration(m, -np.ones(robot.nq), np.ones(robot.nq)))
    return s, X, A, F, q, v, 0.3


def _retract(s, X, A, F, dz):
    """(X ⊕ dX, A + dA, F + dF) for a flat tangent vector dz = (dX (N+1, 2nv), dA, dF)."""
    N, nv, nf = s.N, s.nv, s.nf
    n = (N + 1) * 2 * nv
    dX = dz[:n].reshape(N + 1, 2 * nv)
    dA = dz[n:n + N * nv].reshape(N, nv)
    dF = dz[n + N * nv:].reshape(N, nf)
    return s._retract(X, dX, 1.0), A + dA, F + dF


def _terms(s, var):
    return [tm for tm in s.problem.stage_cost if tm.variable == var]


def _cost_gradient(s, b, t, X, A, F):
    """(b.g and b.gT in the flat tangent layout of :func:`_retract`, the cost's gradient by central
    differences)."""
    N, nv, nx = s.N, s.nv, 2 * s.nv
    z0 = np.zeros((N + 1) * nx + N * (nv + s.nf))
    grad = numdiff(lambda z: s.cost(t, *_retract(s, X, A, F, z)), z0)
    gX = np.zeros((N + 1, nx))
    gX[:N] = b.dtau * b.g[:, :nx]
    gX[N] = b.gT
    gW = b.dtau * b.g[:, nx:]
    return np.concatenate([gX.ravel(), gW[:, :nv].ravel(), gW[:, nv:].ravel()]), grad


def _stage_perturbation(s, X, A, F, i):
    """zi = (dx_i, da_i, df_i) -> the iterate with stage i's variables retracted by zi."""
    N, nv, nf, nx = s.N, s.nv, s.nf, 2 * s.nv
    nX = (N + 1) * nx

    def perturbed(zi):
        dz = np.zeros(nX + N * (nv + nf))
        dz[i * nx:(i + 1) * nx] = zi[:nx]
        dz[nX + i * nv:nX + (i + 1) * nv] = zi[nx:nx + nv]
        dz[nX + N * nv + i * nf:nX + N * nv + (i + 1) * nf] = zi[nx + nv:]
        return _retract(s, X, A, F, dz)
    return perturbed


def _stage_jacobians(s, t, X, A, F, q, v, i):
    """By central differences in stage i's (x_i, w_i): (the Jacobian of [c_i; d_i], the stage constraints and
    the defect with x_{i+1} fixed; that of the cost residuals [q terms, v_i, a_i, u_i, f_i])."""
    N, nq = s.N, s.nq
    perturbed = _stage_perturbation(s, X, A, F, i)
    n = 3 * s.nv + s.nf

    def stage(zi):
        Xp, Ap, Fp = perturbed(zi)
        _d0, dp, cp = s.constraints(t, Xp, Ap, q, v, Fp)
        return np.concatenate([cp[i], dp[i]])

    def residuals(zi):
        Xp, Ap, Fp = perturbed(zi)
        u, _ = s.stages.values(Xp[:N, :nq], Xp[:N, nq:], Ap, Fp)
        qres = [tm.residual(Xp[i:i + 1, :nq], tm.reference(np.array([t])))[0] for tm in _terms(s, "q")]
        return np.concatenate(qres + [Xp[i, nq:], Ap[i], u[i], Fp[i]])

    return numdiff(stage, np.zeros(n)), numdiff(residuals, np.zeros(n))


CASES = ["arm", "constraint", "coordinates", "difference", "surface"]


@pytest.mark.parametrize("case", [*CASES, "mixed"])
def test_kkt_blocks_match_finite_differences(case, rng):
    """(a) the cost gradient, the stage constraints, the dynamics and the Gauss-Newton Hessian, against
    central differences of independent evaluations, configurations perturbed through pin.integrate.

    Tolerance 1e-6 relative (central differences, eps = 1e-6, of O(1..100) functions: ~1e-9 when right;
    a missing term, e.g. the world-aligned force term of dID/dq, is O(1) off).
    """
    s, X, A, F, q, v, t = _iterate_of(case, rng)
    N, nv, nf, nx = s.N, s.nv, s.nf, 2 * s.nv
    b = s.linearize(t, X, A, q, v, F)
    assert b.cost == pytest.approx(s.cost(t, X, A, F), rel=1e-13)
    expect, grad = _cost_gradient(s, b, t, X, A, F)
    np.testing.assert_allclose(expect, grad, rtol=1e-6, atol=1e-7 * np.abs(grad).max())
    d0, d, c = s.constraints(t, X, A, q, v, F)
    np.testing.assert_allclose(b.d0, d0, atol=1e-14)
    np.testing.assert_allclose(b.d, d, atol=1e-14)
    np.testing.assert_allclose(b.c, c, atol=1e-12)
    nr = b.c.shape[1]
    assert nr == s.np_ + nf + s.problem.n_constraints
    Bfull = np.zeros((nx, nv + nf))
    Bfull[nv:, :nv] = b.dtau * np.eye(nv)
    Ws = [tm.weight.matrix for tm in _terms(s, "q")] + [
        sum(tm.weight.matrix for tm in _terms(s, k)) for k in ("v", "a", "u")]
    if nf:
        Ws.append(sum(tm.weight.matrix for tm in _terms(s, "f")))
    Wbig = scipy.linalg.block_diag(*Ws)
    for i in range(N):
        # stage constraints [S̄ᵀu_i, Psi_i] and the defect d_i (x_{i+1} fixed) in (x_i, w_i)
        Jz, Jr = _stage_jacobians(s, t, X, A, F, q, v, i)
        C = np.concatenate([b.Cx[i], b.Cw[i]], axis=1)
        np.testing.assert_allclose(Jz[:nr], C, rtol=1e-6, atol=1e-6 * max(1.0, np.abs(C).max()))
        np.testing.assert_allclose(Jz[nr:], np.concatenate([b.Ax[i], Bfull], axis=1), rtol=1e-6, atol=1e-7)

        # Gauss-Newton Hessian: sum over the cost residuals of R_iᵀ W R_i, residuals by finite differences
        Hexp = Jr.T @ Wbig @ Jr
        np.testing.assert_allclose(b.H[i], Hexp, rtol=1e-6, atol=1e-7 * np.abs(Hexp).max())
        Ju = Jr[Jr.shape[0] - nv - nf:Jr.shape[0] - nf]
        np.testing.assert_allclose(b.Ju[i], Ju, rtol=1e-6, atol=1e-6 * np.abs(Ju).max())


def _dense_kkt(b, N, nv, nf):
    """[[H, Gᵀ], [G, 0]] and [-g; -h] of the QP, z = (dx_0..dx_N, w_0..w_{N-1}), y = (lam_0..lam_N, nu)."""
    nx = 2 * nv
    nw = nv + nf
    nr = b.c.shape[1]
    nX = (N + 1) * nx
    nz = nX + N * nw
    H = np.zeros((nz, nz))
    g = np.zeros(nz)
    dt = b.dtau
    for i in range(N):
        idx = np.r_[np.arange(i * nx, (i + 1) * nx), np.arange(nX + i * nw, nX + (i + 1) * nw)]
        H[np.ix_(idx, idx)] += dt * b.H[i]
        g[idx] += dt * b.g[i]
    H[N * nx:nX, N * nx:nX] += b.HT
    g[N * nx:nX] += b.gT
    m = nX + N * nr
    G = np.zeros((m, nz))
    h = np.zeros(m)
    G[:nx, :nx] = -np.eye(nx)
    h[:nx] = b.d0
    B = np.zeros((nx, nw))
    B[nv:, :nv] = dt * np.eye(nv)
    for i in range(N):
        r = slice((i + 1) * nx, (i + 2) * nx)
        G[r, i * nx:(i + 1) * nx] = b.Ax[i]
        G[r, (i + 1) * nx:(i + 2) * nx] = -np.eye(nx)
        G[r, nX + i * nw:nX + (i + 1) * nw] = B
        h[r] = b.d[i]
        p = slice(nX + i * nr, nX + (i + 1) * nr)
        G[p, i * nx:(i + 1) * nx] = b.Cx[i]
        G[p, nX + i * nw:nX + (i + 1) * nw] = b.Cw[i]
        h[p] = b.c[i]
    K = np.block([[H, G.T], [G, np.zeros((m, m))]])
    return K, np.concatenate([-g, -h]), nX, nz


@pytest.mark.parametrize("case", CASES)
def test_riccati_step_equals_dense_kkt_solve(case, rng):
    """(b) the Riccati recursion with the null-space condensation solves the full KKT system
    (the numpy reference and the compiled step alike), and the compiled KKT error is the reference's."""
    s, X, A, F, q, v, t = _iterate_of(case, rng, N=4)
    b = s.linearize(t, X, A, q, v, F)
    cd = condense(b.H, b.g, b.Cx, b.Cw, b.c)
    K, rhs, _nX, nz = _dense_kkt(b, s.N, s.nv, s.nf)
    sol = np.linalg.solve(K, rhs)
    _r, ref_comps = kkt_residual(b, cd)
    fast, comps = s.step(b)
    for st in (riccati_step(b, cd), fast):
        dz = np.concatenate([st.dX.ravel(), st.dW.ravel()])
        y = np.concatenate([st.lam.ravel(), st.nu.ravel()])
        assert np.abs(dz - sol[:nz]).max() <= 1e-9 * max(1.0, np.abs(sol[:nz]).max())
        assert np.abs(y - sol[nz:]).max() <= 1e-8 * max(1.0, np.abs(sol[nz:]).max())
    # the compiled KKT error equals the numpy reference's
    for key, value in ref_comps.items():
        assert comps[key] == pytest.approx(value, rel=1e-9, abs=1e-14), key


def test_agrees_with_cgmres_with_a_surface_contact():
    """Gauss-Newton and Newton-GMRES reach the same KKT point on the floating arm held by a surface contact
    (6 rows of Psi, a 6-D wrench) at its tip, from a perturbed state."""
    robot, problem = _contact_problem(N=6, contacts="surface")
    m = robot.model
    q0 = pin.neutral(m)
    q = pin.integrate(m, q0, 0.02 * np.cos(np.arange(robot.nv)))
    v = 0.1 * np.sin(np.arange(robot.nv))
    t = 0.5
    s = NewtonRiccati(problem)
    s.stages.targets.fix(q0)
    res = s.solve(t, q, v, U0=s.initial_guess(q, v), tol=1e-10)
    assert res.converged, res.message
    f = InverseDynamicsFormulation(problem)
    f.set_contact_targets(q0)
    assert s.contact_targets[1] is not None
    np.testing.assert_allclose(s.contact_targets[1], f.targets.R_ref, atol=0.0)
    cg = CGMRES(f).solve(t, q, v, tol=1e-10, kmax=f.dim)
    assert cg.converged, cg.message
    # measured: 3e-11 (a), 4e-11 (f, |f| <= 42), 1e-12 (q), 6e-12 (v), 2e-11 (u_0); Newton in 5 iterations,
    # C/GMRES in 4
    X, _A, F = _assert_same_solution(s, f, res, cg, t, q, v)
    assert F.shape == (6, 6)
    np.testing.assert_allclose(s.contact_error(X[3, :robot.nq]), f.contact_error(X[3, :robot.nq]), atol=1e-15)


def _assert_same_solution(s, f, res, cg, t, q, v):
    """Newton's (X, A, F) and C/GMRES's U at one KKT point: a, f, the trajectory and (33)'s u_0 to 1e-8, the
    cost to 1e-10 relative; Newton's stage constraints and defects below 1e-10. Returns (X, A, F)."""
    X, A, F = s._unpack3(res.U)
    a, fo, *_ = f.unpack_all(cg.U)
    tr = f.trajectory(cg.U, t, q, v)
    nq = s.nq
    np.testing.assert_allclose(A, a, atol=1e-8)
    np.testing.assert_allclose(F, fo, atol=1e-8)
    np.testing.assert_allclose(X[:, :nq], tr.q, atol=1e-8)
    np.testing.assert_allclose(X[:, nq:], tr.v, atol=1e-8)
    assert s.cost(t, X, A, F) == pytest.approx(tr.cost, rel=1e-10)
    np.testing.assert_allclose(s.stages.control(q, v, A[0], F[0] if s.nf else None), f.control(cg.U, q, v),
                               atol=1e-8)  # (33)
    d0, dd, c = s.constraints(t, X, A, q, v, F)  # Newton's solution is feasible
    assert max(np.abs(d0).max(), np.abs(dd).max(), np.abs(c).max()) < 1e-10
    return X, A, F


@pytest.mark.parametrize("disturbed", [False, True], ids=["", "disturbance"])
def test_agrees_with_cgmres_at_a_fixed_state(disturbed):
    """(c) Gauss-Newton and Newton-GMRES on the ID formulation reach the same KKT point; with a disturbance d
    in both models (u = ID - d), the passive torque S̄ᵀ(ID - d) of the solution vanishes."""
    robot, problem = _arm4()
    f = InverseDynamicsFormulation(problem)
    d = np.array([-1.5, 0.8, -0.6, 0.4]) if disturbed else None
    cgmres = CGMRES(f)
    cgmres.set_disturbance(d)
    cg = cgmres.solve(1.0, Q_FIXED, V_FIXED, tol=1e-10)
    assert cg.converged, cg.message
    s = NewtonRiccati(problem)
    s.set_disturbance(d)
    s.X[:] = np.concatenate([Q_FIXED, V_FIXED])
    res = s.solve(1.0, Q_FIXED, V_FIXED, tol=1e-10)
    assert res.converged, res.message
    # measured: 8e-10 (a), 5e-11 (q), 2e-10 (v), 1e-14 (cost)
    X, A, _F = _assert_same_solution(s, f, res, cg, 1.0, Q_FIXED, V_FIXED)
    data = robot.create_data()
    ID = np.array([pin.rnea(robot.model, data, X[i, :4], X[i, 4:], A[i]) for i in range(s.N)])
    np.testing.assert_allclose(ID[:, 3], d[3] if disturbed else 0.0, atol=1e-9)
    np.testing.assert_allclose(s.stages.control(Q_FIXED, V_FIXED, A[0], None), ID[0] - (d if disturbed else 0.0),
                               atol=1e-9)  # (33)


def test_user_constraint_derivatives_match_finite_differences(rng):
    """The user-written constraint's own Jacobians against central differences, each variable in turn."""
    c = Coupling()
    K, n = 3, 4
    x = {k: rng.standard_normal((K, n)) for k in "qvau"}
    J = c.calc_diff(None, x["q"], x["v"], x["a"], x["u"])
    for var in "qvau":
        for k in range(K):
            def f(y, var=var, k=k):
                xs = {key: val.copy() for key, val in x.items()}
                xs[var][k] = y
                return c.calc(None, xs["q"], xs["v"], xs["a"], xs["u"])[k]
            np.testing.assert_allclose(J[var][k], numdiff(f, x[var][k]), rtol=1e-8, atol=1e-9)


def test_agrees_with_cgmres_with_a_user_constraint():
    """Gauss-Newton and Newton-GMRES on the ID formulation reach the same KKT point with the general
    nonlinear constraint C(q, v, a, u) of :class:`Coupling` (rows after the passive torque), and C vanishes
    along Newton's solution."""
    robot, problem = _coupled()
    s = NewtonRiccati(problem)
    s.X[:] = np.concatenate([Q_FIXED, V_FIXED])
    # measured: 44 iterations; the torque relation makes Gauss-Newton (the curvature of ID and C neglected)
    # converge at a rate of ~0.75 per iteration (0.26 with the joint coupling alone)
    res = s.solve(1.0, Q_FIXED, V_FIXED, tol=1e-10, max_iter=100)
    assert res.converged, res.message
    assert s._last_components["constraint"] <= 1e-10
    A = s.unpack(res.U)[1]
    f = InverseDynamicsFormulation(problem)
    # Newton-GMRES (no globalisation) diverges from a = 0 on this problem: it starts from Newton's
    # accelerations, perturbed, with zero multipliers (nu, mu), U = (a_i, nu_i, mu_i) stage by stage
    U0 = np.zeros((s.N, f.nx))
    U0[:, :4] = A + 1e-3 * np.cos(np.arange(A.size)).reshape(A.shape)
    cg = CGMRES(f).solve(1.0, Q_FIXED, V_FIXED, U0=U0.ravel(), tol=1e-10, kmax=f.dim)
    assert cg.converged, cg.message
    # measured: 2e-10 (a, |a| <= 21), 1e-11 (q), 3e-11 (v), 4e-11 (u_0); C/GMRES in 3 iterations
    X, A, _F = _assert_same_solution(s, f, res, cg, 1.0, Q_FIXED, V_FIXED)
    data = robot.create_data()
    u = np.array([pin.rnea(robot.model, data, X[i, :4], X[i, 4:], A[i]) for i in range(s.N)])
    np.testing.assert_allclose(Coupling().calc(None, X[:-1, :4], X[:-1, 4:], A, u), 0.0, atol=1e-10)


def test_too_many_constraint_rows():
    """n_P + m > nv: the stage rows cannot be independent in w; the error names the counts."""
    robot = planar_arm(3, passive=[2])
    from idmpc.problem import TorqueEqualityConstraint
    problem = quadratic_problem(robot, np.zeros(3), 1.0, 0.1, 0.005, 1e-4, Horizon(N=3, Tf=1.0, alpha=None),
                                constraints=[TorqueEqualityConstraint([0, 1], 0.0), Coupling()])
    with pytest.raises(ValueError, match="1 passive-torque rows and 4 constraint rows per stage exceed the 3"):
        NewtonRiccati(problem)


def test_gauss_newton_converges_linearly_fast():
    """(d) the KKT error ratio per iteration near the solution (measured: at most 0.46, 0.39 asymptotically)."""
    _robot, problem = _arm4()
    s = NewtonRiccati(problem)
    s.X[:] = np.concatenate([Q_FIXED, V_FIXED])
    res = s.solve(1.0, Q_FIXED, V_FIXED, tol=1e-10)
    assert res.converged and res.iterations <= 30, res.message
    k = np.array([r.kkt for r in s.history] + [res.residual_norm])
    # below ~1e-8 the merit's decrease (~KKT²) reaches the rounding of the O(1) cost: the line search
    # then shortens steps (measured: steps of 0.25-0.5 from 4e-9 on), so the rate is read above it
    near = (k[:-1] < 1e-3) & (k[:-1] > 1e-8)
    ratios = (k[1:] / k[:-1])[near]
    assert ratios.size >= 5
    assert ratios.max() < 0.5


def test_line_search_never_accepts_a_merit_increase(rng):
    """(e) from a far, infeasible start: every accepted step decreases the l1 merit (same rho)."""
    _robot, problem = _arm4()
    s = NewtonRiccati(problem)
    X0 = 6.0 * rng.standard_normal(s.X.shape)
    A0 = 100.0 * rng.standard_normal(s.A.shape)
    # tol 1e-7: at 1e-8 the last merit decrease is at the rounding level of the merit (a kernel variant that
    # only reordered its sums stopped at 1.4e-8 with "no merit decrease")
    res = s.solve(1.0, Q_FIXED, V_FIXED, tol=1e-7, U0=s.pack(X0, A0), max_iter=100)
    assert res.converged, res.message  # measured: ~50 iterations, 25 of them with a step < 1
    recs = s.history
    assert all(r.accepted for r in recs)
    assert sum(r.step_size < 1.0 for r in recs) >= 5  # the line search is exercised
    assert all(r.merit_new < r.merit for r in recs if not r.tiny)
    assert all(r.kkt < 1e-6 for r in recs if r.tiny)  # the tiny-step rule acts only near the solution
    rho = np.array([r.rho for r in recs])
    assert np.all(np.diff(rho) >= 0)
    # while no penalty grows the merit function is fixed and its values form a decreasing sequence
    assert sum(not r.rho_increased for r in recs) >= 10
    for r0, r1 in itertools.pairwise(recs):
        if not r1.rho_increased:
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


def test_line_search_values_equal_the_derivative_stack(rng):
    """The derivative-free evaluation of u and Psi (in Pinocchio's storage) equals the linearisation's."""
    s, X, A, F, *_ = _iterate_of("coordinates", rng, N=4)
    st = s.stages
    assert st.lin is not None
    Q, V = X[:4, :s.nq], X[:4, s.nq:]
    u, psi = st.values(Q, V, A, F)
    ul, psil, _Ju, _Jpsi = st.linearize(Q, V, A, F)
    np.testing.assert_allclose(u, ul, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(psi, psil, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(st.control(Q[1], V[1], A[1], F[1]), ul[1], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("case", ["arm", "coordinates"])
def test_update_torque_is_inverse_dynamics_at_the_measured_state(case, rng):
    """(33): the torque update() returns is ID(x̂, a_0, f_0) of the iterate it keeps, whether it comes from
    the line search's evaluation at the accepted full step (node 0 = x̂) or from its own evaluation."""
    pin.seed(7)
    s, _X, _A, _F, q, v, t = _iterate_of(case, rng, N=4)
    s.init(t, q, v)
    reused = []
    trial_torque = s._torque_of_trial

    def spy():
        u_ = trial_torque()
        reused.append(u_ is not None)
        return u_
    s._torque_of_trial = spy
    for k in range(1, 6):
        tk = t + 0.002 * k
        qk = q if case == "arm" else pin.integrate(s.model, q, 0.01 * k * np.ones(s.nv))
        u = s.update(tk, qk, v)
        ref = s.stages.control(np.asarray(qk, dtype=float), v, s.A[0], s.F[0] if s.nf else None)
        np.testing.assert_allclose(u, ref, rtol=1e-10, atol=1e-10 * max(1.0, np.abs(ref).max()))
        assert reused[-1] == (s.info.step_size == 1.0)  # a full step reuses the evaluation, a shorter one not
    assert any(reused)


def solve_anymal_standing(problem, q0):
    """ANYmal's problem solved from a perturbed standing state at t = 2.5 s (during the twist's reference), by
    Newton-GMRES (C/GMRES's solve, |F| 1e-9) and by Gauss-Newton (KKT 1e-10), the contact targets at q0 for
    both. Returns (newton, formulation, newton's result, C/GMRES's result, t, q, v)."""
    rng = np.random.default_rng(0)
    q = q0.copy()
    q[:3] += [0.005, -0.003, 0.004]
    v = 0.05 * rng.standard_normal(problem.robot.nv)
    t = 2.5
    f = InverseDynamicsFormulation(problem)
    f.set_contact_targets(q0)
    cg = CGMRES(f).solve(t, q, v, tol=1e-9, kmax=200)
    assert cg.converged, cg.message
    s = NewtonRiccati(problem)
    s.stages.targets.fix(q0)
    res = s.solve(t, q, v, U0=s.initial_guess(q, v), tol=1e-10)
    assert res.converged, res.message
    return s, f, res, cg, t, q, v


def test_agrees_with_cgmres_on_anymal_standing():
    """(c) ANYmal standing on four point contacts, floating base, during the twist's reference (t = 2.5 s),
    from a perturbed state: Gauss-Newton and Newton-GMRES (C/GMRES's solve) reach the same KKT point.

    Measured: a 1.2e-8 (|a| <= 3.8), f 1.4e-6 (|f| <= 88: C/GMRES's |F| = 5e-10 with Q_f = 1e-4 leaves
    ~1e-6 in f), q 2e-11, v 3e-10, cost 1.5e-13 relative; Newton in 5 iterations.
    """
    from idmpc.experiments.anymal import AnymalSettings, build_problem
    from idmpc.robot.anymal import anymal, standing_configuration
    robot = anymal()
    q0 = standing_configuration(robot=robot)
    problem, _refs = build_problem(AnymalSettings(N=8), robot, q0)
    s, f, res, cg, t, q, v = solve_anymal_standing(problem, q0)
    assert res.iterations <= 8, res.message
    X, A, F = s.unpack(res.U)
    a, fo, *_ = f.unpack_all(cg.U)
    tr = f.trajectory(cg.U, t, q, v)
    np.testing.assert_allclose(A, a, atol=1e-6)
    np.testing.assert_allclose(F, fo, atol=1e-4)
    np.testing.assert_allclose(X[:, :19], tr.q, atol=1e-8)
    np.testing.assert_allclose(X[:, 19:], tr.v, atol=1e-7)
    assert s.cost(t, X, A, F) == pytest.approx(tr.cost, rel=1e-9)
    np.testing.assert_allclose(s.contact_error(X[3, :19]), f.contact_error(X[3, :19]), atol=1e-15)


@pytest.mark.parametrize("N, K, chunks", [(4, 4, 1), (37, 13, 3)])
def test_in_place_contact_path_equals_the_stack(N, K, chunks, rng):
    """u, Psi and their Jacobians read in place from the one Data the stages share (compiled) equal the numpy
    ContactDynamicsStack path with the compiled contact Jacobians, and the line search's values too; with
    the placements from one horizon model of K copies, or from three, the last padded with two neutral copies."""
    s, X, A, F, *_ = _iterate_of("coordinates", rng, N=N)
    st = s.stages
    assert st.lin is not None
    assert (st.lin.K, len(st.lin.big_datas)) == (K, chunks)
    Q, V = np.ascontiguousarray(X[:N, :s.nq]), np.ascontiguousarray(X[:N, s.nq:])
    fast = st.linearize(Q, V, A, F)
    fast_values = st.values(Q, V, A, F)
    lin, st.lin = st.lin, None
    try:
        ref = st.linearize(Q, V, A, F)
        ref_values = st.values(Q, V, A, F)
    finally:
        st.lin = lin
    for a, b in zip(fast, ref):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11 * np.abs(b).max())
    for a, b in zip(fast_values, ref_values):
        np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-11 * np.abs(b).max())


@pytest.mark.parametrize("delta", [0.0001, 0.3, 1.0, 2.5, 3.0, 3.7, 10.0, -0.4])
def test_shift_interpolates_node_by_node(delta, rng):
    """The warm start of the shift (batched on the horizon model) equals the node-by-node definition:
    node j takes the previous trajectory at j + delta, clipped to the horizon, ``pinocchio.interpolate`` on q."""
    import math
    N = 4
    robot, problem = _contact_problem(N)
    s = NewtonRiccati(problem)
    m = robot.model
    Y = np.array([np.concatenate([pin.randomConfiguration(m, -np.ones(robot.nq), np.ones(robot.nq)),
                                  rng.standard_normal(robot.nv)]) for _ in range(N + 1)])
    A0, F0 = rng.standard_normal((N, robot.nv)), rng.standard_normal((N, s.nf))
    s.X, s.A, s.F, s.t = Y.copy(), A0.copy(), F0.copy(), 1.0
    t = 1.0 + delta * problem.horizon.length(1.0) / N
    s.shift(t)
    d = (t - 1.0) / (problem.horizon.length(t) / N)

    def at(j, last):
        x = max(0.0, min(j + d, last))
        lo = min(math.floor(x), last)
        return lo, min(lo + 1, last), x - lo

    for j in range(N + 1):
        lo, hi, w = at(j, N)
        q = pin.interpolate(m, Y[lo, :robot.nq], Y[hi, :robot.nq], w) if hi != lo and w > 0 else Y[lo, :robot.nq]
        np.testing.assert_allclose(s.X[j, :robot.nq], q, atol=1e-13)
        np.testing.assert_allclose(s.X[j, robot.nq:], (1 - w) * Y[lo, robot.nq:] + w * Y[hi, robot.nq:], atol=1e-13)
    for j in range(N):
        lo, hi, w = at(j, N - 1)
        np.testing.assert_allclose(s.A[j], (1 - w) * A0[lo] + w * A0[hi], atol=1e-13)
        np.testing.assert_allclose(s.F[j], (1 - w) * F0[lo] + w * F0[hi], atol=1e-13)


def test_time_varying_references_cost_and_gradient(rng):
    """With time-varying (vectorized) references on every kind of term, the linearisation's cost equals
    cost() and its gradient the central differences of cost() along random tangent directions."""
    from idmpc.problem import vectorized
    from tests.formulation.test_contacts import contact_robot
    robot = contact_robot()
    m = robot.model
    q_a, q_b = pin.neutral(m), pin.randomConfiguration(m, -np.ones(robot.nq), np.ones(robot.nq))

    @vectorized
    def q_ref(t):
        return np.array([pin.interpolate(m, q_a, q_b, 0.5 + 0.5 * np.sin(ti)) for ti in t])

    @vectorized
    def v_ref(t):
        return np.outer(np.cos(t), np.linspace(-1.0, 1.0, robot.nv))

    @vectorized
    def u_ref(t):
        return np.outer(np.sin(2 * t), np.ones(robot.nv))

    contacts = [PointContact("tip"), PointContact("corner")]
    stage = (Cost().configuration(np.linspace(0.5, 2.0, robot.nq), q_ref, mode="coordinates").velocity(0.1, v_ref)
             .acceleration(0.01).torque(1e-2, u_ref).contact_force(1e-3, "gravity"))
    terminal = Cost(terminal=True).configuration(1.0, q_ref, mode="coordinates").velocity(0.1, v_ref)
    problem = Problem(robot, stage, terminal, Horizon(N=3, Tf=0.3, alpha=None), contacts=contacts,
                      baumgarte=Baumgarte(k_v=3.0, k_q=7.0))
    s = NewtonRiccati(problem)
    N, nv = 3, robot.nv
    X = np.array([np.concatenate([pin.randomConfiguration(m, -np.ones(robot.nq), np.ones(robot.nq)),
                                  rng.standard_normal(nv)]) for _ in range(N + 1)])
    A, F = rng.standard_normal((N, nv)), rng.standard_normal((N, s.nf))
    q = pin.randomConfiguration(m, -np.ones(robot.nq), np.ones(robot.nq))
    s.stages.targets.fix(q)
    for t in (0.2, 1.3):
        b = s.linearize(t, X, A, q, np.zeros(nv), F)
        assert b.cost == pytest.approx(s.cost(t, X, A, F), rel=1e-12)
        # the flat tangent order of _retract: dX (N+1, 2nv) node by node, then dA, dF; g is per unit time
        gX = np.zeros((N + 1, 2 * nv))
        gX[:N] = b.dtau * b.g[:, :2 * nv]
        gX[N] = b.gT
        grad = np.concatenate([gX.ravel(), (b.dtau * b.g[:, 2 * nv:3 * nv]).ravel(), (b.dtau * b.g[:, 3 * nv:]).ravel()])
        for _ in range(3):
            dz = rng.standard_normal(grad.size)
            fd = numdiff(lambda e: np.array([s.cost(t, *_retract(s, X, A, F, e[0] * dz))]), np.zeros(1))[0, 0]
            assert grad @ dz == pytest.approx(fd, rel=1e-6, abs=1e-8)


def test_warm_up_in_init_changes_nothing(monkeypatch):
    """init's warm-up (one shift and line search, to compile the update's kernels there) leaves the
    solution and every later update as they would be without it."""
    def run():
        _robot, problem = _arm4(N=10, alpha=1.0, Tf=1.5)
        s = NewtonRiccati(problem)
        s.init(0.0, Q_FIXED, V_FIXED)
        start = (s.X.copy(), s.A.copy(), s.F.copy(), s.u.copy())
        return start, np.array([s.update(k * 1e-3, Q_FIXED + 1e-3 * k, V_FIXED) for k in range(1, 20)])

    (X, A, F, u0), us = run()
    monkeypatch.setattr(NewtonRiccati, "_warm_up", lambda self, t0, q0, v0: None)
    (X1, A1, F1, u01), us1 = run()
    assert np.array_equal(X, X1) and np.array_equal(A, A1) and np.array_equal(F, F1) and np.array_equal(u0, u01)
    assert np.array_equal(us, us1)
