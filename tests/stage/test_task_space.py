"""The task-space cost terms: values and derivatives against central differences, bad input."""

import numpy as np
import pinocchio as pin
import pytest

from idmpc import Robot, planar_arm
from idmpc.problem import (
    CenterOfMassCost,
    CenterOfMassVelocityCost,
    CentroidalMomentumCost,
    Cost,
    FramePlacementCost,
    FramePositionCost,
    FrameVelocityCost,
    Horizon,
    Problem,
    vectorized,
)
from idmpc.stage import TaskSpaceCosts
from idmpc.utils.numdiff import numdiff
from tests.conftest import floating_arm


def floating_arm_with_tool() -> Robot:
    """The floating arm of the tests with a tool frame, offset from the last joint."""
    m = floating_arm(2).model
    j = m.njoints - 1
    parent = m.addJointFrame(j, 0)
    m.addFrame(pin.Frame("tool", j, parent, pin.SE3(pin.rpy.rpyToMatrix(0.3, -0.2, 0.5), np.array([0.05, 0.0, 0.3])),
                         pin.FrameType.OP_FRAME))
    return Robot.from_model(m)


def _placement_ref():
    return pin.SE3(pin.rpy.rpyToMatrix(0.4, 0.1, -0.7), np.array([0.2, -0.1, 0.5]))


def _terms(frame):
    W6 = np.diag([1.0, 2.0, 3.0, 0.5, 0.7, 0.9])
    A = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.1], [0.0, 0.1, 0.5]])
    return [
        FramePositionCost(frame, A, np.array([0.3, -0.2, 0.4])),
        FramePlacementCost(frame, W6, _placement_ref()),
        FrameVelocityCost(frame, 2.0, np.array([0.1, 0.2, -0.3]), part="linear"),
        FrameVelocityCost(frame, [1.0, 2.0, 3.0], np.array([0.4, 0.0, -0.1]), part="angular"),
        FrameVelocityCost(frame, W6, np.arange(6.0) / 10, part="spatial", reference_frame="local"),
        CenterOfMassCost(A, np.array([0.1, 0.0, 0.2])),
        CenterOfMassVelocityCost(1.5, np.array([0.05, -0.1, 0.0])),
        CentroidalMomentumCost(W6, np.array([0.1, -0.2, 0.3, 0.0, 0.05, -0.1])),
        CentroidalMomentumCost([1.0, 2.0, 0.5], np.array([0.2, 0.0, -0.1]), part="angular"),
    ]


ROBOTS = {"planar_arm": (lambda: planar_arm(3), "tip"), "floating_arm": (floating_arm_with_tool, "tool")}


@pytest.mark.parametrize("which", list(ROBOTS))
@pytest.mark.parametrize("k", range(9), ids=["position", "placement", "linear_velocity", "angular_velocity",
                                             "spatial_local_velocity", "com", "com_velocity",
                                             "centroidal_momentum", "angular_momentum"])
def test_residual_jacobian_and_gradient_match_central_differences(which, k, rng):
    make, frame = ROBOTS[which]
    robot = make()
    term = _terms(frame)[k].bind(robot)
    tasks = TaskSpaceCosts(robot, [term])
    m, nv = robot.model, robot.nv
    q = pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq))
    v = rng.standard_normal(nv)
    refs = tasks.references(np.zeros(1))

    def res(q_, v_):
        return tasks.evaluate(q_[None], v_[None], refs, jacobian=False)[1][0]

    def val(q_, v_):
        return tasks.value(q_[None], v_[None], refs)[0]

    values, r, J = tasks.evaluate(q[None], v[None], refs)
    # the value is 0.5 rᵀ W r of the residual
    assert values[0] == pytest.approx(0.5 * r[0] @ term.weight.matrix @ r[0], rel=1e-14)
    Jq = numdiff(lambda x: res(x, v), q, model=m)
    Jv = numdiff(lambda x: res(q, x), v)
    scale = max(1.0, float(np.abs(J).max()))
    np.testing.assert_allclose(J[0, :, :nv], Jq, atol=1e-7 * scale)
    np.testing.assert_allclose(J[0, :, nv:], Jv, atol=1e-7 * scale)
    if not term.uses_velocity:
        assert not np.any(J[0, :, nv:])
    g = tasks.gradient(r, J)[0]
    gq = numdiff(lambda x: val(x, v), q, model=m)
    gv = numdiff(lambda x: val(q, x), v)
    np.testing.assert_allclose(g, np.concatenate([gq, gv]), atol=1e-7 * max(1.0, float(np.abs(g).max())))


def test_residual_values_by_hand():
    """The residuals against the kinematics computed directly: position, the SE(3) log, the centre of mass."""
    robot = planar_arm(3)
    m, d = robot.model, robot.create_data()
    q, v = np.array([0.3, -0.5, 0.8]), np.array([0.2, 0.1, -0.4])
    fid = m.getFrameId("tip")
    pin.forwardKinematics(m, d, q, v)
    pin.updateFramePlacements(m, d)
    M = d.oMf[fid]
    M_ref = _placement_ref()
    p_ref = np.array([0.3, -0.2, 0.4])
    terms = [FramePositionCost("tip", 1.0, p_ref), FramePlacementCost("tip", 1.0, M_ref),
             FrameVelocityCost("tip", 1.0), CenterOfMassCost(1.0), CenterOfMassVelocityCost(1.0),
             CentroidalMomentumCost(1.0)]
    tasks = TaskSpaceCosts(robot, [t.bind(robot) for t in terms])
    _, r, _ = tasks.evaluate(q[None], v[None], tasks.references(np.zeros(1)), jacobian=False)
    c = pin.centerOfMass(m, robot.create_data(), q)
    vlin = pin.getFrameVelocity(m, d, fid, pin.LOCAL_WORLD_ALIGNED).linear
    dc = robot.create_data()
    pin.centerOfMass(m, dc, q, v)
    # the centroidal momentum by its definition: m ċ and the angular momentum of the links about the CoM,
    # each link's spatial momentum I_i v_i (in the world) moved to the CoM
    mass = sum(m.inertias[j].mass for j in range(1, m.njoints))
    k_G = np.zeros(3)
    for j in range(1, m.njoints):
        Y, oMi = m.inertias[j], d.oMi[j]
        h_j = oMi.act(Y * d.v[j])  # the link's momentum, world frame, about the world origin
        k_G += h_j.angular - np.cross(c, h_j.linear)
    expect = np.concatenate([M.translation - p_ref, pin.log6(M_ref.inverse() * M).vector, vlin, c, dc.vcom[0],
                             mass * dc.vcom[0], k_G])
    np.testing.assert_allclose(r[0], expect, atol=1e-12)
    # at the reference placement the log vanishes
    t = FramePlacementCost("tip", 1.0, M).bind(robot)
    one = TaskSpaceCosts(robot, [t])
    assert np.abs(one.evaluate(q[None], v[None], one.references(np.zeros(1)), jacobian=False)[1]).max() < 1e-12


def test_time_varying_references():
    """A callable reference is evaluated at each stage time; a vectorized one once for all of them;
    a placement reference may be a callable returning SE3."""
    robot = planar_arm(3)
    times = np.array([0.0, 0.1, 0.25])

    def circle(t):
        return np.array([0.1 * np.cos(t), 0.1 * np.sin(t), 2.0])

    @vectorized
    def circle_v(t):
        return np.stack([0.1 * np.cos(t), 0.1 * np.sin(t), 2.0 + 0 * t], axis=1)

    a = FramePositionCost("tip", 1.0, circle).bind(robot)
    b = FramePositionCost("tip", 1.0, circle_v).bind(robot)
    c = FramePlacementCost("tip", 1.0, lambda t: pin.SE3(np.eye(3), circle(t))).bind(robot)
    assert a.time_varying and b.vectorized
    np.testing.assert_allclose(a.references(times), [circle(t) for t in times])
    np.testing.assert_allclose(b.references(times), a.references(times))
    np.testing.assert_allclose(c.references(times)[:, :3, 3], a.references(times))


def test_unknown_frame_names_it_and_lists_known_frames():
    robot = planar_arm(3)
    stage = Cost().frame_position("gripper", 1.0).torque(1e-3)
    with pytest.raises(ValueError, match=r"unknown frame 'gripper'.*known frames include: .*tip"):
        Problem(robot, stage, Cost(terminal=True), Horizon(N=5, Tf=0.5, alpha=None))
    with pytest.raises(ValueError, match="unknown frame 'hand'"):
        FrameVelocityCost("hand", 1.0).bind(robot)


@pytest.mark.parametrize("term, message", [
    (lambda: FramePositionCost("tip", 1.0, np.zeros(2)), r"reference must have shape \(3,\)"),
    (lambda: FramePositionCost("tip", [1.0, 2.0], None), "weight vector must have 3 entries"),
    (lambda: FramePlacementCost("tip", 1.0, 2 * np.eye(4)), "rigid transform"),
    (lambda: FramePositionCost("tip", 1.0, np.array([0.0, np.nan, 0.0])), "NaN"),
    (lambda: FramePositionCost("tip", 1.0, lambda t: np.zeros(4)), r"shape \(3,\)"),
    (lambda: FrameVelocityCost("tip", 1.0, part="twist"), "part must be one of"),
    (lambda: FrameVelocityCost("tip", 1.0, reference_frame="world"), "reference_frame must be one of"),
])
def test_bad_terms(term, message):
    with pytest.raises(ValueError, match=message):
        term().bind(planar_arm(3))


@pytest.mark.parametrize("pieces, in_place", [(1, True), (2, True), (2, False)])
def test_position_terms_of_several_frames_at_once_against_pinocchio(pieces, in_place, rng, monkeypatch):
    """Frame position terms of several frames (one on the universe), a placement term between them,
    evaluated together over K stages (on one horizon model, or on two pieces, the placements and joint
    Jacobians gathered from both; the placements read in place from the Data or, where oMi is not one
    array, through Pinocchio's SE3 objects): each term's rows against Pinocchio's frame placement and
    world-aligned Jacobian at each stage."""
    import idmpc.stage.dynamics as dynamics
    import idmpc.stage.task_space as task_space
    robot = floating_arm_with_tool()
    m, nv = robot.model, robot.nv
    if pieces == 2:
        monkeypatch.setattr(dynamics, "HORIZON_DATA_MAX_NV", 2 * nv)  # K = 3 stages: pieces of 2 and 1
    if not in_place:
        def not_one_array(items, n, what):
            raise task_space.LayoutError(what)
        monkeypatch.setattr(task_space, "se3_array_base", not_one_array)
    frames = ["tool", "universe", m.frames[m.nframes - 2].name]
    refs_p = [rng.standard_normal(3) for _ in frames]
    terms = [FramePositionCost(frames[0], 1.0, refs_p[0]), FramePlacementCost("tool", 1.0, _placement_ref()),
             FramePositionCost(frames[1], 2.0, refs_p[1]), FramePositionCost(frames[2], 0.5, refs_p[2])]
    tasks = TaskSpaceCosts(robot, [t.bind(robot) for t in terms])
    K = 3
    Q = np.array([pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq)) for _ in range(K)])
    V = rng.standard_normal((K, nv))
    refs = tasks.references(np.zeros(K))
    values, r, J = tasks.evaluate(Q, V, refs)
    values_only = tasks.value(Q, V, refs)
    np.testing.assert_array_equal(values_only, values)
    assert len(tasks.horizon_kinematics.horizon(K)) == pieces
    assert (tasks.horizon_kinematics._placement_plan(K)[3] is not None) == in_place
    d = m.createData()
    rows = {0: slice(0, 3), 2: slice(9, 12), 3: slice(12, 15)}
    for k in range(K):
        pin.computeJointJacobians(m, d, Q[k])
        pin.updateFramePlacements(m, d)
        for j, fr in zip((0, 2, 3), frames):
            fid = m.getFrameId(fr)
            np.testing.assert_allclose(r[k, rows[j]], d.oMf[fid].translation - refs_p[(0, 2, 3).index(j)], atol=1e-12)
            Jf = pin.getFrameJacobian(m, d, fid, pin.LOCAL_WORLD_ALIGNED)[:3]
            np.testing.assert_allclose(J[k, rows[j], :nv], Jf, atol=1e-12)
            assert not np.any(J[k, rows[j], nv:])
