"""The forward-dynamics formulation of Appendix B: derivative blocks, residual, ID/FD agreement."""

import warnings

import numpy as np
import pinocchio as pin
import pytest

import idmpc
from idmpc.formulation import InverseDynamicsFormulation
from idmpc.formulation.aba_stack import ABADerivativesStack
from idmpc.formulation.forward_dynamics import ForwardDynamicsFormulation
from idmpc.problem import Horizon, TorqueEqualityConstraint, quadratic_problem
from idmpc.solver import CGMRES
from idmpc.utils import numdiff

# central differences with eps = 1e-6: truncation ~1e-12 x third derivative, rounding ~1e-10
DERIV_TOL = 1e-6  # relative to max(1, |reference|)
# ID and FD are the same NLP: the converged trajectories must coincide
AGREEMENT_TOL = 1e-6  # relative


def _rel(x, y):
    return float(np.abs(np.asarray(x) - np.asarray(y)).max() / max(1.0, np.abs(y).max()))


# ---------------------------------------------------------------- (a) derivative blocks
@pytest.mark.parametrize("n,passive", [(3, []), (4, [3])])
def test_aba_stack_derivatives(n, passive):
    rng = np.random.default_rng(n)
    r = idmpc.planar_arm(n, passive=passive)
    m, d = r.model, r.create_data()
    N = 3
    Q, V, T = rng.standard_normal((3, N, n))
    stack = ABADerivativesStack(m, N)
    stack.compute(Q, V, T)
    for i in range(N):
        fd = lambda q, v, tau: pin.aba(m, d, q, v, tau).copy()  # noqa: E731
        assert _rel(stack.a[i], fd(Q[i], V[i], T[i])) < 1e-12
        assert _rel(stack.dq[i], numdiff(lambda q: fd(q, V[i], T[i]), Q[i], model=m)) < DERIV_TOL
        assert _rel(stack.dv[i], numdiff(lambda v: fd(Q[i], v, T[i]), V[i])) < DERIV_TOL
        assert _rel(stack.Minv[i], numdiff(lambda tau: fd(Q[i], V[i], tau), T[i])) < DERIV_TOL
        np.testing.assert_allclose(stack.Minv[i], stack.Minv[i].T, atol=1e-12)


def _check_rollout(m, d, stack, q0, v0, T, dtau):
    """The stack's rollout (copies of its Q, V) equals a loop of aba and pin.integrate (1e-12 relative)."""
    Q, V = (x.copy() for x in stack.rollout(q0, v0, T, dtau))
    q, v = q0.copy(), v0.copy()
    for i in range(T.shape[0]):
        a = pin.aba(m, d, q, v, T[i]).copy()
        assert _rel(stack.a[i], a) < 1e-12
        q, v = pin.integrate(m, q, v * dtau), v + a * dtau
        assert _rel(Q[i + 1], q) < 1e-12 and _rel(V[i + 1], v) < 1e-12
    return Q, V


def test_aba_stack_rollout_matches_loop():
    rng = np.random.default_rng(0)
    r = idmpc.planar_arm(4)
    m, d = r.model, r.create_data()
    N, dtau = 5, 0.03
    q0, v0 = rng.standard_normal((2, 4))
    T = rng.standard_normal((N, 4))
    _check_rollout(m, d, ABADerivativesStack(m, N), q0, v0, T, dtau)


def test_aba_stack_rollout_buffers_and_compute_agree():
    """The per-stage views are rebuilt for a new torque buffer, follow in-place changes of the
    same buffer, and the derivatives of the rollout equal those of compute() at its states."""
    rng = np.random.default_rng(1)
    r = idmpc.planar_arm(5, passive=[4])
    m = r.model
    N, dtau = 6, 0.05
    q0, v0 = rng.standard_normal((2, 5))
    stack, ref = ABADerivativesStack(m, N), ABADerivativesStack(m, N)
    T = rng.standard_normal((N, 5))
    for T_k in (T, T + 1.0, T):  # new buffer, then the first one again
        Q, V = (x.copy() for x in stack.rollout(q0, v0, T_k, dtau))
        ref.compute(Q[:N], V[:N], T_k)
        for name in ("a", "dq", "dv", "Minv"):
            np.testing.assert_allclose(getattr(stack, name), getattr(ref, name), rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(V[1:], V[:-1] + dtau * stack.a, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(Q[1:], Q[:-1] + dtau * V[:-1], rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(stack.dqv[:, :, :5], stack.dq)
    np.testing.assert_array_equal(stack.dqv[:, :, 5:], stack.dv)
    T[2] += 0.5  # in place: the cached views see it
    Q1 = stack.rollout(q0, v0, T, dtau)[0].copy()
    Q2 = stack.rollout(q0, v0, T.copy(), dtau)[0].copy()
    np.testing.assert_array_equal(Q1, Q2)


def test_acceleration_penalty_is_eq_40_and_gradients():
    """The "a" cost term at a_i = FD(...) is the penalty (40) on v_{i+1} - v_i; the torque
    term acts on S^T u; the cost gradients used are those of the terms."""
    rng = np.random.default_rng(3)
    r = idmpc.planar_arm(4, passive=[3])
    Qa, R = 0.005, 1e-4
    p = quadratic_problem(r, np.zeros(4), 1.0, 0.1, Qa, R, Horizon(N=6, Tf=1.5, alpha=1.0))
    f = ForwardDynamicsFormulation(p)
    U = rng.standard_normal(f.dim)
    q0, v0 = rng.standard_normal((2, 4))
    t = 0.8
    tr = f.trajectory(U, t, q0, v0)
    dtau = p.horizon.length(t) / f.N
    dv = np.diff(tr.v, axis=0)
    pen40 = 0.5 / dtau**2 * Qa * np.einsum("ki,ki->k", dv, dv)
    np.testing.assert_allclose(pen40, 0.5 * Qa * np.einsum("ki,ki->k", tr.a, tr.a), rtol=1e-10)
    assert np.all(tr.u[:, r.passive_dofs] == 0.0)
    # independent cost: (40) on the velocities, torque weight on S^T u
    e = tr.q[:-1]
    ind = dtau * np.sum(0.5 * np.einsum("ki,ki->k", e, e) + 0.05 * np.einsum("ki,ki->k", tr.v[:-1], tr.v[:-1])
                        + pen40 + 0.5 * R * np.einsum("ki,ki->k", tr.u, tr.u))
    ind += 0.5 * tr.q[-1] @ tr.q[-1] + 0.05 * tr.v[-1] @ tr.v[-1]
    assert abs(ind - tr.cost) < 1e-10 * abs(ind)
    # batched gradients of every stage term against central differences
    for term in p.stage_cost:
        x = rng.standard_normal((1, 4))
        ref = term.reference(np.array([t]))
        g = term.gradient(x, ref)[0]
        gn = numdiff(lambda y: term.value(y.reshape(1, 4), ref)[0], x[0])
        assert _rel(g, gn) < DERIV_TOL, term.name


def test_control_and_first_acceleration():
    r = idmpc.planar_arm(4, passive=[1])
    p = quadratic_problem(r, np.zeros(4), 1.0, 0.1, 0.005, 1e-4, Horizon(N=4))
    f = ForwardDynamicsFormulation(p)
    assert f.dim == 4 * 3
    U = np.arange(f.dim, dtype=float) + 1.0
    q, v = np.full(4, 0.2), np.full(4, -0.1)
    tau = f.control(U, q, v)
    np.testing.assert_array_equal(tau, [1.0, 0.0, 2.0, 3.0])
    np.testing.assert_allclose(f.first_acceleration(U, q, v), pin.aba(r.model, r.create_data(), q, v, tau))


def test_lie_group_robot_not_implemented():
    model = pin.Model()
    model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "base")
    model.appendBodyToJoint(1, pin.Inertia.Random(), pin.SE3.Identity())
    jid = model.addJoint(1, pin.JointModelRY(), pin.SE3.Identity(), "j")
    model.appendBodyToJoint(jid, pin.Inertia.Random(), pin.SE3.Identity())
    r = idmpc.Robot(model)
    p = quadratic_problem(r, None, 1.0, 0.1, 0.005, 1e-4, Horizon(N=3))
    with pytest.raises(NotImplementedError, match="vector-space"):
        ForwardDynamicsFormulation(p)


# ---------------------------------------------------------------- (b) residual = gradient of (B17)
def _reduced_lagrangian(r, U, N, nA, dtau, q0, v0, Qq, Qv, Qa, R, cons):
    """Independent evaluation of (B17) with the states eliminated by plain per-stage loops."""
    m, d = r.model, r.create_data()
    Us = U.reshape(N, -1)
    q, v = q0.copy(), v0.copy()
    L = 0.0
    for i in range(N):
        tau = np.zeros(r.nv)
        tau[r.actuated_dofs] = Us[i, :nA]
        a = pin.aba(m, d, q, v, tau).copy()
        q1, v1 = pin.integrate(m, q, v * dtau), v + a * dtau
        acc_pen = 0.5 / dtau**2 * Qa * (v1 - v) @ (v1 - v)  # (40)
        L += dtau * (0.5 * Qq * q @ q + 0.5 * Qv * v @ v + acc_pen + 0.5 * R * tau @ tau)
        if cons:  # TorqueEqualityConstraint on joint 1 with value 0.3
            L += dtau * Us[i, nA:] @ (tau[[1]] - 0.3)
        q, v = q1, v1
    return L + 0.5 * Qq * q @ q + 0.5 * Qv * v @ v


# the compiled residual ("kernel") has no general constraint (see test_costate_solver_choice)
@pytest.mark.parametrize("n,passive,cons,solver", [
    (n, p, c, s) for n, p, c in [(4, [], False), (4, [3], False), (5, [3, 4], True)]
    for s in ("band", "loop", "kernel") if not (c and s == "kernel")])
def test_residual_is_gradient_of_reduced_lagrangian(n, passive, cons, solver):
    rng = np.random.default_rng(7 + n)
    r = idmpc.planar_arm(n, passive=passive)
    Qq, Qv, Qa, R = 1.0, 0.1, 0.005, 1e-4
    constraints = [TorqueEqualityConstraint([1], 0.3)] if cons else []
    p = quadratic_problem(r, np.zeros(n), Qq, Qv, Qa, R, Horizon(N=6, Tf=1.5, alpha=1.0), constraints=constraints)
    f = ForwardDynamicsFormulation(p, costate_solver=solver)
    U = rng.standard_normal(f.dim)
    q0, v0 = rng.standard_normal((2, n))
    t = 0.7
    dtau = p.horizon.length(t) / f.N
    F = f.residual(U, t, q0, v0)
    g = numdiff(lambda x: _reduced_lagrangian(r, x, f.N, f.nA, dtau, q0, v0, Qq, Qv, Qa, R, cons), U) / dtau
    assert _rel(F, g) < DERIV_TOL
    # the residual does not depend on state left in the buffers by other calls
    f.residual(rng.standard_normal(f.dim), 0.3, q0 + 1, v0)
    np.testing.assert_array_equal(f.residual(U, t, q0, v0), F)


def _spd(rng, n):
    A = rng.standard_normal((n, n))
    return A @ A.T / n + np.eye(n)


@pytest.mark.parametrize("solver", ["band", "loop"])
@pytest.mark.parametrize("N", [1, 2, 6])
def test_residual_is_cost_gradient_full_weights_time_varying(solver, N):
    """Full (non-diagonal) weights, time-varying references, non-contiguous actuated dofs:
    F is the gradient of the cost of the plain-loop ``trajectory`` over dtau, for both
    costate solvers, and ``costates`` agrees between them."""
    from idmpc.problem import Cost, Problem

    rng = np.random.default_rng(20 + N)
    n = 5
    r = idmpc.planar_arm(n, passive=[1, 4])
    ref = lambda t: np.linspace(-1.0, 1.0, n) * np.cos(t)  # noqa: E731
    stage = (Cost().configuration(_spd(rng, n), ref).velocity(_spd(rng, n)).acceleration(_spd(rng, n))
             .torque(_spd(rng, n), np.full(n, 0.3)))
    terminal = Cost(terminal=True).configuration(_spd(rng, n), ref).velocity(_spd(rng, n), np.full(n, 0.2))
    p = Problem(r, stage, terminal, Horizon(N=N, Tf=1.0, alpha=1.0), [])
    f = ForwardDynamicsFormulation(p, costate_solver=solver)
    U = 0.5 * rng.standard_normal(f.dim)
    q0, v0 = rng.standard_normal((2, n))
    t = 0.6
    dtau = p.horizon.length(t) / N
    F = f.residual(U, t, q0, v0)
    g = numdiff(lambda x: f.trajectory(x, t, q0, v0).cost, U) / dtau
    assert _rel(F, g) < DERIV_TOL
    other = ForwardDynamicsFormulation(p, costate_solver="loop" if solver == "band" else "band")
    np.testing.assert_allclose(other.residual(U, t, q0, v0), F, rtol=1e-12, atol=1e-12)
    for x, y in zip(f.costates(U, t, q0, v0), other.costates(U, t, q0, v0)):
        np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)


def test_costate_solver_choice():
    r = idmpc.planar_arm(4)
    p = quadratic_problem(r, np.zeros(4), 1.0, 0.1, 0.005, 1e-4, Horizon(N=4))
    assert ForwardDynamicsFormulation(p).costate_solver == "kernel"
    cons = [TorqueEqualityConstraint([1], 0.3)]
    pc = quadratic_problem(r, np.zeros(4), 1.0, 0.1, 0.005, 1e-4, Horizon(N=4), constraints=cons)
    assert ForwardDynamicsFormulation(pc).costate_solver == "band"
    big = idmpc.planar_arm(12)
    assert ForwardDynamicsFormulation(quadratic_problem(big, np.zeros(12), 1.0, 0.1, 0.005, 1e-4, Horizon(N=4),
                                                        constraints=cons)).costate_solver == "loop"
    with pytest.raises(ValueError, match="costate_solver"):
        ForwardDynamicsFormulation(p, costate_solver="dense")
    with pytest.raises(ValueError, match="diagonal weights and no general constraint"):
        ForwardDynamicsFormulation(pc, costate_solver="kernel")


@pytest.mark.parametrize("N", [1, 2, 7])
def test_kernel_residual_matches_numpy_paths_time_varying_diagonal(N):
    """The compiled residual (diagonal weights) equals both numpy paths, with time-varying
    references on every term, constant offsets, non-contiguous actuated dofs, and the costates."""
    from idmpc.problem import Cost, Problem

    rng = np.random.default_rng(40 + N)
    n = 5
    r = idmpc.planar_arm(n, passive=[1, 4])
    ref = lambda t: np.linspace(-1.0, 1.0, n) * np.cos(t)  # noqa: E731
    d = lambda: rng.uniform(0.1, 2.0, n)  # noqa: E731
    for tv in (True, False):
        rq = ref if tv else np.full(n, 0.4)
        stage = (Cost().configuration(d(), rq).velocity(d(), np.full(n, -0.2)).acceleration(d(), rq)
                 .torque(d(), rq))
        terminal = Cost(terminal=True).configuration(d(), rq).velocity(d(), np.full(n, 0.2))
        p = Problem(r, stage, terminal, Horizon(N=N, Tf=1.0, alpha=1.0), [])
        fk = ForwardDynamicsFormulation(p)
        assert fk.costate_solver == "kernel"
        U = 0.5 * rng.standard_normal(fk.dim)
        q0, v0 = rng.standard_normal((2, n))
        t = 0.6
        F = fk.residual(U, t, q0, v0)
        for solver in ("band", "loop"):
            other = ForwardDynamicsFormulation(p, costate_solver=solver)
            np.testing.assert_allclose(F, other.residual(U, t, q0, v0), rtol=1e-12, atol=1e-12)
            for x, y in zip(fk.costates(U, t, q0, v0), other.costates(U, t, q0, v0)):
                np.testing.assert_allclose(x, y, rtol=1e-12, atol=1e-12)
        dtau = p.horizon.length(t) / N
        g = numdiff(lambda x: fk.trajectory(x, t, q0, v0).cost, U) / dtau
        assert _rel(F, g) < DERIV_TOL
        # a new array each call, independent of the buffers
        F2 = fk.residual(U, t, q0, v0)
        assert F2 is not F and np.array_equal(F, F2)


def test_kernel_residual_propagates_nan():
    """A non-finite input gives a non-finite residual (C/GMRES's divergence check relies on it)."""
    r = idmpc.planar_arm(4)
    p = quadratic_problem(r, np.zeros(4), 1.0, 0.1, 0.005, 1e-4, Horizon(N=5))
    f = ForwardDynamicsFormulation(p)
    U = np.zeros(f.dim)
    U[7] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert not np.all(np.isfinite(f.residual(U, 0.0, np.zeros(4), np.zeros(4))))


# ---------------------------------------------------------------- (c) ID / FD agreement
@pytest.mark.parametrize("n,passive", [(3, []), (4, [3])])
def test_id_and_fd_solutions_coincide(n, passive):
    """Same Problem, same horizon, fixed state and time: both formulations converge
    (C/GMRES solve, tol 1e-9) to the same trajectory. FD's Newton does not converge from
    U = 0 at this state (its dF/dU has condition ~1e6 against ~35 for ID), so it starts from the
    actuated torques of the ID solution at t = 0.9 s, a different horizon (|F_FD| ~ 10 there)."""
    r = idmpc.planar_arm(n, passive=passive)
    p = quadratic_problem(r, np.zeros(n), 1.0, 0.1, 0.005, 1e-4, Horizon(N=20, Tf=1.0, alpha=1.0))
    q = np.linspace(-2.5, 0.4, n)
    v = np.linspace(0.3, -0.5, n)
    t, t_start = 1.0, 0.9
    fi, ff = InverseDynamicsFormulation(p), ForwardDynamicsFormulation(p)
    ri = CGMRES(fi).solve(t, q, v, tol=1e-9, max_iter=100)
    assert ri.converged, ri.message
    r0 = CGMRES(fi).solve(t_start, q, v, tol=1e-9, max_iter=100)
    U0 = fi.trajectory(r0.U, t_start, q, v).u[:, r.actuated_dofs].reshape(-1)
    assert np.linalg.norm(ff.residual(U0, t, q, v)) > 1.0  # a genuine solve, not a copy
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        rf = CGMRES(ff).solve(t, q, v, U0=U0, tol=1e-9, max_iter=50)
    assert rf.converged, rf.message
    a, b = fi.trajectory(ri.U, t, q, v), ff.trajectory(rf.U, t, q, v)
    act = r.actuated_dofs
    assert _rel(b.q, a.q) < AGREEMENT_TOL
    assert _rel(b.v, a.v) < AGREEMENT_TOL
    assert _rel(b.a, a.a) < AGREEMENT_TOL
    assert _rel(b.u[:, act], a.u[:, act]) < AGREEMENT_TOL
    assert abs(b.cost - a.cost) < AGREEMENT_TOL * abs(a.cost)
    if passive:
        assert np.abs(a.u[:, r.passive_dofs]).max() < 1e-8


def test_aba_stack_lie_group_rollout_and_compute():
    """The stack on a floating-base robot: rollout through pin.integrate, compute at given states."""
    from tests.conftest import floating_arm

    rng = np.random.default_rng(5)
    r = floating_arm(2)
    m, d = r.model, r.create_data()
    N, dtau = 4, 0.02
    q0 = pin.randomConfiguration(m, -np.ones(r.nq), np.ones(r.nq))
    v0 = rng.standard_normal(r.nv)
    T = rng.standard_normal((N, r.nv))
    stack, ref = ABADerivativesStack(m, N), ABADerivativesStack(m, N)
    Q, V = _check_rollout(m, d, stack, q0, v0, T, dtau)
    ref.compute(Q[:N], V[:N], T)
    for name in ("a", "dq", "dv", "Minv"):
        np.testing.assert_allclose(getattr(stack, name), getattr(ref, name), rtol=1e-13, atol=1e-13)
