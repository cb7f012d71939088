"""MujocoPlant and mjmodel_from_robot against Pinocchio's own dynamics."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from idmpc.closedloop.mujoco_plant import MujocoPlant, mjmodel_from_robot, mujoco
from idmpc.closedloop.pinocchio_plant import PinocchioPlant
from idmpc.robot import Robot, planar_arm

# Both plants integrate with RK4 (MuJoCo at 0.5 ms, Pinocchio at 0.1 ms), so they differ
# only by truncation and rounding errors. Measured after the runs below: 2e-12 on the
# arm, 3e-13 on the fixed random chain, 9e-9 on the free-flyer chain (MuJoCo and
# Pinocchio integrate the quaternion differently within an RK4 step). A model mismatch
# is orders of magnitude larger: on the arm, a 1e-4 relative error in one link's
# inertia moves the state by 1.3e-5 after 0.3 s, a 1 mm centre-of-mass offset by 8e-4,
# and a wrong axis, frame or velocity convention by O(1). 1e-7 sits between the two,
# a decade above the free-flyer integration difference.
STATE_TOL = 1e-7


def _run(plant, q0, v0, u, duration, dt=1e-3):
    plant.reset(q0, v0)
    for _ in range(int(round(duration / dt))):
        plant.step(u, dt)
    return plant.state()


def _box_inertia(rng) -> pin.Inertia:
    """A physically valid random inertia: a rotated box with an offset centre of mass."""
    mass = rng.uniform(0.5, 2.0)
    a, b, c = rng.uniform(0.05, 0.5, size=3)
    diag = mass / 12.0 * np.array([b**2 + c**2, a**2 + c**2, a**2 + b**2])
    R = pin.exp3(rng.normal(size=3))
    return pin.Inertia(mass, rng.uniform(-0.3, 0.3, size=3), R @ np.diag(diag) @ R.T)


def _random_chain(rng, floating: bool = False) -> Robot:
    """A 3D chain exercising every supported joint type, with random placements and full inertias."""
    model = pin.Model()
    model.name = "chain"
    joints = [pin.JointModelRX(), pin.JointModelRevoluteUnaligned(rng.normal(size=3) / 2.0), pin.JointModelPY(),
              pin.JointModelRZ(), pin.JointModelPrismaticUnaligned(rng.normal(size=3)), pin.JointModelRY(),
              pin.JointModelPX(), pin.JointModelPZ()]
    parent = 0
    if floating:
        parent = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root_joint")
        model.appendBodyToJoint(parent, _box_inertia(rng), pin.SE3.Identity())
        joints = joints[:4]
    for k, joint in enumerate(joints):
        if hasattr(joint, "axis"):
            joint.axis = joint.axis / np.linalg.norm(joint.axis)
        placement = pin.SE3(pin.exp3(rng.normal(size=3)), rng.uniform(-0.5, 0.5, size=3))
        parent = model.addJoint(parent, joint, placement, f"j{k}")
        model.appendBodyToJoint(parent, _box_inertia(rng), pin.SE3.Identity())
    return Robot(model, passive=["j1"], name="chain")


def test_arm_matches_pinocchio_plant():
    robot = planar_arm(4, passive=[3])
    q0 = np.array([0.3, -0.5, 0.8, -0.2])
    v0 = np.array([0.5, -1.0, 0.7, 1.2])
    u = np.array([2.0, -1.0, 0.5, 3.0])
    q_mj, v_mj = _run(MujocoPlant(robot), q0, v0, u, 0.3)
    q_pin, v_pin = _run(PinocchioPlant(robot), q0, v0, u, 0.3)
    assert np.abs(q_mj - q0).max() > 0.05  # the arm really moved
    assert np.abs(q_mj - q_pin).max() < STATE_TOL
    assert np.abs(v_mj - v_pin).max() < STATE_TOL


@pytest.mark.parametrize("floating", [False, True], ids=["fixed", "free-flyer"])
def test_random_chain_matches_pinocchio_plant(floating):
    rng = np.random.default_rng(7 + floating)
    robot = _random_chain(rng, floating)
    q0 = pin.randomConfiguration(robot.model, -np.ones(robot.nq), np.ones(robot.nq))
    v0 = rng.normal(size=robot.nv)
    u = rng.normal(size=robot.nv) * 2.0
    q_mj, v_mj = _run(MujocoPlant(robot), q0, v0, u, 0.2)
    q_pin, v_pin = _run(PinocchioPlant(robot), q0, v0, u, 0.2)
    assert np.abs(pin.difference(robot.model, q_pin, q_mj)).max() < STATE_TOL
    assert np.abs(v_mj - v_pin).max() < STATE_TOL


def test_passive_joint_receives_no_torque():
    robot = planar_arm(4, passive=[3])
    plant = MujocoPlant(robot)
    assert plant.mjmodel.nu == 3  # no motor on joint4
    q0, v0 = np.array([0.1, 0.2, -0.3, 0.4]), np.zeros(4)
    u = np.array([1.0, -2.0, 0.5, 7.0])
    plant.reset(q0, v0)
    plant.step(u, 0.01)
    assert plant.applied_tau[3] == 0.0
    np.testing.assert_array_equal(plant.applied_tau[:3], u[:3])
    # the requested passive torque changes nothing
    other = MujocoPlant(robot)
    other.reset(q0, v0)
    other.step(np.array([1.0, -2.0, 0.5, -100.0]), 0.01)
    for a, b in zip(plant.state(), other.state()):
        np.testing.assert_array_equal(a, b)


def test_bad_torque_and_duration_raise():
    plant = MujocoPlant(planar_arm(3))
    with pytest.raises(ValueError, match="shape"):
        plant.step(np.zeros(4), 1e-3)
    with pytest.raises(ValueError, match="shape"):
        plant.step(np.zeros((3, 1)), 1e-3)
    with pytest.raises(ValueError, match="NaN"):
        plant.step(np.array([0.0, np.nan, 0.0]), 1e-3)
    with pytest.raises(ValueError, match="NaN"):
        plant.step(np.array([0.0, np.inf, 0.0]), 1e-3)
    with pytest.raises(ValueError, match="multiple"):
        plant.step(np.zeros(3), 7e-4)
    with pytest.raises(ValueError, match="positive"):
        plant.step(np.zeros(3), 0.0)
    with pytest.raises(ValueError):
        plant.reset(np.zeros(2), np.zeros(3))
    assert plant.time == 0.0


def test_time_and_reset():
    plant = MujocoPlant(planar_arm(2), timestep=1e-3, integrator="Euler")
    assert plant.describe() == {"plant": "mujoco", "timestep": 1e-3, "integrator": "Euler", "contacts": False}
    plant.reset(np.array([0.2, -0.1]), np.array([0.3, 0.0]), time=1.5)
    plant.step(np.zeros(2), 0.003)
    assert plant.time == pytest.approx(1.503)
    plant.reset(np.array([0.2, -0.1]), np.array([0.3, 0.0]))
    q, v = plant.state()
    np.testing.assert_array_equal(q, [0.2, -0.1])
    np.testing.assert_array_equal(v, [0.3, 0.0])
    q[0] = 5.0  # state() returns copies
    assert plant.state()[0][0] == 0.2


def test_model_mirrors_pinocchio():
    robot = planar_arm(3, passive=["joint1"])
    m = mjmodel_from_robot(robot, timestep=1e-3, integrator="implicitfast")
    assert m.opt.timestep == 1e-3
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    np.testing.assert_array_equal(m.opt.gravity, robot.model.gravity.linear)
    np.testing.assert_allclose(m.body_mass[1:], [1.0, 1.0, 1.0])
    assert m.nu == 2
    assert [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in range(m.nu)] == ["joint2", "joint3"]
    assert not m.dof_damping.any() and not m.dof_armature.any() and not m.dof_frictionloss.any()
    assert not m.jnt_limited.any()
    assert not m.actuator_ctrllimited.any()
    assert not (m.geom_contype.any() or m.geom_conaffinity.any())
    with pytest.raises(ValueError, match="integrator"):
        mjmodel_from_robot(robot, integrator="leapfrog")


def test_unsupported_joint_raises():
    model = pin.Model()
    jid = model.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
    model.appendBodyToJoint(jid, pin.Inertia.FromBox(1.0, 0.1, 0.1, 0.5), pin.SE3.Identity())
    with pytest.raises(ValueError, match="JointModelSpherical"):
        mjmodel_from_robot(Robot(model))
    model = pin.Model()
    jid = model.addJoint(0, pin.JointModelRUBY(), pin.SE3.Identity(), "wheel")
    model.appendBodyToJoint(jid, pin.Inertia.FromBox(1.0, 0.1, 0.1, 0.5), pin.SE3.Identity())
    with pytest.raises(ValueError, match="JointModelRUBY"):
        MujocoPlant(Robot(model))


def _render_or_skip(plant, **kwargs):
    try:
        return plant.render(**kwargs)
    except Exception as exc:  # no EGL/OpenGL context on this machine
        if "gl" in f"{type(exc).__name__} {exc}".lower() or "context" in str(exc).lower():
            pytest.skip(f"offscreen rendering unavailable: {exc}")
        raise


def test_render_arm():
    plant = MujocoPlant(planar_arm(4, passive=[3]))
    plant.reset(np.array([0.5, -0.8, 0.6, 0.3]), np.zeros(4))
    image = _render_or_skip(plant, width=320, height=240)
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8
    assert image.std() > 5.0  # not blank
    plant.close()
    plant.close()  # idempotent
