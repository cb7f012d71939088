"""Task-space cost terms in both solvers: the ID formulation's residual (C/GMRES) and the Newton solver's
gradient and Gauss-Newton Hessian reach the same optimum; a short closed loop brings the tip to its target."""

import numpy as np
import pinocchio as pin
import pytest

from idmpc import planar_arm
from idmpc.closedloop import PinocchioPlant, simulate
from idmpc.formulation import ForwardDynamicsFormulation, InverseDynamicsFormulation
from idmpc.problem import Cost, Horizon, Problem, vectorized
from idmpc.solver import CGMRES
from idmpc.solver.cgmres import CGMRESSettings
from idmpc.solver.newton import NewtonRiccati, NewtonSettings
from idmpc.utils.numdiff import numdiff
from tests.conftest import floating_arm
from tests.solver.newton.test_solver import solve_anymal_standing

TARGET = np.array([1.2, 0.0, 1.9])  # reachable by the 3-link planar arm (moves in the x-z plane)
Q0, V0 = np.array([0.3, -0.4, 0.5]), np.array([0.2, -0.1, 0.3])


def _tip_problem(N=10, extra=False, passive=()):
    robot = planar_arm(3, passive=passive)

    @vectorized
    def moving(t):  # a target moving along x
        return np.stack([1.2 + 0.1 * np.sin(2 * t), 0 * t, 1.9 + 0 * t], axis=1)

    # weights that keep one stationary point near the start (heavier tip weights have several, which the two
    # solvers, from their own initial guesses, may reach differently)
    stage = Cost().frame_position("tip", 5.0, moving if extra else TARGET).velocity(0.1).acceleration(0.1) \
        .torque(1e-3)
    terminal = Cost(terminal=True).frame_position("tip", 5.0, TARGET).velocity(1.0)
    if extra:
        stage.frame_velocity("tip", 0.5).center_of_mass([0.0, 0.3, 0.3], np.array([0.0, 0.6, 1.2])) \
            .frame_velocity("tip", 0.2, part="angular").center_of_mass_velocity(0.1)
        terminal.frame_placement("tip", [1.0, 1.0, 1.0, 0.2, 0.2, 0.2],
                                 pin.SE3(pin.rpy.rpyToMatrix(0.5, 0.0, 0.0), TARGET))
    return robot, Problem(robot, stage, terminal, Horizon(N=N, Tf=0.5, alpha=None))


def _solve_both(problem, t, q, v):
    f = InverseDynamicsFormulation(problem)
    assert not f.fast and f._kern is None  # the task terms take the numpy residual
    cg = CGMRES(f).solve(t, q, v, tol=1e-10, kmax=f.dim, max_iter=100)
    assert cg.converged, cg.message
    s = NewtonRiccati(problem)
    res = s.solve(t, q, v, tol=1e-10, max_iter=200, U0=s.initial_guess(q, v))
    assert res.converged, res.message
    X, A = s.unpack(res.U)[:2]
    return f, cg, s, X, A


@pytest.mark.parametrize("extra", [False, True], ids=["tip_position", "all_terms_time_varying"])
def test_newton_and_cgmres_reach_the_same_optimum(extra):
    robot, problem = _tip_problem(extra=extra)
    t = 0.3
    f, cg, s, X, A = _solve_both(problem, t, Q0, V0)
    u_cg = f.control(cg.U, Q0, V0)
    u_nt = s.stages.control(Q0, V0, A[0], None)
    np.testing.assert_allclose(u_nt, u_cg, atol=1e-7 * max(1.0, float(np.abs(u_cg).max())))
    tr = f.trajectory(cg.U, t, Q0, V0)
    np.testing.assert_allclose(X[:, :3], tr.q, atol=1e-8)
    np.testing.assert_allclose(A, f.unpack(cg.U)[0], atol=1e-7)
    assert s.cost(t, X, A) == pytest.approx(tr.cost, rel=1e-9)


def test_passive_joint_and_floating_base():
    """With a passive joint (the planar arm) and on SE(3) (a floating arm's centre of mass, a frame
    velocity and its angular momentum about the centre of mass), the two solvers still agree."""
    _, problem = _tip_problem(passive=[2])
    f, cg, s, X, A = _solve_both(problem, 0.0, Q0, V0)
    np.testing.assert_allclose(s.stages.control(Q0, V0, A[0], None), f.control(cg.U, Q0, V0), atol=1e-7)
    robot = floating_arm(2)
    m = robot.model
    fr = m.addJointFrame(m.njoints - 1, 0)
    m.addFrame(pin.Frame("tool", m.njoints - 1, fr, pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.3])),
                         pin.FrameType.OP_FRAME))
    stage = Cost().configuration(1.0).velocity(0.5).acceleration(0.01).torque(1e-3) \
        .center_of_mass(10.0, np.array([0.05, 0.0, 0.1])).frame_velocity("tool", 1.0, np.array([0.0, 0.1, 0.0])) \
        .centroidal_momentum(0.5, np.array([0.0, 0.05, 0.0]), part="angular")
    terminal = Cost(terminal=True).configuration(1.0).velocity(1.0).frame_position("tool", 10.0,
                                                                                  np.array([0.1, 0.1, 0.5]))
    problem = Problem(robot, stage, terminal, Horizon(N=6, Tf=0.3, alpha=None))
    rng = np.random.default_rng(3)
    q = pin.integrate(m, pin.neutral(m), 0.2 * rng.standard_normal(robot.nv))
    v = 0.2 * rng.standard_normal(robot.nv)
    f, cg, s, X, A = _solve_both(problem, 0.0, q, v)
    np.testing.assert_allclose(s.stages.control(q, v, A[0], None), f.control(cg.U, q, v), atol=1e-6)


def test_newton_gradient_and_gauss_newton_hessian_of_the_task_terms():
    """The KKT blocks' task parts: g against central differences of the cost in each node's (q, v), and
    the task rows of the factor Ju with their weight."""
    robot, problem = _tip_problem(N=3, extra=True)
    s = NewtonRiccati(problem)
    rng = np.random.default_rng(5)
    X = 0.5 * rng.standard_normal(s.X.shape)
    A = 0.5 * rng.standard_normal(s.A.shape)
    t = 0.2
    b = s.linearize(t, X, A, X[0, :3], X[0, 3:])
    assert b.cost == pytest.approx(s.cost(t, X, A), rel=1e-12)
    nv, N, dt = 3, s.N, b.dtau
    for i in range(N + 1):
        def J_of(x, i=i):
            Xp = X.copy()
            Xp[i] = x
            return s.cost(t, Xp, A)
        g_fd = numdiff(J_of, X[i])
        g = b.gT if i == N else dt * b.g[i, :2 * nv]
        np.testing.assert_allclose(g, g_fd, atol=1e-7 * max(1.0, float(np.abs(g_fd).max())))
    # the factor rows below Ju's are the task residuals' Jacobians, weighted by their blkdiag
    m = s._tasks.dim
    assert b.Ju.shape[1] == nv + m and b.Wu.shape == (nv + m, nv + m)
    _, _, Jt = s._tasks.evaluate(X[:N, :3], X[:N, 3:], s._task_refs(s._refs(t))[0])
    np.testing.assert_array_equal(b.Ju[:, nv:, :2 * nv], Jt)
    assert not np.any(b.Ju[:, nv:, 2 * nv:])


@pytest.mark.parametrize("solver", ["newton", pytest.param("cgmres", marks=pytest.mark.slow)])
def test_tip_reaches_the_target_in_closed_loop(solver):
    """1.5 s at 500 Hz on the Pinocchio plant: the tip ends within 2 % of its initial distance (1.15 m) to
    the target (measured: 1.1 cm with either solver; the C/GMRES run takes ~5 s)."""
    robot, problem = _tip_problem(N=10)
    if solver == "newton":
        ctl = NewtonRiccati(problem, NewtonSettings(sampling_period=2e-3))
    else:
        ctl = CGMRES(InverseDynamicsFormulation(problem), CGMRESSettings(sampling_period=2e-3, kmax=10))
    plant = PinocchioPlant(robot)
    q0 = np.array([0.3, -0.4, 0.5])
    log = simulate(plant, ctl, q0, np.zeros(3), duration=1.5, sampling_period=2e-3)
    m, d = robot.model, robot.create_data()
    fid = m.getFrameId("tip")
    pin.framesForwardKinematics(m, d, log.q[-1])
    err = np.linalg.norm(d.oMf[fid].translation - TARGET)
    pin.framesForwardKinematics(m, d, q0)
    assert err < 0.02 * np.linalg.norm(d.oMf[fid].translation - TARGET)


def test_forward_dynamics_formulation_refuses_task_terms():
    _, problem = _tip_problem()
    with pytest.raises(NotImplementedError, match="task-space cost terms"):
        ForwardDynamicsFormulation(problem)


@pytest.mark.slow
def test_anymal_standing_with_a_centre_of_mass_target():
    """ANYmal on four point contacts with task-space terms added to its standing cost (a centre-of-mass
    target, the base's placement and velocity): the two solvers reach the same KKT point (the ID
    formulation on its numpy contact path; ~20 s, most of it C/GMRES's finite-difference products)."""
    from idmpc.experiments.anymal import AnymalSettings, build_problem
    from idmpc.robot.anymal import anymal, standing_configuration
    robot = anymal()
    q0 = standing_configuration(robot=robot)
    problem, _refs = build_problem(AnymalSettings(N=6), robot, q0)
    m, d = robot.model, robot.create_data()
    c0 = pin.centerOfMass(m, d, q0).copy()
    pin.framesForwardKinematics(m, d, q0)
    M0 = d.oMf[m.getFrameId("base")].copy()
    M0.translation += np.array([0.0, 0.0, -0.02])
    stage = Cost(list(problem.stage_cost)).center_of_mass(100.0, c0 + np.array([0.01, 0.0, -0.02])) \
        .frame_placement("base", [10.0, 10.0, 10.0, 5.0, 5.0, 5.0], M0).frame_velocity("base", 1.0)
    terminal = Cost(list(problem.terminal_cost), terminal=True).center_of_mass(100.0, c0)
    problem = Problem(robot, stage, terminal, problem.horizon, contacts=problem.contacts,
                      baumgarte=problem.baumgarte)
    assert InverseDynamicsFormulation(problem)._kern is None
    s, f, res, cg, t, q, v = solve_anymal_standing(problem, q0)
    X, A, F = s.unpack(res.U)
    a, fo, *_ = f.unpack_all(cg.U)
    np.testing.assert_allclose(A, a, atol=1e-6)
    np.testing.assert_allclose(F, fo, atol=1e-4)
    np.testing.assert_allclose(s.stages.control(q, v, A[0], F[0]),
                               f.control(cg.U, q, v), atol=1e-4)


def test_without_task_terms_the_compiled_paths_stay():
    """A problem without task-space terms keeps the ID formulation's fast path and the Newton solver's
    factors (no task rows); a terminal cost given as a stage Cost keeps its task terms."""
    from idmpc.problem import quadratic_problem
    robot = planar_arm(3)
    p = quadratic_problem(robot, np.zeros(3), 1.0, 0.1, 0.01, 1e-3, Horizon(N=5, Tf=0.5, alpha=None))
    assert not p.has_task_costs
    assert InverseDynamicsFormulation(p).fast
    s = NewtonRiccati(p)
    assert s._tasks is None and s._tasks_T is None
    b = s.linearize(0.0, s.X, s.A, Q0, V0)
    assert b.Ju.shape[1] == 3 and b.Wu is s._Wu
    p = Problem(robot, Cost().torque(1e-3), Cost().frame_position("tip", 1.0, TARGET), Horizon(N=5, Tf=0.5))
    assert p.terminal_cost.terminal and len(p.terminal_cost.tasks) == 1 and p.has_task_costs
