"""The gait controller: the sequence sampled at the horizon's stage times, and the touchdown treatment
(Baumgarte's stance rows from the first stance stage see the foot's touchdown velocity)."""

import numpy as np
import pinocchio as pin
import pytest

from idmpc.gait import Command, GaitController, GaitSettings
from idmpc.robot.anymal import FOOT_FRAMES, STANDING_JOINTS, anymal, standing_configuration

N, T = 8, 0.2


@pytest.fixture(scope="module")
def robot():
    return anymal()


def controller(robot, q0, k_v=40.0, k_q=400.0):
    gs = GaitSettings(t_start=0.05, cycles=4, swing_time=0.1, stance_time=0.1)
    return GaitController(robot, FOOT_FRAMES, gs, Command(0.2), q0, STANDING_JOINTS, N=N, T=T, k_v=k_v, k_q=k_q)


def test_stage_sets_follow_the_sequence(robot):
    """At each update the solver's stage sets and targets are the sequence's at t + i T / N: a switch
    inside the horizon moves forward as time goes on; no re-initialisation across lift-off."""
    q0 = standing_configuration(robot=robot)
    v0 = np.zeros(robot.nv)
    c = controller(robot, q0)
    c.init(0.0, q0, v0)
    seen_switch = 0
    for k in range(1, 30):
        t = k * 2.5e-3
        c.update(t, q0, v0)
        ti = t + (T / N) * np.arange(N)
        active, P = c.planner.seq.sets_at(ti)
        np.testing.assert_array_equal(c.solver.stages.active, active)
        np.testing.assert_array_equal(c.solver.stages.stage_targets()[0], P)
        seen_switch += bool((active != active[:1]).any())
        assert np.isfinite(c.info.residual_norm)
    assert seen_switch > 5
    # the swing feet carry no force in the solution (held at zero by the rows f_c = 0)
    F = c.solver.F.reshape(N, 4, 3)
    np.testing.assert_array_equal(F[~c.solver.stages.active], 0.0)


def test_touchdown_stage_sees_the_foot_velocity(robot):
    """Stage 3 is LF's first stance stage (LF in swing at stages 0-2): its rows of Psi are
    a_c + k_v v_c + k_q (p - p_ref) at the touchdown state, the foot still moving (Pinocchio's classical
    acceleration, velocity and placement of the foot frame, world-aligned), so the stance rows drive the
    touchdown velocity to zero from there; the swing stages' rows are f_c = 0."""
    k_v, k_q = 30.0, 200.0
    rng = np.random.default_rng(3)
    q = standing_configuration(robot=robot)
    q[7:] += 0.05 * rng.standard_normal(12)
    v = 0.3 * rng.standard_normal(robot.nv)
    a = rng.standard_normal(robot.nv)
    c = controller(robot, standing_configuration(robot=robot), k_v, k_q)
    s = c.solver
    active = np.ones((N, 4), dtype=bool)
    active[:3, 0] = False
    s.set_contact_sets(active)
    model, data = robot.model, robot.model.createData()
    fid = model.getFrameId(FOOT_FRAMES[0])
    pin.forwardKinematics(model, data, q, v, a)
    pin.updateFramePlacements(model, data)
    p = data.oMf[fid].translation.copy()
    vel = pin.getFrameVelocity(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear
    acc = pin.getFrameClassicalAcceleration(model, data, fid, pin.LOCAL_WORLD_ALIGNED).linear
    assert np.linalg.norm(vel) > 0.1
    P = np.tile(p, (N, 4, 1))
    P[:, 0] -= [0.0, 0.0, 0.01]  # the foothold 1 cm below the foot
    s.set_contact_targets(P)
    X = np.tile(np.concatenate([q, v]), (N + 1, 1))
    A = np.tile(a, (N, 1))
    F = rng.standard_normal((N, 12))
    F[~s.stages.active_forces] = 0.0
    F[1, :3] = 0.7  # a swing stage's force that is not zero shows in its rows f_c = 0
    _, _, rows = s.constraints(0.0, X, A, q, v, F)
    psi = rows[:, robot.n_passive:robot.n_passive + 12]
    expect = acc + k_v * vel + k_q * (p - P[3, 0])
    np.testing.assert_allclose(psi[3, :3], expect, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(psi[1, :3], 0.7)
    np.testing.assert_allclose(psi[0, :3], 0.0)


def test_inequalities_reach_the_problem(robot):
    """The gait problem takes the friction cones and torque limits it is given (the solver treats them once
    it supports inequalities)."""
    from idmpc.gait import build_gait_problem
    from idmpc.gait.generator import GaitPlanner
    from idmpc.problem import FrictionCone, TorqueLimits
    q0 = standing_configuration(robot=robot)
    pl = GaitPlanner(robot, FOOT_FRAMES, GaitSettings(cycles=1), Command(), q0)
    ineq = [FrictionCone(mu=1.0), TorqueLimits(lower=-40.0, upper=40.0)]
    p = build_gait_problem(robot, FOOT_FRAMES, pl, STANDING_JOINTS, N=N, T=T, inequalities=ineq)
    assert [type(g) for g in p.inequalities] == [FrictionCone, TorqueLimits]
    assert p.n_inequalities == 4 * 5 + 2 * 12
