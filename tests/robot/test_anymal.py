"""ANYmal: the Pinocchio model and its MuJoCo plant agree (kinematics, velocities, dynamics), and it stands."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from idmpc.closedloop.mujoco_anymal import (FLOOR_GEOM, anymal_contact_settings, anymal_contacts, anymal_mjmodel,
                                            anymal_plant)
from idmpc.closedloop.mujoco_plant import mjmodel_from_robot, mujoco
from idmpc.robot.anymal import (FOOT_FRAMES, FOOT_RADIUS, JOINT_NAMES, STANDING_JOINTS, anymal, anymal_urdf_path,
                                standing_configuration)


@pytest.fixture(scope="module")
def robot():
    return anymal()


@pytest.fixture(scope="module")
def plant(robot):
    p = anymal_plant(robot)
    yield p
    p.close()


def _random_state(robot, seed):
    rng = np.random.default_rng(seed)
    q = pin.randomConfiguration(robot.model, -np.pi * np.ones(robot.nq), np.pi * np.ones(robot.nq))
    q[:3] = rng.normal(size=3) + [0.0, 0.0, 2.0]
    v = rng.normal(size=robot.nv) * 2.0
    return q, v


def _foot_geoms(plant):
    ids = [mujoco.mj_name2id(plant.mjmodel, mujoco.mjtObj.mjOBJ_GEOM, f) for f in FOOT_FRAMES]
    assert min(ids) >= 0
    return ids


def test_model(robot):
    assert anymal_urdf_path().name == "anymal.urdf"
    assert robot.nq == 19 and robot.nv == 18 and robot.floating_base
    assert robot.joint_names == ("root_joint",) + JOINT_NAMES
    assert JOINT_NAMES[:3] == ("LF_HAA", "LF_HFE", "LF_KFE") and JOINT_NAMES[-1] == "RH_KFE"
    np.testing.assert_array_equal(robot.passive_dofs, np.arange(6))
    np.testing.assert_array_equal(robot.actuated_dofs, np.arange(6, 18))
    for frame in FOOT_FRAMES:
        robot.frame_id(frame)


def test_standing_configuration(robot):
    q = standing_configuration()
    assert q.shape == (19,)
    np.testing.assert_array_equal(q[3:7], [0.0, 0.0, 0.0, 1.0])
    np.testing.assert_array_equal(q[7:], STANDING_JOINTS)
    data = robot.create_data()
    pin.framesForwardKinematics(robot.model, data, q)
    for frame in FOOT_FRAMES:
        assert data.oMf[robot.frame_id(frame)].translation[2] == pytest.approx(FOOT_RADIUS, abs=1e-12)
    assert 0.45 < q[2] < 0.55
    assert standing_configuration(base_height=0.6)[2] == 0.6
    assert standing_configuration(foot_radius=0.0)[2] == pytest.approx(q[2] - FOOT_RADIUS)


def test_mujoco_model_matches(plant, robot):
    m = plant.mjmodel
    assert m.nq == 19 and m.nv == 18 and m.nu == 12
    pin_mass = sum(robot.model.inertias[j].mass for j in range(1, robot.model.njoints))
    assert m.body_mass.sum() == pytest.approx(pin_mass, rel=1e-12)
    assert not m.jnt_limited.any() and not m.dof_damping.any() and not m.dof_armature.any()
    # the motors saturate at the URDF's effort limits (80 N m)
    assert m.actuator_ctrllimited.all()
    np.testing.assert_array_equal(m.actuator_ctrlrange, np.outer(robot.effort_limit[6:], [-1.0, 1.0]))
    assert robot.effort_limit[6:].max() == 80.0
    np.testing.assert_array_equal(m.geom_size[_foot_geoms(plant), 0], FOOT_RADIUS)
    desc = plant.describe()
    assert desc["plant"] == "mujoco" and desc["contacts"]
    assert desc["solver"]["noslip_iterations"] == desc["contact_settings"]["noslip_iterations"] > 0
    assert desc["contact_settings"] == anymal_contact_settings()


def test_state_round_trip(plant, robot):
    for seed in range(3):
        q, v = _random_state(robot, seed)
        plant.reset(q, v)
        q2, v2 = plant.state()
        np.testing.assert_allclose(q2, q, rtol=0, atol=1e-12)
        np.testing.assert_allclose(v2, v, rtol=0, atol=1e-12)
        qpos, qvel = plant.to_mujoco(q, v)
        np.testing.assert_array_equal(qpos[3:7], [q[6], q[3], q[4], q[5]])  # w first in MuJoCo
        R = pin.Quaternion(q[3:7]).toRotationMatrix()
        np.testing.assert_allclose(qvel[:3], R @ v[:3], atol=1e-14)  # world-frame linear velocity


def test_feet_positions_and_velocities(plant, robot):
    data = robot.create_data()
    for seed in range(3):
        q, v = _random_state(robot, 10 + seed)
        plant.reset(q, v)
        pin.forwardKinematics(robot.model, data, q, v)
        pin.updateFramePlacements(robot.model, data)
        for frame, geom in zip(FOOT_FRAMES, _foot_geoms(plant)):
            fid = robot.frame_id(frame)
            np.testing.assert_allclose(plant.mjdata.geom_xpos[geom], data.oMf[fid].translation, rtol=0, atol=1e-9)
            vel = np.zeros(6)  # [angular, linear], world orientation, at the geom centre
            mujoco.mj_objectVelocity(plant.mjmodel, plant.mjdata, mujoco.mjtObj.mjOBJ_GEOM, geom, vel, 0)
            v_pin = pin.getFrameVelocity(robot.model, data, fid, pin.LOCAL_WORLD_ALIGNED)
            np.testing.assert_allclose(vel[3:], v_pin.linear, rtol=0, atol=1e-9)
            np.testing.assert_allclose(vel[:3], v_pin.angular, rtol=0, atol=1e-9)


def test_free_fall_accelerations_match(plant, robot):
    """Away from the floor, MuJoCo's qacc is Pinocchio's ABA once the velocity map is differentiated."""
    data = robot.create_data()
    q, v = _random_state(robot, 42)
    q[2] = 5.0
    tau = np.zeros(18)
    tau[6:] = np.random.default_rng(0).normal(size=12) * 5.0
    plant.reset(q, v)
    plant.mjdata.ctrl[:] = 0.0
    # torques in MuJoCo actuator order
    for a in range(plant.mjmodel.nu):
        name = mujoco.mj_id2name(plant.mjmodel, mujoco.mjtObj.mjOBJ_ACTUATOR, a)
        plant.mjdata.ctrl[a] = tau[6 + JOINT_NAMES.index(name)]
    mujoco.mj_forward(plant.mjmodel, plant.mjdata)
    assert plant.mjdata.ncon == 0
    a_pin = pin.aba(robot.model, data, q, v, tau)
    # qvel = A(q) v with A = diag(R, I): qacc = A dv/dt + dA/dt v, dA/dt v = [R (w x v_lin), 0]
    R = pin.Quaternion(q[3:7]).toRotationMatrix()
    _, acc = plant.to_mujoco(q, a_pin)
    acc[:3] += R @ np.cross(v[3:6], v[:3])
    # the plant's masses and inertias are Pinocchio's: only rounding differs (measured 9e-13)
    np.testing.assert_allclose(plant.mjdata.qacc, acc, rtol=0, atol=1e-10)
    np.testing.assert_allclose(plant.force_from_mujoco(plant.mjdata.qfrc_actuator), tau, atol=1e-12)


def test_stands_under_joint_pd(robot):
    plant = anymal_plant(robot)
    feet = _foot_geoms(plant)
    floor = mujoco.mj_name2id(plant.mjmodel, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM)
    plant.reset(standing_configuration(), np.zeros(18))
    start = plant.mjdata.geom_xpos[feet].copy()
    kp, kd, dt = 300.0, 10.0, 1e-3
    for _ in range(500):
        q, v = plant.state()
        u = np.zeros(18)
        u[6:] = kp * (STANDING_JOINTS - q[7:]) - kd * v[6:]
        u[:6] = 50.0  # the base has no motor: ignored
        plant.step(u, dt)
        assert not plant.applied_tau[:6].any()
    q, v = plant.state()
    assert q[2] > 0.3
    slip = np.linalg.norm((plant.mjdata.geom_xpos[feet] - start)[:, :2], axis=1)
    assert slip.max() < 0.01
    # only the four feet touch the floor
    d = plant.mjdata
    touching = {int(d.contact.geom[i][0]) ^ int(d.contact.geom[i][1]) ^ floor for i in range(d.ncon)}
    assert touching == set(feet)
    plant.close()


def test_plant_is_the_generic_model_with_anymal_s_configuration(robot):
    generic = mjmodel_from_robot(robot, 5e-4, "implicitfast", contacts=anymal_contacts())
    m = anymal_mjmodel(robot)
    assert (m.nbody, m.ngeom, m.nu) == (generic.nbody, generic.ngeom, generic.nu)
    for field in ("body_mass", "body_inertia", "geom_size", "geom_friction", "geom_contype", "actuator_ctrlrange"):
        np.testing.assert_array_equal(getattr(m, field), getattr(generic, field))
    collide = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in range(m.ngeom) if m.geom_contype[g]}
    assert collide == set(FOOT_FRAMES) | {FLOOR_GEOM, "base_box"} | {
        f"{leg}_{part}" for leg in ("LF", "LH", "RF", "RH") for part in ("hip", "thigh", "knee")}


def test_settings_are_used():
    m = anymal_mjmodel(timestep=1e-3, foot_radius=0.02, friction=0.7, noslip_iterations=5, cone="pyramidal")
    assert m.opt.timestep == 1e-3 and m.opt.noslip_iterations == 5
    assert m.opt.cone == mujoco.mjtCone.mjCONE_PYRAMIDAL
    foot = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, FOOT_FRAMES[0])
    assert m.geom_size[foot, 0] == 0.02 and m.geom_friction[foot, 0] == 0.7
    with pytest.raises(ValueError, match="cone must be 'elliptic' or 'pyramidal', got 'round'"):
        anymal_contact_settings(cone="round")
    with pytest.raises(ValueError, match="radius must be positive, got -1.0"):
        anymal_contact_settings(foot_radius=-1.0)
    with pytest.raises(ValueError, match="timestep must be positive, got 0.0"):
        anymal_contact_settings(timestep=0.0)
    with pytest.raises(TypeError, match="unexpected keyword argument 'radius'"):
        anymal_contact_settings(radius=0.02)


def test_render(plant):
    plant.reset(standing_configuration(), np.zeros(18))
    try:
        image = plant.render(width=320, height=240)
    except Exception as exc:  # no EGL/OpenGL context on this machine
        if "gl" in f"{type(exc).__name__} {exc}".lower() or "context" in str(exc).lower():
            pytest.skip(f"offscreen rendering unavailable: {exc}")
        raise
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8
    assert image.std() > 5.0
    # the robot is in the picture: its orange links are (colour of the hip and thigh capsules)
    r, g, b = (image[..., k].astype(int) for k in range(3))
    assert ((r > 150) & (r - b > 80)).sum() > 100
