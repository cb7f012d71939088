"""The compiled kernels of the frame task terms against Pinocchio's own functions (log6, Jlog6,
getFrameJacobian), which they do not call."""

import numpy as np
import pinocchio as pin
import pytest

from idmpc.robot.library import load
from idmpc.stage._task_kernels import placement_residuals
from idmpc.stage.task_space import HorizonKinematics
from tests.conftest import floating_arm


def _assert_pinocchios(hk, m, fid, Q):
    """hk's placements and Jacobians of frame fid at the configurations Q are Pinocchio's, one at a time."""
    d = m.createData()
    for k in range(len(Q)):
        pin.computeJointJacobians(m, d, Q[k])
        pin.updateFramePlacements(m, d)
        np.testing.assert_allclose(hk.placements(fid)[k], d.oMf[fid].homogeneous, atol=1e-12)
        for local, rf in ((True, pin.LOCAL), (False, pin.LOCAL_WORLD_ALIGNED)):
            np.testing.assert_allclose(hk.jacobians(fid, local)[k], pin.getFrameJacobian(m, d, fid, rf), atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-7, 1e-3, 0.02, 0.7, 2.5, 3.1, np.pi - 1e-6])
def test_placement_log_and_jacobian_match_pinocchio(angle, rng):
    K, n = 4, 5
    M = np.array([pin.SE3.Random().homogeneous for _ in range(K)])
    Mref = np.empty_like(M)
    for k in range(K):
        axis = rng.standard_normal(3)
        axis /= np.linalg.norm(axis)
        err = pin.SE3(pin.exp3(angle * axis), rng.standard_normal(3))
        Mref[k] = (pin.SE3(M[k]) * err.inverse()).homogeneous
    Jl = rng.standard_normal((K, 6, n))
    r, J = np.empty((K, 6)), np.empty((K, 6, n))
    placement_residuals(M, Mref, Jl, True, r, J)
    r_only = np.empty((K, 6))
    placement_residuals(M, Mref, np.zeros((0, 6, 0)), False, r_only, np.zeros((0, 6, 0)))
    for k in range(K):
        err = pin.SE3(Mref[k]).actInv(pin.SE3(M[k]))
        np.testing.assert_allclose(r[k], pin.log6(err).vector, atol=1e-9)
        np.testing.assert_allclose(r_only[k], r[k], atol=0)
        # Pinocchio's closed form of Jlog6 loses ~eps/theta^4 in one coefficient between 1e-5 and 1e-2 rad
        tol = 1e-6 if 1e-5 < angle < 1e-2 else 1e-8
        np.testing.assert_allclose(J[k], pin.Jlog6(err) @ Jl[k], atol=tol)


@pytest.mark.parametrize("robot_name", ["ur5", "floating"])
def test_frame_jacobians_match_get_frame_jacobian(robot_name):
    robot = load("ur5") if robot_name == "ur5" else floating_arm(3)
    m = robot.model
    frame = m.frames[-1].name
    fid = m.getFrameId(frame)
    K = 3
    Q = np.array([pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq)) for _ in range(K)])
    hk = HorizonKinematics(m, [fid])
    hk.load(Q, jacobian=True)
    _assert_pinocchios(hk, m, fid, Q)


def test_horizon_kinematics_without_jacobians_refuses_them():
    robot = load("ur5")
    fid = robot.frame_id("tool0")
    hk = HorizonKinematics(robot.model, [fid])
    hk.load(np.tile(robot.neutral(), (2, 1)), jacobian=False)
    with pytest.raises(RuntimeError, match="jacobian=True"):
        hk.jacobians(fid, local=True)


def test_placements_read_in_place_equal_those_of_pinocchios_se3_objects():
    """The frame placements from the horizon Data's oMi read in place (joint_placements) are those of the
    path through Pinocchio's SE3 objects, bit for bit (the path taken when oMi's storage is another)."""
    robot = floating_arm(3)
    m = robot.model
    fid = m.getFrameId(m.frames[-1].name)
    K = 4
    Q = np.array([pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq)) for _ in range(K)])
    hk = HorizonKinematics(m, [fid])
    pieces = hk.horizon(K)
    assert all(base is not None for *_, base in pieces)  # Pinocchio's oMi is one contiguous array here
    hk.load(Q, jacobian=False)
    fast = hk.placements(fid).copy()
    hk._models[K] = [(s, e, big, bd, None) for s, e, big, bd, _ in pieces]
    hk.load(Q, jacobian=False)
    np.testing.assert_array_equal(fast, hk.placements(fid))


def test_a_long_horizon_is_split_into_pieces_with_the_same_kinematics(monkeypatch):
    """K stages beyond HORIZON_DATA_MAX_NV // nv copies: balanced pieces, each with its own Data, giving
    the placements and Jacobians of one stage at a time (Pinocchio's, per configuration)."""
    import idmpc.stage.dynamics as dynamics
    robot = floating_arm(3)
    m = robot.model
    monkeypatch.setattr(dynamics, "HORIZON_DATA_MAX_NV", 2 * m.nv)  # two copies per piece
    fid = m.getFrameId(m.frames[-1].name)
    K = 5
    Q = np.array([pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq)) for _ in range(K)])
    hk = HorizonKinematics(m, [fid])
    pieces = hk.horizon(K)
    assert [(s, e) for s, e, *_ in pieces] == [(0, 2), (2, 4), (4, 5)]
    assert len({id(bd) for *_, bd, _ in pieces}) == 3
    hk.load(Q, jacobian=True)
    _assert_pinocchios(hk, m, fid, Q)
