"""The interior-point method of NewtonRiccati's inequality rows: the primal-dual step against a dense solve of
the full KKT system, positive slacks and duals along a solve, complementarity and feasibility at convergence,
the torque-limited swing-up against Ipopt, the real-time updates, and bad settings."""

import numpy as np
import pinocchio as pin
import pytest

import idmpc
from idmpc.problem import Horizon, Problem, quadratic_problem
from idmpc.problem.inequalities import FrictionCone, JointPositionLimits, JointVelocityLimits, TorqueLimits
from idmpc.solver.newton import NewtonRiccati, NewtonSettings


def _arm_problem(N, inequalities, links=4, alpha=None):
    """The swing-up arm (the last joint passive) with the paper's weights, horizon Tf = 1.5 s."""
    r = idmpc.planar_arm(links, passive=[links - 1])
    return r, quadratic_problem(r, np.zeros(links), 1.0, 0.1, 0.005, 1e-4, Horizon(N=N, Tf=1.5, alpha=alpha),
                                inequalities=inequalities)


def _anymal_problem(N):
    from idmpc.experiments.anymal import AnymalSettings, build_problem
    from idmpc.robot.anymal import anymal, standing_configuration
    robot = anymal()
    q0 = standing_configuration(robot=robot)
    base, _ = build_problem(AnymalSettings(N=N), robot, q0)
    problem = Problem(robot, base.stage_cost, base.terminal_cost, base.horizon, contacts=base.contacts,
                      baumgarte=base.baumgarte,
                      inequalities=[FrictionCone(0.5), TorqueLimits(), JointVelocityLimits(limit=3.0)])
    return robot, problem, q0


def _dense_step(b, bs, mask):
    """The primal-dual Newton step of the multiple-shooting problem with the inequality rows, by a dense solve
    of its full KKT matrix in (dx_0..dx_N, dw_0..dw_{N-1}, ds, dzeta, the equality multipliers).

    Stage i: cost dtau (1/2 z_iᵀ H_i z_i + g_iᵀ z_i), rows G_i z_i + ds_i = -(g_i + s_i) with multiplier
    dtau zeta_i, complementarity zeta ds + s dzeta = mu - s zeta; x_N: HT, gT, unscaled rows. Rows of
    stage 0 not imposed (``mask``) have G = 0 and g = -s."""
    N, nv = b.u.shape
    nx = 2 * nv
    nw = b.g.shape[1] - nx
    nz = nx + nw
    dt, mu = b.dtau, bs.mu
    lin = b.ineq
    m, mT = lin.g.shape[1], lin.gT.shape[0]
    ny = N * nz + nx
    G = lin.G.copy()
    G[~mask] = 0.0
    g = np.where(mask, lin.g, -bs.s)
    nI = N * m + mT
    # rows of the equalities: x_0, dynamics, stage constraints
    C = b.C
    nr = C.shape[1]
    neq = nx + N * nx + N * nr
    n = ny + 2 * nI + neq
    K = np.zeros((n, n))
    rhs = np.zeros(n)
    zi = lambda i: slice(i * nz, (i + 1) * nz)  # noqa: E731
    xi = lambda i: slice(i * nz, i * nz + nx) if i < N else slice(N * nz, N * nz + nx)  # noqa: E731
    H = b.H
    for i in range(N):
        K[zi(i), zi(i)] = dt * H[i]
        rhs[zi(i)] = -dt * b.g[i]
    K[xi(N), xi(N)] = b.HT
    rhs[xi(N)] = -b.gT
    # the inequality rows: columns of ds (ny..ny+nI), dzeta (ny+nI..ny+2nI)
    o_s, o_z, o_e = ny, ny + nI, ny + 2 * nI
    for i in range(N):
        for j in range(m):
            k = i * m + j
            K[zi(i), o_z + k] += dt * G[i, j]  # stationarity in z_i: + dtau G_iᵀ (zeta + dzeta)
            rhs[zi(i)] -= dt * G[i, j] * bs.z[i, j]
            K[o_s + k, zi(i)] = G[i, j]  # G dz + ds = -(g + s)
            K[o_s + k, o_s + k] = 1.0
            rhs[o_s + k] = -(g[i, j] + bs.s[i, j])
            K[o_z + k, o_s + k] = dt * bs.z[i, j]  # (dtau scaled) zeta ds + s dzeta = mu - s zeta
            K[o_z + k, o_z + k] = dt * bs.s[i, j]
            rhs[o_z + k] = dt * (mu - bs.s[i, j] * bs.z[i, j])
    for j in range(mT):
        k = N * m + j
        K[xi(N), o_z + k] += lin.GT[j]
        rhs[xi(N)] -= lin.GT[j] * bs.zT[j]
        K[o_s + k, xi(N)] = lin.GT[j]
        K[o_s + k, o_s + k] = 1.0
        rhs[o_s + k] = -(lin.gT[j] + bs.sT[j])
        K[o_z + k, o_s + k] = bs.zT[j]
        K[o_z + k, o_z + k] = bs.sT[j]
        rhs[o_z + k] = mu - bs.sT[j] * bs.zT[j]
    # the stationarity in s: -mu/s + zeta + dzeta + Sigma ds = 0 is the complementarity row divided by s
    # (eliminated above); the equalities, symmetric: A y = b
    Aeq = np.zeros((neq, ny))
    beq = np.zeros(neq)
    Aeq[:nx, xi(0)] = np.eye(nx)
    beq[:nx] = b.d0
    Ax = b.Ax
    for i in range(N):
        r = slice(nx + i * nx, nx + (i + 1) * nx)
        Aeq[r, xi(i + 1)] = np.eye(nx)
        Aeq[r, xi(i)] = -Ax[i]
        Aeq[r, slice(i * nz + nx, i * nz + nx + nv)] = -dt * np.vstack([np.zeros((nv, nv)), np.eye(nv)])
        beq[r] = b.d[i]
        rc = slice(nx + N * nx + i * nr, nx + N * nx + (i + 1) * nr)
        Aeq[rc, zi(i)] = C[i]
        beq[rc] = -b.c[i]
    K[o_e:, :ny] = Aeq
    K[:ny, o_e:] = Aeq.T
    rhs[o_e:] = beq
    sol = np.linalg.solve(K, rhs)
    y = sol[:ny]
    dX = np.vstack([y[xi(i)] for i in range(N + 1)])
    dW = np.vstack([y[i * nz + nx:(i + 1) * nz] for i in range(N)])
    ds, dzeta = sol[o_s:o_s + nI], sol[o_z:o_z + nI]
    return dX, dW, ds[:N * m].reshape(N, m), dzeta[:N * m].reshape(N, m), ds[N * m:], dzeta[N * m:]


def _perturbed_barrier(s, b, rng):
    """Slacks and duals away from the central path (positive, random), mu = 0.01."""
    bs = s._ipm.start(b.ineq, 0.01)
    bs.s *= np.exp(0.5 * rng.standard_normal(bs.s.shape))
    bs.z *= np.exp(0.5 * rng.standard_normal(bs.z.shape))
    bs.sT *= np.exp(0.5 * rng.standard_normal(bs.sT.shape))
    bs.zT *= np.exp(0.5 * rng.standard_normal(bs.zT.shape))
    return bs


def _check_step_against_dense(s, b, bs):
    st, comps = s.step(b, bs)
    dX, dW, ds, dz, dsT, dzT = _dense_step(b, bs, s._ipm.mask)
    scale = max(1.0, np.abs(dX).max(), np.abs(dW).max())
    np.testing.assert_allclose(st.dX, dX, atol=1e-8 * scale)
    np.testing.assert_allclose(st.dW, dW, atol=1e-8 * scale)
    np.testing.assert_allclose(st.ineq.ds, ds, atol=1e-8 * max(1.0, np.abs(ds).max()))
    np.testing.assert_allclose(st.ineq.dz, dz, atol=1e-8 * max(1.0, np.abs(dz).max()))
    np.testing.assert_allclose(st.ineq.dsT, dsT, atol=1e-8 * max(1.0, np.abs(dsT).max(initial=0.0)))
    np.testing.assert_allclose(st.ineq.dzT, dzT, atol=1e-8 * max(1.0, np.abs(dzT).max(initial=0.0)))
    assert 0.0 < st.ineq.alpha_p <= 1.0 and 0.0 < st.ineq.alpha_d <= 1.0
    return st, comps


@pytest.mark.parametrize("links", [2, 4])
def test_primal_dual_step_matches_a_dense_kkt_solve_on_the_arm(links, rng):
    """Torque limits that bind, velocity limits (rows at the stages and at x_N, none at stage 0) and joint
    position limits, at a random infeasible iterate with slacks and duals off the central path."""
    ineq = [TorqueLimits(limit=2.0), JointVelocityLimits(limit=1.0),
            JointPositionLimits(lower=np.full(links, -3.5), upper=np.full(links, 0.5))]
    r, p = _arm_problem(4, ineq, links=links)
    s = NewtonRiccati(p)
    q = np.zeros(links)
    q[0] = -np.pi + 0.3
    v = np.zeros(links)
    X = np.tile(np.concatenate([q, v]), (5, 1)) + 0.3 * rng.standard_normal((5, 2 * links))
    A = rng.standard_normal((4, links))
    b = s.linearize(0.0, X, A, q, v)
    assert b.ineq.g.shape == (4, p.n_inequalities) and b.ineq.gT.shape == (4 * links,)
    assert np.any(b.ineq.g > 0)  # infeasible rows
    assert not s._ipm.mask[0].all() and not s._ipm.mask[1].all() and s._ipm.mask[2:].all()
    _check_step_against_dense(s, b, _perturbed_barrier(s, b, rng))


def test_primal_dual_step_matches_a_dense_kkt_solve_on_anymal(rng):
    """Friction pyramids on the four feet, the URDF torque limits and velocity limits, N = 3."""
    robot, p, q0 = _anymal_problem(3)
    s = NewtonRiccati(p)
    s.stages.targets.fix(q0)
    q = pin.integrate(robot.model, q0, 0.02 * rng.standard_normal(robot.nv))
    v = 0.1 * rng.standard_normal(robot.nv)
    U = s.initial_guess(q, v)
    X, A, F = s.unpack(U)
    X = X.copy()
    for i in range(len(X)):
        X[i, :robot.nq] = pin.integrate(robot.model, X[i, :robot.nq], 0.02 * rng.standard_normal(robot.nv))
    F = F + 20.0 * rng.standard_normal(F.shape)  # some forces outside their cones
    b = s.linearize(1.0, X, A + 0.5 * rng.standard_normal(A.shape), q, v, F)
    assert np.any(b.ineq.g > 0)
    _check_step_against_dense(s, b, _perturbed_barrier(s, b, rng))


def _torque_of(s, res):
    X, A = s.unpack(res.U)[:2]
    N, nq = s.N, s.nq
    u, _ = s.stages.values(np.ascontiguousarray(X[:N, :nq]), np.ascontiguousarray(X[:N, nq:]), A,
                           np.zeros((N, 0)))
    return X, A, u


def test_solve_keeps_slacks_and_duals_positive_and_converges_to_a_feasible_point():
    """From the hanging guess (x_i = x_0, a_i = 0: its gravity torque at q_0 violates the torque limit),
    with torque and velocity limits that bind: every iterate's
    slacks and duals positive, the barrier parameter decreasing to barrier_min, at convergence
    max s zeta <= complementarity_tol and the torques and velocities within their bounds."""
    tl, vl = 4.0, 3.0
    r, p = _arm_problem(10, [TorqueLimits(limit=tl), JointVelocityLimits(limit=vl)])
    s = NewtonRiccati(p, max_iter=200)
    q, v = np.array([-np.pi + 0.3, 0.0, 0.0, 0.0]), np.zeros(4)
    res = s.solve(0.0, q, v, U0=s.initial_guess(q, v))
    assert res.converged, res.message
    assert s.history and all(rec.accepted for rec in s.history)
    assert all(rec.slack_min > 0 and rec.dual_min > 0 for rec in s.history)
    mus = [rec.mu for rec in s.history]
    assert mus[0] == s.settings.barrier_init and mus[-1] == s.settings.barrier_min
    assert all(m1 <= m0 for m0, m1 in zip(mus, mus[1:]))
    bs = s.last_barrier
    assert bs.complementarity <= s.settings.complementarity_tol
    assert bs.slack_min > 0 and bs.dual_min > 0
    X, A, u = _torque_of(s, res)
    act = r.actuated_dofs
    assert np.abs(u[:, act]).max() <= tl + 1e-7
    assert np.abs(u[:, act]).max() > tl - 1e-6  # the torque limit binds
    assert np.abs(X[1:, 4:]).max() <= vl + 1e-7  # the velocity limit holds at the stages and at x_N


@pytest.mark.slow
def test_torque_limited_swingup_agrees_with_ipopt():
    """The swing-up from hanging (N = 30, T = 1.5 s, the paper's weights) with |u| <= 10 Nm on the actuated
    joints (unconstrained, the first stage needs 114 Nm): Newton's converged solution and Ipopt's (tol 1e-8,
    the same bounds) have the same cost to 1e-6 relative and the same first control to 1e-4.
    Measured: cost 2e-9 relative, u_0 1e-7; 46 of the 90 torque bounds active."""
    cyipopt = pytest.importorskip("cyipopt")  # noqa: F841
    from idmpc.solver.ipopt import IpoptMPC, IpoptSettings
    lim = 10.0
    r, p = _arm_problem(30, [TorqueLimits(limit=lim)])
    _, p0 = _arm_problem(30, [])
    q, v, t = np.array([-np.pi, 0.0, 0.0, 0.0]), np.zeros(4), 0.0
    s = NewtonRiccati(p, max_iter=200)
    res = s.solve(t, q, v, U0=s.initial_guess(q, v))
    assert res.converged, res.message
    X, A, u = _torque_of(s, res)
    act = r.actuated_dofs
    assert np.sum(np.abs(u[:, act]) > lim - 1e-6) >= 10  # bounds active
    ip = IpoptMPC(p0, IpoptSettings(max_iter=3000, tol=1e-8), torque_limits=lim).solve(t, q, v)
    assert ip.converged, ip.info.status_msg
    J = s.cost(t, X, A)
    assert abs(J - ip.cost) <= 1e-6 * abs(ip.cost)
    np.testing.assert_allclose(u[0, act], ip.trajectory.u[0, act], atol=1e-4)


def test_real_time_updates_keep_the_barrier_fixed_and_slacks_positive():
    """init solves the barrier problem at barrier_realtime; updates keep mu there, shift the slacks and duals
    with the horizon and keep them positive; the applied torque is within its limit up to the barrier's
    slack."""
    lim = 4.0
    r, p = _arm_problem(10, [TorqueLimits(limit=lim)], alpha=1.0)
    s = NewtonRiccati(p, sampling_period=1e-3)
    q, v = np.array([-np.pi + 0.3, 0.0, 0.0, 0.0]), np.zeros(4)
    res = s.init(0.5, q, v)
    assert res.converged, res.message
    assert s.barrier.mu == s.settings.barrier_realtime
    assert abs(s.barrier.complementarity - s.settings.barrier_realtime) < 1e-6
    for k in range(1, 20):
        u = s.update(0.5 + 1e-3 * k, q + 1e-3 * k, v)
        assert s.history and all(rec.mu == s.settings.barrier_realtime for rec in s.history)
        assert s.barrier.slack_min > 0 and s.barrier.dual_min > 0
        assert np.abs(u[r.actuated_dofs]).max() <= lim + 1e-3
    assert s.kkt_after_update()["total"] < 1e-2


def test_without_inequalities_the_step_is_unchanged():
    """No inequality rows: no barrier, the solve as before (the records carry no barrier data)."""
    r, p = _arm_problem(5, [])
    s = NewtonRiccati(p)
    q, v = np.array([-np.pi + 0.3, 0.0, 0.0, 0.0]), np.zeros(4)
    res = s.solve(0.0, q, v, U0=s.initial_guess(q, v))
    assert res.converged and s.barrier is None and s.last_barrier is None
    assert all(np.isnan(rec.mu) for rec in s.history)


def _outside_start(alpha):
    lo = np.array([-2.7, -1.0, -1.0, -1.0])
    r, p = _arm_problem(10, [JointPositionLimits(lower=lo, upper=-lo), TorqueLimits(limit=50.0)], alpha=alpha)
    return lo, NewtonRiccati(p, max_iter=200), np.array([-np.pi + 0.3, 0.0, 0.0, 0.0]), np.zeros(4)


def test_a_start_outside_a_joint_range_returns_inside_on_a_fixed_horizon():
    """q_0 below joint 1's lower limit by 0.14 rad: the rows that the measurement fixes (q_0, and q_1 = q_0 +
    dtau v_0) are not imposed, the plan is inside from stage 2 on, converged."""
    lo, s, q, v = _outside_start(None)
    res = s.solve(0.0, q, v, U0=s.initial_guess(q, v))
    assert res.converged, res.message
    X = s.unpack(res.U)[0]
    assert X[1, 0] < lo[0] and np.all(X[2:, 0] >= lo[0] - 1e-8)
    assert s.last_barrier.slack_min > 0


def test_init_outside_a_joint_range_on_a_growing_horizon_is_a_clear_error():
    """With T(0) = 0 every stage of the first plan keeps q_0: no interior; init names the violated row."""
    _, s, q, v = _outside_start(1.0)
    with pytest.raises(ValueError, match=r"the initial state violates position_limits: joint1 lower \(by 0.142\)"):
        s.init(0.0, q, v)


@pytest.mark.parametrize("kwargs, message", [
    ({"barrier_init": -0.1}, "barrier_init must be a positive number"),
    ({"barrier_realtime": 0.0}, "barrier_realtime must be a positive number"),
    ({"barrier_min": np.nan}, "barrier_min must be a positive number"),
    ({"fraction_to_boundary": 1.0}, r"fraction_to_boundary must be in \(0, 1\)"),
    ({"fraction_to_boundary": 0.0}, r"fraction_to_boundary must be in \(0, 1\)"),
    ({"barrier_decrease": 1.5}, r"barrier_decrease must be in \(0, 1\)"),
    ({"slack_min": -1.0}, "slack_min must be a positive number"),
    ({"barrier_min": 1.0, "barrier_init": 0.1}, r"barrier_min must not exceed barrier_init \(0.1\)"),
    ({"barrier_min": 1e-6, "complementarity_tol": 1e-8}, "barrier_min must be below complementarity_tol"),
])
def test_bad_barrier_settings_are_named(kwargs, message):
    with pytest.raises(ValueError, match="Newton settings: " + message):
        NewtonSettings(**kwargs)


@pytest.mark.slow
def test_closed_loop_swingup_start_respects_the_torque_limit():
    """The first second of the MuJoCo swing-up from hanging (N = 30, the paper's horizon and weights) under
    NewtonRiccati.update with |u| <= 35 Nm (unconstrained, the run's peak |u| is 69 Nm, in this second):
    the limit binds, the commanded torque never exceeds it by more than 1e-4 relative (the real-time plan's
    u_0 is evaluated at the measured state, one iteration per period), the slacks and duals stay positive."""
    from idmpc.closedloop import simulate
    from idmpc.closedloop.mujoco_plant import MujocoPlant
    lim = 35.0
    r, p = _arm_problem(30, [TorqueLimits(limit=lim)], alpha=1.0)
    s = NewtonRiccati(p, sampling_period=1e-3)
    plant = MujocoPlant(r)
    smin = []
    try:
        run = simulate(plant, s, np.array([-np.pi, 0.0, 0.0, 0.0]), np.zeros(4), 1.0, 1e-3,
                       on_step=lambda k, pl: smin.append(min(s.barrier.slack_min, s.barrier.dual_min)))
    finally:
        plant.close()
    u = np.abs(run.u[:, r.actuated_dofs])
    assert u.max() <= lim * (1 + 1e-4)
    assert u.max() > lim * (1 - 1e-3)  # active
    assert min(smin) > 0.0
