"""Disturbances of the closed loop: noise, delay, model mismatch, joint friction, pushes."""

import numpy as np
import pinocchio as pin
import pytest

import idmpc
from idmpc import Robot
from idmpc.closedloop import PinocchioPlant, simulate
from idmpc.closedloop.disturbances import Disturbances, NoiseAndDelay, Push, push_forces
from idmpc.closedloop.mujoco_plant import MujocoPlant
from tests.conftest import floating_arm


class _Info:
    residual_norm = 0.0
    gmres_residual = 0.0


class PD:
    """A joint PD towards zero: a cheap controller for the loop's bookkeeping."""

    def __init__(self, robot, kp=20.0, kd=2.0):
        self.robot, self.kp, self.kd, self.info = robot, kp, kd, _Info()

    def init(self, t, q, v):
        pass

    def update(self, t, q, v):
        if self.robot.floating_base:
            return np.zeros(self.robot.nv)
        return -self.kp * q - self.kd * v + 0.1 * np.sin(50.0 * t)


def _arm():
    return idmpc.planar_arm(2, passive=[1])


def _zero_gravity(robot: Robot) -> Robot:
    model = robot.model.copy()
    model.gravity = pin.Motion.Zero()
    return Robot(model, passive=[j - 1 for j in robot.passive_joints], name=robot.name)


# ------------------------------------------------------------------ validation
@pytest.mark.parametrize("kwargs, message", [
    ({"delay": -1}, "delay must be an integer >= 0"),
    ({"delay": 1.5}, "delay must be an integer >= 0"),
    ({"noise_q": -0.1}, "noise_q (sigma of q) must be a finite number >= 0"),
    ({"mass_scale": 0.0}, "mass_scale must be a finite number > 0"),
    ({"payload": {"tip": float("nan")}}, "payload['tip'] must be a finite number >= 0"),
    ({"pushes": [{"time": 1.0, "force": [1, 0, 0]}]}, "a push has keys time, duration, force"),
])
def test_bad_settings_name_the_problem(kwargs, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
        Disturbances(**kwargs)


def test_a_push_needs_three_force_components():
    with pytest.raises(ValueError, match="push force must be 3 finite numbers"):
        Push(1.0, 0.1, (1.0, 0.0))


def test_sizes_and_names_are_checked_against_the_robot():
    robot = _arm()
    with pytest.raises(ValueError, match="noise_v has 3 entries; robot 'arm2' has nv = 2"):
        Disturbances(noise_v=(0.1, 0.1, 0.1)).check(robot)
    with pytest.raises(ValueError, match="link 'elbow' is neither a joint nor a frame"):
        Disturbances(link_mass_scale={"elbow": 1.1}).check(robot)
    with pytest.raises(ValueError, match="unknown frame 'hand'"):
        Disturbances(payload={"hand": 1.0}).check(robot)
    with pytest.raises(ValueError, match="unknown disturbance 'noise'"):
        Disturbances.from_dict({"noise": 0.1})
    floating = floating_arm(1)
    with pytest.raises(ValueError, match="the floating base's six entries must be 0"):
        Disturbances(damping=(1.0,) * 7).check(floating)


def test_to_dict_round_trips():
    d = Disturbances(noise_q=(0.01, 0.02), delay=2, link_mass_scale={"link2": 1.2}, payload={"tip": 0.5},
                     pushes=[Push(1.0, 0.1, (10.0, 0.0, 0.0), "tip")], seed=7)
    assert Disturbances.from_dict(d.to_dict()) == d


# ------------------------------------------------------------------ noise
def test_noise_statistics_of_a_seeded_run():
    robot = _arm()
    sigma_q, sigma_v = np.array([0.01, 0.03]), np.array([0.1, 0.05])
    d = Disturbances(noise_q=tuple(sigma_q), noise_v=tuple(sigma_v), seed=3)
    run = simulate(PinocchioPlant(robot), PD(robot), np.array([0.3, 0.0]), np.zeros(2), 0.4, 1e-3, disturbances=d)
    eq = run.extra["q_measured"] - run.q
    ev = run.extra["v_measured"] - run.v
    n = len(run)
    assert n == 400
    assert np.all(np.abs(eq.mean(0)) < 4 * sigma_q / np.sqrt(n))
    assert np.all(np.abs(ev.mean(0)) < 4 * sigma_v / np.sqrt(n))
    np.testing.assert_allclose(eq.std(0), sigma_q, rtol=0.15)
    np.testing.assert_allclose(ev.std(0), sigma_v, rtol=0.15)
    assert run.meta["disturbances"]["seed"] == 3


def test_configuration_noise_stays_on_the_lie_group(floating):
    sigma = np.linspace(0.01, 0.09, floating.nv)
    signal = NoiseAndDelay(Disturbances(noise_q=tuple(sigma), seed=1), floating)
    q = pin.randomConfiguration(floating.model, -np.ones(floating.nq), np.ones(floating.nq))
    dq = []
    for _ in range(3000):
        qm, _ = signal.measure(q, np.zeros(floating.nv))
        assert abs(np.linalg.norm(qm[3:7]) - 1.0) < 1e-12
        dq.append(pin.difference(floating.model, q, qm))
    np.testing.assert_allclose(np.std(dq, axis=0), sigma, rtol=0.1)


def test_seeds_reproduce_and_differ():
    robot = _arm()

    def measured(seed):
        d = Disturbances(noise_q=0.01, noise_v=0.1, seed=seed)
        run = simulate(PinocchioPlant(robot), PD(robot), np.array([0.3, 0.0]), np.zeros(2), 0.05, 1e-3,
                       disturbances=d)
        return run.extra["q_measured"], run.q

    a, qa = measured(5)
    b, qb = measured(5)
    c, _ = measured(6)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(qa, qb)
    assert np.abs(a - c).max() > 1e-4


# ------------------------------------------------------------------ delay
@pytest.mark.parametrize("k", [1, 3])
def test_the_applied_torque_is_the_command_of_k_steps_before(k):
    robot = _arm()
    run = simulate(PinocchioPlant(robot), PD(robot), np.array([0.3, 0.1]), np.zeros(2), 0.03, 1e-3,
                   disturbances=Disturbances(delay=k))
    act = robot.actuated_dofs
    np.testing.assert_array_equal(run.u_applied[k:, act], run.u[:-k, act])
    np.testing.assert_array_equal(run.u_applied[:k, act], np.repeat(run.u[:1, act], k, axis=0))
    assert np.abs(run.u[1:, act] - run.u[:-1, act]).max() > 1e-3  # the shift is visible


# ------------------------------------------------------------------ model mismatch
def test_the_plants_masses_are_scaled_and_the_nominal_model_is_left_alone():
    robot = _arm()
    nominal = [robot.model.inertias[j].copy() for j in range(robot.model.njoints)]
    d = Disturbances(mass_scale=1.1, link_mass_scale={"link2": 2.0}, payload={"tip": 0.5})
    plant_robot = d.plant_robot(robot)
    for j in range(robot.model.njoints):
        assert robot.model.inertias[j] == nominal[j]
    I1, I2 = plant_robot.model.inertias[1], plant_robot.model.inertias[2]
    assert I1.mass == pytest.approx(1.1) and np.allclose(I1.inertia, 1.1 * nominal[1].inertia)
    np.testing.assert_allclose(I1.lever, nominal[1].lever)
    # link 2: 2.2 kg at 0.5 m plus 0.5 kg at the tip (1 m)
    assert I2.mass == pytest.approx(2.7)
    assert I2.lever[2] == pytest.approx((2.2 * 0.5 + 0.5 * 1.0) / 2.7)
    assert Disturbances().plant_robot(robot) is robot


def _mass_matrices(plant, robot, q):
    import mujoco
    qpos, _ = plant.to_mujoco(q, np.zeros(robot.nv))
    plant.mjdata.qpos[:] = qpos
    mujoco.mj_forward(plant.mjmodel, plant.mjdata)
    M = np.zeros((robot.nv, robot.nv))
    mujoco.mj_fullM(plant.mjmodel, plant.mjdata, M)
    T = np.column_stack([plant.to_mujoco(q, e)[1] for e in np.eye(robot.nv)])  # v_mujoco = T v
    return T.T @ M @ T


def test_mujoco_mismatch_in_place_matches_pinocchio():
    robot = _arm()
    d = Disturbances(mass_scale=0.8, link_mass_scale={"joint1": 1.5}, payload={"tip": 0.3})
    plant = MujocoPlant(robot)
    d.apply_to_mujoco(plant)
    q = np.array([0.4, -0.9])
    expected = pin.crba(d.plant_robot(robot).model, d.plant_robot(robot).model.createData(), q)
    np.testing.assert_allclose(_mass_matrices(plant, robot, q), expected, rtol=1e-10, atol=1e-12)


def test_anymal_in_mujoco_gets_the_mass_of_the_mismatched_model():
    from idmpc.closedloop.mujoco_anymal import anymal_plant
    from idmpc.robot.anymal import anymal, standing_configuration
    robot = anymal()
    d = Disturbances(mass_scale=1.2, payload={"LF_FOOT": 2.0})
    plant = anymal_plant(robot)
    d.apply_to_mujoco(plant)
    mismatched = d.plant_robot(robot)
    total = sum(mismatched.model.inertias[j].mass for j in range(1, robot.model.njoints))
    assert float(plant.mjmodel.body_mass.sum()) == pytest.approx(total, rel=1e-12)
    q = standing_configuration(robot=robot)
    q[3:7] = [0.0, 0.0, 0.0, 1.0]  # identity base orientation: MuJoCo's and Pinocchio's velocities coincide
    expected = pin.crba(mismatched.model, mismatched.model.createData(), q)
    # (the MuJoCo model drops the URDF base link's 1e-6 kg m^2 off-diagonal inertias)
    np.testing.assert_allclose(_mass_matrices(plant, robot, q), expected, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------ joint friction
def test_joint_damping_agrees_between_the_plants_and_friction_slows_the_swing():
    robot = _arm()
    zero = type("Zero", (PD,), {"update": lambda self, t, q, v: np.zeros(2)})(robot)
    q0, v0 = np.array([2.0, 0.5]), np.array([1.0, -2.0])
    runs = {}
    for name, make in (("pinocchio", PinocchioPlant), ("mujoco", MujocoPlant)):
        for label, d in (("free", Disturbances()), ("damped", Disturbances(damping=0.5)),
                         ("dry", Disturbances(friction=0.3))):
            runs[name, label] = simulate(make(robot), zero, q0, v0, 0.3, 1e-3, disturbances=d)
    np.testing.assert_allclose(runs["pinocchio", "damped"].q, runs["mujoco", "damped"].q, atol=1e-5)
    for name in ("pinocchio", "mujoco"):
        free = runs[name, "free"]
        for label in ("damped", "dry"):
            assert np.abs(runs[name, label].q[-1] - free.q[-1]).max() > 1e-3, (name, label)
    assert runs["pinocchio", "damped"].meta["plant"]["joint_friction"]["damping"] == [0.5, 0.5]


# ------------------------------------------------------------------ pushes
def test_push_forces_average_over_the_sampling_period():
    p = [Push(0.0105, 0.002, (10.0, 0.0, 0.0))]
    total = sum(push_forces(p, k * 1e-3, 1e-3).get(None, np.zeros(3))[0] * 1e-3 for k in range(20))
    assert total == pytest.approx(10.0 * 0.002, rel=1e-12)
    assert push_forces(p, 0.010, 1e-3)[None][0] == pytest.approx(5.0)
    assert push_forces(p, 0.013, 1e-3) == {}


@pytest.mark.parametrize("make", [PinocchioPlant, MujocoPlant], ids=["pinocchio", "mujoco"])
def test_a_push_changes_the_momentum_of_a_free_body_by_its_impulse(make):
    robot = _zero_gravity(floating_arm(1))
    robot.model.addFrame(pin.Frame("box_corner", 1, 0, pin.SE3(np.eye(3), np.array([0.2, -0.15, 0.1])),
                                   pin.FrameType.OP_FRAME))
    force, t, dt = np.array([30.0, -10.0, 20.0]), 0.0123, 0.0205
    d = Disturbances(pushes=[Push(t, dt, tuple(force), "box_corner")])
    q0 = robot.neutral()
    run = simulate(make(robot), PD(robot), q0, np.zeros(robot.nv), 0.05, 1e-3, disturbances=d)
    data = robot.create_data()
    h = pin.computeCentroidalMomentum(robot.model, data, run.q[-1], run.v[-1])
    np.testing.assert_allclose(h.linear, force * dt, rtol=1e-9, atol=1e-9)
    # the force acts off the centre of mass: the body spins up
    assert np.linalg.norm(h.angular) > 1e-3
    assert run.extra["push_force"][:, 0].sum() * 1e-3 == pytest.approx(force[0] * dt, rel=1e-12)


def test_a_push_moves_both_plants_alike():
    robot = _zero_gravity(floating_arm(1))
    robot.model.addFrame(pin.Frame("box_corner", 1, 0, pin.SE3(np.eye(3), np.array([0.2, -0.15, 0.1])),
                                   pin.FrameType.OP_FRAME))
    d = Disturbances(pushes=[Push(0.01, 0.02, (30.0, -10.0, 20.0), "box_corner")])
    runs = [simulate(make(robot), PD(robot), robot.neutral(), np.zeros(robot.nv), 0.05, 1e-3, disturbances=d)
            for make in (PinocchioPlant, MujocoPlant)]
    np.testing.assert_allclose(runs[0].v[-1], runs[1].v[-1], rtol=2e-3, atol=2e-4)
