"""StageInequalities: g and G_z in z = (dq, dv, da, df), the torque rows through StageModel's Ju, against
central differences of g(t, q, v, a, ID(q, v, a, f) - d, f)."""

import numpy as np
import pinocchio as pin
import pytest

from idmpc import planar_arm
from idmpc.problem import (
    Cost,
    FrictionCone,
    Horizon,
    Inequality,
    JointPositionLimits,
    JointVelocityLimits,
    LinearInequality,
    Problem,
    TorqueLimits,
)
from idmpc.stage import StageInequalities, StageModel
from idmpc.utils.numdiff import numdiff
from tests.stage.test_contact_kinematics import contact_problem


def _torque_squared():
    """A nonlinear row in u (so G_u depends on u): u_7² + u_8² <= 4."""
    def fun(t, q, v, a, u, f):
        return np.array([u[-2] ** 2 + u[-1] ** 2 - 4.0])

    def jac(t, q, v, a, u, f):
        J = np.zeros((1, len(u)))
        J[0, -2:] = 2 * u[-2:]
        return {"u": J}

    return Inequality(fun, jac, variables="u", name="torque_norm")


def _with(problem, inequalities):
    return Problem(problem.robot, problem.stage_cost, problem.terminal_cost, problem.horizon,
                   contacts=problem.contacts, baumgarte=problem.baumgarte, inequalities=inequalities)


def _cases(which):
    if which == "contacts":
        robot, base = contact_problem(False)
        ineq = [TorqueLimits(limit=[3.0, 4.0]), JointVelocityLimits(limit=2.0),
                JointPositionLimits(lower=-0.5, upper=0.5), FrictionCone(0.6, name="pyramid"),
                FrictionCone([0.4, 0.7], cone="exact", min_normal_force=1.0, name="cone"), _torque_squared(),
                LinearInequality(Au=np.ones((1, 8)), Af=np.ones((1, 6)), b=[2.0]),
                # one nonzero per u row: the chain rule as scaled rows of Ju
                LinearInequality(Au=np.array([[0, 0, 0, 0, 0, 0, 2.0, 0], [0, 0, 0, 0, 0, 0, 0, -3.0]]),
                                 Av=np.ones((2, 8)), b=[1.0, 2.0], name="scaled_torques")]
    else:
        robot = planar_arm(3, passive=[2])
        stage = Cost().configuration(1.0, np.zeros(3)).velocity(0.1).acceleration(0.01).torque(1e-3)
        base = Problem(robot, stage, Cost(terminal=True).velocity(0.1), Horizon(N=4, Tf=1.0, alpha=None))
        ineq = [TorqueLimits(limit=[3.0, 4.0]), JointVelocityLimits(limit=2.0), _torque_squared(),
                LinearInequality(Aq=np.ones((1, 3)), Au=np.eye(1, 3), b=[1.0])]
    return robot, _with(base, ineq)


@pytest.mark.parametrize("which", ["contacts", "no-contacts"])
@pytest.mark.parametrize("disturbance", [False, True], ids=["d=0", "d"])
def test_total_jacobian_matches_central_differences(which, disturbance, rng):
    robot, problem = _cases(which)
    N = problem.horizon.N
    sm = StageModel(problem, N)
    si = StageInequalities(problem, N)
    nv, nf = robot.nv, sm.nf
    Q = np.array([pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq)) for _ in range(N)])
    V, A = rng.standard_normal((N, nv)), rng.standard_normal((N, nv))
    F = 3.0 * rng.standard_normal((N, nf)) + (np.tile([0.0, 0.0, 4.0], nf // 3) if nf else 0.0)
    if nf:
        sm.targets.fix(Q[0])
    if disturbance:
        sm.set_disturbance(rng.standard_normal(nv))
    t = np.linspace(0.0, 0.3, N)
    U, _psi, Ju, _Jpsi = sm.linearize(Q, V, A, F)
    G, Gz = si.linearize(t, Q, V, A, U, F, Ju)
    assert G.shape == (N, problem.n_inequalities) and Gz.shape == (N, problem.n_inequalities, 3 * nv + nf)
    np.testing.assert_allclose(si.values(t, Q, V, A, sm.values(Q, V, A, F)[0], F), G, atol=1e-12)
    assert len(si.row_names) == problem.n_inequalities
    assert set(si.kinds) >= {"torque", "velocity", "user", "linear"}

    for i in range(N):
        f = F[i] if nf else None

        def g(q, v, a, fi):
            u = sm.control(q, v, a, fi)
            return si.values(t[i:i + 1], q[None], v[None], a[None], u[None], None if fi is None else fi[None])[0]

        fd = [numdiff(lambda x: g(x, V[i], A[i], f), Q[i], model=robot.model),
              numdiff(lambda x: g(Q[i], x, A[i], f), V[i]),
              numdiff(lambda x: g(Q[i], V[i], x, f), A[i])]
        if nf:
            fd.append(numdiff(lambda x: g(Q[i], V[i], A[i], x), F[i]))
        fd = np.concatenate(fd, axis=1)
        np.testing.assert_allclose(Gz[i], fd, atol=1e-6 * max(1.0, np.abs(fd).max()))


def test_torque_rows_are_rows_of_ju(rng):
    """TorqueLimits' Jacobian is +-rows of the stage's Ju on the actuated dofs (u is ID - d)."""
    robot, base = _cases("contacts")
    problem = _with(base, [TorqueLimits(limit=[3.0, 4.0])])
    N, nv = problem.horizon.N, robot.nv
    sm, si = StageModel(problem, N), StageInequalities(problem, N)
    Q = np.array([pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq)) for _ in range(N)])
    V, A, F = rng.standard_normal((N, nv)), rng.standard_normal((N, nv)), rng.standard_normal((N, sm.nf))
    sm.targets.fix(Q[0])
    U, _, Ju, _ = sm.linearize(Q, V, A, F)
    G, Gz = si.linearize(np.zeros(N), Q, V, A, U, F, Ju)
    np.testing.assert_allclose(G, np.concatenate([U[:, 6:] - [3.0, 4.0], -np.array([3.0, 4.0]) - U[:, 6:]], axis=1))
    np.testing.assert_array_equal(Gz, np.concatenate([Ju[:, 6:], -Ju[:, 6:]], axis=1))


def test_no_inequalities():
    robot, base = _cases("no-contacts")
    problem = _with(base, [])
    si = StageInequalities(problem, 4)
    z = np.zeros((4, 3))
    G, Gz = si.linearize(np.zeros(4), np.zeros((4, 3)), z, z, z, None, np.zeros((4, 3, 9)))
    assert G.shape == (4, 0) and Gz.shape == (4, 0, 9)
    assert si.values(np.zeros(4), np.zeros((4, 3)), z, z, z, None).shape == (4, 0)


def test_terminal_rows_are_the_state_components(rng):
    """At x_N: the position and velocity limits only, G_x against central differences (q through pin.integrate)."""
    robot, base = _cases("contacts")
    problem = _with(base, [TorqueLimits(limit=3.0), JointPositionLimits(lower=-0.5, upper=0.5),
                           JointVelocityLimits(limit=2.0), FrictionCone(0.5)])
    si = StageInequalities(problem, problem.horizon.N)
    assert [g.name for g in si.state_components] == ["position_limits", "velocity_limits"]
    assert si.m_terminal == 8
    q = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    v = rng.standard_normal(robot.nv)
    G, Gx = si.terminal(0.2, q, v)
    np.testing.assert_allclose(G, np.concatenate([q[7:] - 0.5, -0.5 - q[7:], v[6:] - 2.0, -2.0 - v[6:]]))
    fd = np.concatenate([numdiff(lambda x: si.terminal(0.2, x, v)[0], q, model=robot.model),
                         numdiff(lambda x: si.terminal(0.2, q, x)[0], v)], axis=1)
    np.testing.assert_allclose(Gx, fd, atol=1e-8)
