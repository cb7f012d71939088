"""MujocoPlant and mjmodel_from_robot against Pinocchio's own dynamics."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from idmpc.closedloop.mujoco_plant import (FLOOR_GEOM, CollisionGeom, FloorContact, MujocoPlant, mjmodel_from_robot,
                                           mujoco)
from idmpc.closedloop.pinocchio_plant import PinocchioPlant
from idmpc.robot import EXAMPLE_ROBOTS, Robot, load, planar_arm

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
    assert plant.describe() == {"plant": "mujoco", "timestep": 1e-3, "integrator": "Euler", "contacts": False,
                                "effort_limits": False, "joint_limits": False}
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
    with pytest.raises(ValueError, match="joint 'ball' of robot 'robot' has type JointModelSpherical, which "
                                         "mjmodel_from_robot does not support; supported: JointModelRX"):
        mjmodel_from_robot(Robot(model))
    model = pin.Model()
    jid = model.addJoint(0, pin.JointModelRUBY(), pin.SE3.Identity(), "wheel")
    model.appendBodyToJoint(jid, pin.Inertia.FromBox(1.0, 0.1, 0.1, 0.5), pin.SE3.Identity())
    with pytest.raises(ValueError, match="joint 'wheel' .* has type JointModelRUBY .a URDF 'continuous' joint"):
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


# ---------------------------------------------------------------------- limits, floor, contact frames
def _limited_arm(effort=3.0) -> Robot:
    model = planar_arm(4).model.copy()
    model.effortLimit = np.full(4, effort)
    return Robot(model, passive=[3], name="limited_arm")


def test_motors_clip_to_the_effort_limits_as_the_pinocchio_plant_does():
    robot = _limited_arm(3.0)
    m = mjmodel_from_robot(robot)
    assert m.actuator_ctrllimited.all() and m.actuator_forcelimited.all()
    np.testing.assert_array_equal(m.actuator_ctrlrange, [[-3.0, 3.0]] * 3)
    np.testing.assert_array_equal(m.actuator_forcerange, [[-3.0, 3.0]] * 3)
    q0, v0 = np.array([0.3, -0.5, 0.8, -0.2]), np.zeros(4)
    u = np.array([10.0, -1.0, -7.0, 5.0])
    mj, pn = MujocoPlant(robot), PinocchioPlant(robot)
    assert mj.describe()["effort_limits"] and pn.describe()["effort_limits"]
    for plant in (mj, pn):
        plant.reset(q0, v0)
        plant.step(u, 1e-3)
        np.testing.assert_array_equal(plant.applied_tau, [3.0, -1.0, -3.0, 0.0])
    q_mj, v_mj = _run(mj, q0, v0, u, 0.3)
    q_pin, v_pin = _run(pn, q0, v0, u, 0.3)
    assert np.abs(q_mj - q_pin).max() < STATE_TOL and np.abs(v_mj - v_pin).max() < STATE_TOL
    # unclipped, the same torque gives another motion
    q_free, _ = _run(MujocoPlant(robot, effort_limits=False), q0, v0, u, 0.3)
    assert np.abs(q_free - q_mj).max() > 1e-2
    free = MujocoPlant(robot, effort_limits=False)
    free.step(u, 1e-3)
    np.testing.assert_array_equal(free.applied_tau, [10.0, -1.0, -7.0, 0.0])


def test_joint_ranges_from_the_position_limits():
    model = planar_arm(2).model.copy()
    model.lowerPositionLimit = np.array([-0.5, -np.finfo(float).max])
    model.upperPositionLimit = np.array([0.5, 1.0])  # joint2: one-sided, so not limited
    robot = Robot(model, name="ranged_arm")
    m = mjmodel_from_robot(robot, joint_limits=True)
    np.testing.assert_array_equal(m.jnt_limited, [1, 0])
    np.testing.assert_array_equal(m.jnt_range[0], [-0.5, 0.5])
    assert not mjmodel_from_robot(robot).jnt_limited.any()  # off by default
    u = np.array([30.0, 0.0])  # drives joint1 against its upper limit
    q0, v0 = np.array([0.0, 0.0]), np.zeros(2)
    limited = MujocoPlant(robot, joint_limits=True)
    assert limited.describe()["joint_limits"]
    q_lim, _ = _run(limited, q0, v0, u, 0.5)
    q_free, _ = _run(MujocoPlant(robot), q0, v0, u, 0.5)
    assert q_free[0] > 1.0
    assert 0.45 < q_lim[0] < 0.52  # at the limit (MuJoCo's limits are slightly soft)


def test_model_of_a_manipulator_matches_pinocchio():
    robot = load("ur5")
    m = mjmodel_from_robot(robot, joint_limits=True)
    np.testing.assert_array_equal(m.actuator_ctrlrange[:, 1], robot.effort_limit)
    np.testing.assert_array_equal(m.jnt_range[:, 0], robot.position_limits[0])
    rng = np.random.default_rng(3)
    q0 = rng.uniform(-1.0, 1.0, size=6)
    v0 = rng.normal(size=6)
    u = rng.uniform(-0.5, 0.5, size=6) * robot.effort_limit
    plant = MujocoPlant(robot, joint_limits=True)
    q_mj, v_mj = _run(plant, q0, v0, u, 0.2)
    q_pin, v_pin = _run(PinocchioPlant(robot), q0, v0, u, 0.2)
    assert np.abs(q_mj - q0).max() > 0.05
    assert np.abs(q_mj - q_pin).max() < STATE_TOL and np.abs(v_mj - v_pin).max() < STATE_TOL


def _mujoco_qacc(plant, robot, q, v, a) -> np.ndarray:
    """MuJoCo's ``qacc`` of Pinocchio's ``dv/dt = a`` at ``(q, v)``.

    On a free flyer ``qvel = A(q) v`` with ``A = diag(R, I)``, so
    ``qacc = A a + (dA/dt) v`` with ``(dA/dt) v = [R (omega x v_lin), 0]``.
    """
    _, acc = plant.to_mujoco(q, a)
    if robot.model.joints[1].shortname() == "JointModelFreeFlyer":  # the builder's root, at MuJoCo dof 0
        R = pin.Quaternion(q[3:7]).toRotationMatrix()
        acc[:3] += R @ np.cross(v[3:6], v[:3])
    return acc


@pytest.mark.parametrize("name", ["solo12", "go1", "panda", "ur5"])
def test_masses_inertias_and_accelerations_match_pinocchio(name):
    robot = load(name)
    model = robot.model
    feet = EXAMPLE_ROBOTS[name].feet
    plant = MujocoPlant(robot, contacts=FloorContact(feet) if feet else None)
    m, d = plant.mjmodel, plant.mjdata
    # body by body: mass, centre of mass and inertia about it (MuJoCo stores principal axes and moments)
    for j in range(1, model.njoints):
        b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, model.names[j])
        inertia = model.inertias[j]
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.body_iquat[b])
        R = R.reshape(3, 3)
        assert m.body_mass[b] == pytest.approx(inertia.mass, rel=1e-14)
        np.testing.assert_allclose(m.body_ipos[b], inertia.lever, rtol=0, atol=1e-14)
        scale = np.abs(inertia.inertia).max()
        np.testing.assert_allclose(R @ np.diag(m.body_inertia[b]) @ R.T, inertia.inertia, rtol=0, atol=1e-13 * scale)
    # accelerations at random states and torques, away from the floor (in free fall for the quadrupeds)
    lower, upper = robot.position_limits
    lower, upper = np.maximum(lower, -np.pi), np.minimum(upper, np.pi)
    rng = np.random.default_rng(11)
    data = robot.create_data()
    actuator_dof = [model.joints[model.getJointId(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, a))].idx_v
                    for a in range(m.nu)]
    worst = 0.0
    for _ in range(3):
        q = pin.randomConfiguration(model, lower, upper)
        if feet:
            q[:3] = [0.0, 0.0, 3.0]
        v = rng.normal(size=robot.nv)
        tau = np.zeros(robot.nv)
        tau[robot.actuated_dofs] = rng.uniform(-0.2, 0.2, size=robot.n_actuated) * np.minimum(
            robot.effort_limit[robot.actuated_dofs], 10.0)
        plant.reset(q, v)
        d.ctrl[:] = tau[actuator_dof]
        mujoco.mj_forward(m, d)
        assert d.ncon == 0
        expected = _mujoco_qacc(plant, robot, q, v, pin.aba(model, data, q, v, tau))
        worst = max(worst, np.abs(d.qacc - expected).max() / max(1.0, np.abs(expected).max()))
        np.testing.assert_allclose(plant.force_from_mujoco(d.qfrc_actuator), tau, rtol=0, atol=1e-12)
    # only rounding differs: measured at most 1e-13 relative to the largest acceleration
    print("WORST", name, worst)
    assert worst < 1e-10


def test_arm_falls_as_in_the_pinocchio_plant():
    robot = load("panda")
    lower, upper = robot.position_limits
    q0 = 0.5 * (lower + upper) + 0.2 * (upper - lower) * np.random.default_rng(2).uniform(-1, 1, size=robot.nq)
    v0 = np.zeros(robot.nv)
    u = np.zeros(robot.nv)  # no torque: the arm falls under gravity
    # the Pinocchio plant has no joint range, so neither has this MuJoCo plant (the fingers would reach theirs)
    plant = MujocoPlant(robot)
    q_mj, v_mj = _run(plant, q0, v0, u, 0.2)
    q_pin, v_pin = _run(PinocchioPlant(robot), q0, v0, u, 0.2)
    assert np.abs(q_mj - q0).max() > 0.05  # it fell
    assert np.abs(q_mj - q_pin).max() < STATE_TOL and np.abs(v_mj - v_pin).max() < STATE_TOL


def _solo_standing(robot, radius):
    q = robot.neutral()
    q[7:] = SOLO_STANDING
    data = robot.create_data()
    pin.framesForwardKinematics(robot.model, data, q)
    q[2] = radius - min(data.oMf[robot.frame_id(f)].translation[2] for f in EXAMPLE_ROBOTS["solo12"].feet)
    return q


#: Solo12's "standing" pose of example-robot-data's SRDF (FL, FR, HL, HR; each HAA, HFE, KFE)
SOLO_STANDING = np.array([0.1, 0.8, -1.6, -0.1, 0.8, -1.6, 0.1, -0.8, 1.6, -0.1, -0.8, 1.6])


@pytest.fixture(scope="module")
def solo():
    return load("solo12")


def test_quadruped_in_free_fall_matches_pinocchio(solo):
    contacts = FloorContact(EXAMPLE_ROBOTS["solo12"].feet, radius=0.015, friction=0.8)
    plant = MujocoPlant(solo, contacts=contacts)
    m = plant.mjmodel
    assert m.nu == 12 and not (m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT)
    pin_mass = sum(solo.model.inertias[j].mass for j in range(1, solo.model.njoints))
    assert m.body_mass.sum() == pytest.approx(pin_mass, rel=1e-14)
    rng = np.random.default_rng(5)
    q0 = _solo_standing(solo, 0.015)
    q0[2] += 3.0  # far above the floor: no contact within 0.2 s
    q0[3:7] = pin.Quaternion(pin.exp3(rng.normal(size=3) * 0.3)).coeffs()
    q0[7:] += rng.uniform(-0.3, 0.3, size=12)
    v0 = rng.normal(size=18) * 0.1
    u = np.zeros(18)
    u[6:] = rng.uniform(-0.1, 0.1, size=12)  # Solo's lower legs are light: 0.1 N m spins them at 30 rad/s
    q_mj, v_mj = _run(plant, q0, v0, u, 0.2)
    assert plant.mjdata.ncon == 0
    q_pin, v_pin = _run(PinocchioPlant(solo), q0, v0, u, 0.2)
    assert q0[2] - q_mj[2] > 0.1  # it fell
    assert np.abs(pin.difference(solo.model, q_pin, q_mj)).max() < STATE_TOL
    assert np.abs(v_mj - v_pin).max() < STATE_TOL


def test_quadruped_stands_on_its_feet(solo):
    feet = EXAMPLE_ROBOTS["solo12"].feet
    radius = 0.015
    plant = MujocoPlant(solo, integrator="implicitfast", contacts=FloorContact(feet, radius=radius))
    m, d = plant.mjmodel, plant.mjdata
    geoms = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f) for f in feet]
    floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM)
    assert min(geoms) >= 0 and floor >= 0
    q0 = _solo_standing(solo, radius)
    plant.reset(q0, np.zeros(18))
    data = solo.create_data()
    pin.framesForwardKinematics(solo.model, data, q0)
    for f, g in zip(feet, geoms):  # the spheres are centred at the contact frames
        np.testing.assert_allclose(d.geom_xpos[g], data.oMf[solo.frame_id(f)].translation, atol=1e-12)
    start = d.geom_xpos[geoms].copy()
    kp, kd = 5.0, 0.1
    for _ in range(1000):
        q, v = plant.state()
        u = np.zeros(18)
        u[6:] = kp * (SOLO_STANDING - q[7:]) - kd * v[6:]
        plant.step(u, 1e-3)
    q, v = plant.state()
    assert np.abs(v).max() < 1e-2  # at rest
    assert q[2] > 0.5 * q0[2]  # on its feet, not on its belly
    sink = radius - d.geom_xpos[geoms, 2]
    assert sink.max() < 3e-3
    assert np.linalg.norm((d.geom_xpos[geoms] - start)[:, :2], axis=1).max() < 5e-3
    touching = {int(c.geom[0]) ^ int(c.geom[1]) ^ floor for c in d.contact[:d.ncon]}
    assert touching == set(geoms)  # only the feet touch the floor
    # at rest the floor carries the weight: the contact forces sum to m g, upwards, with no net tangential part
    total = np.zeros(3)
    for i in range(d.ncon):
        f = np.zeros(6)
        mujoco.mj_contactForce(m, d, i, f)  # in the contact frame, whose rows are the normal and tangents
        on_robot = 1.0 if d.contact[i].geom[0] == floor else -1.0  # the force geom 1 exerts on geom 2
        total += on_robot * d.contact[i].frame.reshape(3, 3).T @ f[:3]
    weight = sum(solo.model.inertias[j].mass for j in range(1, solo.model.njoints)) * np.linalg.norm(
        solo.model.gravity.linear)
    assert total[2] == pytest.approx(weight, rel=1e-3)  # measured: 1e-4 below m g (the residual motion)
    assert np.abs(total[:2]).max() < 1e-3 * weight


def test_contact_settings_reach_the_model(solo):
    contacts = FloorContact(EXAMPLE_ROBOTS["solo12"].feet, radius=0.02, friction=0.6, condim=4, cone="pyramidal",
                            noslip_iterations=3,
                            body_geoms=[CollisionGeom("base_link", "box", (0.1, 0.05, 0.02), name="trunk")])
    plant = MujocoPlant(solo, contacts=contacts)
    m = plant.mjmodel
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL and m.opt.noslip_iterations == 3
    for name in EXAMPLE_ROBOTS["solo12"].feet + (FLOOR_GEOM,):
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        assert m.geom_friction[g, 0] == 0.6 and m.geom_condim[g] == 4
    trunk = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "trunk")
    np.testing.assert_array_equal(m.geom_size[trunk], [0.1, 0.05, 0.02])
    assert m.geom_contype[trunk] and not (m.geom_contype[trunk] & m.geom_conaffinity[trunk])  # floor only
    desc = plant.describe()
    assert desc["contacts"] and desc["contact_settings"] == contacts.describe()
    assert desc["contact_settings"]["friction"] == 0.6 and desc["contact_settings"]["cone"] == "pyramidal"
    # the default cone is elliptic: mu bounds the norm of the tangential force, as in the controller's cone
    default = mjmodel_from_robot(solo, contacts=FloorContact(EXAMPLE_ROBOTS["solo12"].feet))
    assert default.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC


@pytest.mark.parametrize("name", ["go1", "panda"])
def test_other_robots_build(name):
    robot = load(name)
    feet = EXAMPLE_ROBOTS[name].feet
    plant = MujocoPlant(robot, contacts=FloorContact(feet) if feet else None, joint_limits=True)
    m = plant.mjmodel
    assert (m.nq, m.nv, m.nu) == (robot.nq, robot.nv, robot.n_actuated)
    assert m.body_mass.sum() == pytest.approx(sum(robot.model.inertias[j].mass
                                                  for j in range(1, robot.model.njoints)), rel=1e-14)
    np.testing.assert_array_equal(m.actuator_ctrlrange[:, 1], robot.effort_limit[robot.actuated_dofs])
    assert m.jnt_limited.sum() == robot.n_actuated
    q = robot.neutral()
    plant.reset(q, np.zeros(robot.nv))
    data = robot.create_data()
    pin.framesForwardKinematics(robot.model, data, q)
    for f in feet:
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f)
        np.testing.assert_allclose(plant.mjdata.geom_xpos[g], data.oMf[robot.frame_id(f)].translation, atol=1e-12)
    plant.step(np.zeros(robot.nv), 1e-3)  # it steps


def test_missing_contact_frame_is_named(solo):
    with pytest.raises(ValueError, match=r"contact frame 'FL_FOOOT' is not a frame of robot 'solo12'; "
                                         r"similar frames: FL_FOOT"):
        MujocoPlant(solo, contacts=FloorContact(("FL_FOOOT",)))
    with pytest.raises(ValueError, match=r"contact frame 'left_toe' is not a frame of robot 'solo12'; "
                                         r"some frames: root_joint, .* \(\d+ frames in all\)"):
        mjmodel_from_robot(solo, contacts=FloorContact(("left_toe",)))
    with pytest.raises(ValueError, match="contact frame 'hull' is not a frame"):
        mjmodel_from_robot(solo, contacts=FloorContact((), body_geoms=[CollisionGeom("hull", "sphere", (0.1,))]))


def test_continuous_urdf_joint_is_refused(tmp_path):
    urdf = tmp_path / "wheel.urdf"
    inertial = ('<inertial><mass value="1"/><inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/>'
                '</inertial>')
    urdf.write_text(f'<robot name="cart"><link name="base">{inertial}</link><link name="wheel">{inertial}</link>'
                    '<joint name="axle" type="continuous"><parent link="base"/><child link="wheel"/>'
                    '<axis xyz="0 1 0"/></joint></robot>')
    robot = Robot.from_urdf(urdf)
    with pytest.raises(ValueError, match=r"joint 'axle' of robot 'wheel' has type JointModelRUBY "
                                         r"\(a URDF 'continuous' joint"):
        MujocoPlant(robot)


def _two_joint_urdf(tmp_path, second: str):
    """A URDF chain base -hinge-> a -<second>-> b."""
    inertial = ('<inertial><mass value="1"/><inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/>'
                '</inertial>')
    urdf = tmp_path / f"{second}.urdf"
    urdf.write_text(f'<robot name="bot"><link name="base">{inertial}</link><link name="a">{inertial}</link>'
                    f'<link name="b">{inertial}</link>'
                    '<joint name="hinge" type="revolute"><parent link="base"/><child link="a"/><axis xyz="0 1 0"/>'
                    '<limit effort="1" velocity="1" lower="-1" upper="1"/></joint>'
                    f'<joint name="odd" type="{second}"><parent link="a"/><child link="b"/>'
                    '<origin xyz="0 0 0.5"/><axis xyz="0 0 1"/></joint></robot>')
    return Robot.from_urdf(urdf, name="bot")


def test_unsupported_urdf_joints_are_named_with_their_type(tmp_path):
    with pytest.raises(ValueError, match=r"joint 'odd' of robot 'bot' has type JointModelPlanar \(a URDF 'planar' "
                                         r"joint\), which mjmodel_from_robot does not support; supported: "
                                         r"JointModelRX, .*PrismaticUnaligned and a root free flyer"):
        MujocoPlant(_two_joint_urdf(tmp_path, "planar"))
    with pytest.raises(ValueError, match=r"joint 'odd' of robot 'bot' has type JointModelFreeFlyer \(a URDF "
                                         r"'floating' joint\), which mjmodel_from_robot supports only as the root "
                                         r"joint with an identity placement"):
        mjmodel_from_robot(_two_joint_urdf(tmp_path, "floating"))


def test_a_urdf_without_the_contact_frames_is_named():
    with pytest.raises(ValueError, match=r"contact frame 'FL_FOOT' is not a frame of robot 'panda'; some frames: "
                                         r"panda_link0, .* \(\d+ frames in all\)"):
        MujocoPlant(load("panda"), contacts=FloorContact(EXAMPLE_ROBOTS["solo12"].feet))


def test_bad_contact_settings():
    with pytest.raises(ValueError, match="contact frames listed more than once: FL_FOOT"):
        FloorContact(("FL_FOOT", "HL_FOOT", "FL_FOOT"))
    with pytest.raises(ValueError, match="condim must be 1, 3, 4 or 6, got 2"):
        FloorContact(("a",), condim=2)
    with pytest.raises(ValueError, match="friction must be positive, got -1"):
        FloorContact(("a",), friction=-1.0)
    with pytest.raises(ValueError, match="cone must be 'elliptic' or 'pyramidal', got 'round'"):
        FloorContact(("a",), cone="round")
    with pytest.raises(TypeError, match="frames must be a sequence of frame names, got the string 'FL_FOOT'"):
        FloorContact("FL_FOOT")
    with pytest.raises(ValueError, match="a box takes 3 positive size"):
        CollisionGeom("base", "box", (0.1,))
    with pytest.raises(ValueError, match="a capsule, and only a capsule, needs to_frame"):
        CollisionGeom("base", "capsule", (0.1,))
    with pytest.raises(ValueError, match="shape must be one of sphere, capsule, box, got 'cone'"):
        CollisionGeom("base", "cone", (0.1,))
    with pytest.raises(ValueError, match="they cannot be applied to a given mjmodel"):
        MujocoPlant(planar_arm(2), mjmodel=mjmodel_from_robot(planar_arm(2)), joint_limits=True)


def test_a_contact_time_constant_below_two_timesteps_is_reported(solo, caplog):
    with caplog.at_level("WARNING", logger="idmpc.closedloop.mujoco_plant"):
        mjmodel_from_robot(solo, timestep=4e-3, contacts=FloorContact(EXAMPLE_ROBOTS["solo12"].feet))
    assert "solref time constant 0.004 s is below 2 x timestep = 0.008 s" in caplog.text


def _puck() -> Robot:
    """A flat free-flying slab with contact frames at four corners of its mid-plane (and a small motor)."""
    model = pin.Model()
    model.name = "puck"
    base = model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root_joint")
    model.appendBodyToJoint(base, pin.Inertia.FromBox(2.0, 0.4, 0.4, 0.04), pin.SE3.Identity())
    slider = model.addJoint(base, pin.JointModelPZ(), pin.SE3.Identity(), "slider")
    model.appendBodyToJoint(slider, pin.Inertia.FromBox(0.01, 0.02, 0.02, 0.02), pin.SE3.Identity())
    for k, (x, y) in enumerate([(0.2, 0.2), (0.2, -0.2), (-0.2, 0.2), (-0.2, -0.2)]):
        model.addFrame(pin.Frame(f"c{k}", base, 0, pin.SE3(np.eye(3), np.array([x, y, 0.0])),
                                 pin.FrameType.OP_FRAME))
    return Robot(model, name="puck")


@pytest.mark.parametrize("cone, ratio, diagonal, slides", [
    ("elliptic", 0.95, False, False), ("elliptic", 0.95, True, False), ("elliptic", 1.05, False, True),
    ("elliptic", 1.05, True, True), ("pyramidal", 0.95, True, True)])
def test_friction_coefficient_is_the_cone_s_mu(cone, ratio, diagonal, slides):
    """A horizontal push of ``ratio`` mu m g slides the slab iff ratio > 1, in every direction (elliptic cone);
    MuJoCo's pyramidal cone, |f_x| + |f_y| <= mu f_n, already gives way to a diagonal push below mu m g."""
    robot, mu, radius = _puck(), 0.5, 0.01
    plant = MujocoPlant(robot, integrator="implicitfast",
                        contacts=FloorContact([f"c{k}" for k in range(4)], radius=radius, friction=mu, cone=cone))
    q0 = robot.neutral()
    q0[2] = radius
    plant.reset(q0, np.zeros(robot.nv))
    weight = plant.mjmodel.body_mass.sum() * 9.81
    direction = np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0) if diagonal else np.array([1.0, 0.0, 0.0])
    for k in range(500):
        if k == 100:  # settled
            start = plant.state()[0][:2]
            plant.mjdata.xfrc_applied[1, :3] = ratio * mu * weight * direction
        q, v = plant.state()
        u = np.zeros(robot.nv)
        u[6] = -50.0 * q[7] - v[6]
        plant.step(u, 1e-3)
    moved = np.linalg.norm(plant.state()[0][:2] - start)
    assert (moved > 1e-2) if slides else (moved < 1e-5)
