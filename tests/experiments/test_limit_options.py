"""The limit options of ``idmpc swingup`` / ``idmpc anymal``: bad input, the controllers that refuse limits, the
plants' limits, and the constraint summary (plan and plant)."""

import json
import math

import numpy as np
import pytest

from idmpc.cli import main
from idmpc.experiments.limit_options import ConstraintMonitor, planned_stages
from idmpc.problem import FrictionCone, Horizon, TorqueLimits, quadratic_problem
from idmpc.robot import planar_arm


def _errors(capsys, caplog) -> str:
    return capsys.readouterr().err + caplog.text




@pytest.mark.parametrize("argv, message", [
    (["--torque-limit", "0"], "argument --torque-limit: torque limit must be positive and finite [N m], got 0.0"),
    (["--torque-limit", "-2"], "argument --torque-limit: torque limit must be positive and finite"),
    (["--torque-limit", "nan"], "argument --torque-limit: torque limit must be positive and finite [N m], got nan"),
    (["--torque-limit", "1,nan,2"], "argument --torque-limit: torque limit must be positive and finite"),
    (["--torque-limit", "1,2"], "torque limit: 2 values given, the robot has 3 actuated joints (joint1, joint2, "
                                "joint3): give one number (every actuated joint) or one per actuated joint"),
    (["--torque-limit", "abc"], "argument --torque-limit"),
    (["--joint-limits=1:0"], "position_limits: the lower limit must be below the upper, not at joint1 (1.0 >= 0.0)"),
    (["--joint-limits=0:nan"], "argument --joint-limits: expected 'urdf' or LO:HI"),
    (["--joint-limits=-3:3"], "the initial state violates joint1's lower position limit (-3 rad) by 0.1416 rad"),
    (["--joint-limits"], "position_limits: no finite position limit on the selected joints: the robot 'arm4' has "
                         "no position limits in its model (URDF); give them as --joint-limits=LO:HI[,...]"),
    (["--joint-limits=-4:4,-1:1"], "position_limits: lower must be a number or have shape (4,)"),
])
def test_swingup_bad_limits_exit_2_and_name_the_problem(argv, message, tmp_path, capsys, caplog):
    assert main(["swingup", "--out", str(tmp_path), "--duration", "0.001", *argv]) == 2
    assert message in _errors(capsys, caplog)


@pytest.mark.parametrize("value", ["0", "-0.5", "nan", "inf"])
def test_anymal_bad_mu_exits_2(value, tmp_path, capsys, caplog):
    assert main(["anymal", "--out", str(tmp_path), f"--mu={value}"]) == 2
    assert "argument --mu: mu (the friction coefficient) must be a positive finite number" in _errors(capsys, caplog)


def test_help_states_the_limit_defaults(capsys):
    assert main(["swingup", "--help"]) == 0
    out = capsys.readouterr().out
    assert "--torque-limit" in out and "--joint-limits" in out and "(default: none)" in out
    assert main(["anymal", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "Default: no cone in the controller, MuJoCo friction 1" in out
    assert "--torque-limits {none,urdf}" in out and "(default: none)" in out


def test_cgmres_with_limits_exits_2_naming_newton(tmp_path, capsys, caplog):
    assert main(["swingup", "--out", str(tmp_path), "--torque-limit", "50", "--duration", "0.001"]) == 2
    err = _errors(capsys, caplog)
    assert "C/GMRES does not take inequality constraints (the problem has torque_limits)" in err
    assert "--controller newton" in err and "Traceback" not in err


def test_newton_with_a_torque_limit_respects_it_in_the_plant(tmp_path, capsys):
    assert main(["swingup", "--out", str(tmp_path), "--controller", "newton", "--torque-limit", "5",
                 "--simulator", "pinocchio", "--duration", "0.1", "--no-progress"]) in (0, 1)
    summary = json.loads(capsys.readouterr().out)
    c = summary["constraints"]
    assert c["plant"]["torque"]["max_violation"] == 0.0
    assert c["plan"]["samples"] == 10 and c["plan"]["torque"]["max_violation"] < 1e-6
    assert c["plant"]["torque"]["active_fraction"] > 0.5  # the limit binds while the arm pumps


@pytest.mark.parametrize("simulator", ["pinocchio", pytest.param("mujoco", marks=pytest.mark.slow)])
def test_ipopt_swingup_with_a_torque_limit_in_both_plants(simulator, tmp_path):
    """The first updates from hanging push against |u| <= 20 N m (the unconstrained swing-up peaks at 151 N m;
    the horizon grows fast, alpha = 30, so that it binds from the second update on): planned and applied
    torques within it (Ipopt relaxes its bounds by 1e-8 relative), the bound active; the plant is limited to
    the same numbers."""
    from idmpc.experiments.swingup import SwingupSettings, run_swingup
    s = SwingupSettings(controller="ipopt", simulator=simulator, torque_limit=20.0, N=10, alpha=30.0, duration=0.011)
    summary = run_swingup(s, out_dir=tmp_path, progress=False, plot=False)
    assert summary["failure"] is None
    c = summary["constraints"]
    assert c["plan"]["samples"] == 2 and 0 <= c["plan"]["torque"]["max_violation"] < 1e-6
    assert c["plan"]["torque"]["active_fraction"] == 0.5  # not at t = 0 (zero horizon), at t = 0.01 s
    assert c["plant"]["torque"]["max_violation"] == 0.0 and c["plant"]["torque"]["active_fraction"] > 0.7
    from idmpc.closedloop import Log
    run = Log.load(summary["files"]["log"])
    assert np.abs(run.u_applied).max() <= 20.0 + 1e-9
    assert np.abs(run.u).max() > 19.9  # the command is at the limit (Ipopt's bound) ...
    assert np.abs(run.u).max() <= 20.0 + 1e-6


def test_mujoco_plant_takes_the_torque_limits_and_joint_ranges():
    from idmpc.closedloop.mujoco_plant import MujocoPlant
    r = planar_arm(3, passive=[2])
    plant = MujocoPlant(r)
    plant.set_torque_limits(np.array([-2.0, -3.0, -np.inf]), np.array([2.0, 1.0, np.inf]))
    plant.set_joint_ranges(np.array([-0.1, -np.inf, -1.0]), np.array([0.1, np.inf, 1.0]))
    plant.reset(np.zeros(3), np.zeros(3))
    plant.step(np.array([50.0, -50.0, 9.0]), 0.2)
    assert np.allclose(plant.applied_tau, [2.0, -3.0, 0.0])  # clipped per motor; the passive joint has none
    q, _ = plant.state()
    assert q[0] <= 0.1 + 0.02 and plant.describe()["joint_limits"]  # MuJoCo's soft limit holds it near 0.1
    with pytest.raises(ValueError, match="lower must be below upper"):
        plant.set_torque_limits(np.full(3, 1.0), np.full(3, 1.0))


def test_pinocchio_plant_clips_to_the_set_limits():
    from idmpc.closedloop import PinocchioPlant
    r = planar_arm(2)
    plant = PinocchioPlant(r)
    plant.set_torque_limits(np.array([-1.0, -np.inf]), np.array([0.5, np.inf]))
    plant.reset(np.zeros(2), np.zeros(2))
    plant.step(np.array([3.0, -7.0]), 1e-3)
    assert np.array_equal(plant.applied_tau, [0.5, -7.0]) and plant.describe()["effort_limits"]


def test_newton_plan_is_read_with_its_torques():
    """The plan of Newton/Riccati (states, accelerations) gives U = ID at its stages: its first row is the
    torque the update returned (the iterate's x_0 is the measured state after a full step)."""
    from idmpc.solver.newton import NewtonRiccati, NewtonSettings
    from idmpc.stage import StageModel
    r = planar_arm(3, passive=[2])
    p = quadratic_problem(r, np.zeros(3), 1.0, 0.1, 0.005, 1e-4, Horizon(N=8, Tf=0.5, alpha=1.0))
    c = NewtonRiccati(p, NewtonSettings(max_iter_per_update=3))
    q, v = np.array([0.3, -0.2, 0.1]), np.zeros(3)
    c.init(0.0, q, v)
    u = c.update(1e-3, q, v)
    ti, Q, V, A, U, F, (tN, qN, vN) = planned_stages(c, StageModel(p, 8))
    assert ti.shape == (8,) and math.isclose(ti[0], 1e-3) and tN > ti[-1]
    assert np.allclose(Q[0], q, atol=1e-8) and np.allclose(U[0], u, atol=1e-6)
    # the monitor on a problem with a torque limit the plan exceeds: the violation is the plan's excess
    lim = 0.5 * float(np.abs(U[:, r.actuated_dofs]).max())
    pl = quadratic_problem(r, np.zeros(3), 1.0, 0.1, 0.005, 1e-4, Horizon(N=8, Tf=0.5, alpha=1.0),
                           inequalities=[TorqueLimits(limit=lim)])
    mon = ConstraintMonitor(pl, c, plant=None, every=1)
    mon(0, None)
    s = mon.summary(type("Run", (), {"__len__": lambda self: 0})())
    assert math.isclose(s["plan"]["torque"]["max_violation"], lim, rel_tol=1e-6)
    assert s["plan"]["torque"]["active_fraction"] == 1.0


def test_mujoco_contact_forces_against_the_cone():
    """ANYmal standing in MuJoCo with friction 0.5: the measured contact forces carry its weight and lie in the
    cone (elliptic in MuJoCo, the same mu); a cone narrower than the feet's largest |f_t| / f_n is violated."""
    import mujoco
    import pinocchio as pin

    from idmpc.closedloop.mujoco_anymal import anymal_plant
    from idmpc.experiments.anymal import AnymalSettings, build_problem, initial_state
    from idmpc.robot.anymal import anymal
    robot = anymal()
    plant = anymal_plant(robot, friction=0.5)
    q0, _ = initial_state(plant, robot, settle=0.2)
    weight = -pin.computeTotalMass(robot.model) * robot.model.gravity.linear[2]
    f, fn, ratio = np.zeros(6), 0.0, 0.0
    for i in range(plant.mjdata.ncon):
        mujoco.mj_contactForce(plant.mjmodel, plant.mjdata, i, f)
        fn += abs(f[0])
        ratio = max(ratio, np.hypot(f[1], f[2]) / abs(f[0]))
    assert plant.mjdata.ncon == 4 and abs(fn - weight) < 0.05 * weight and 0 < ratio < 0.5
    for mu, inside in ((0.5, True), (0.5 * ratio, False)):
        problem, _ = build_problem(AnymalSettings(mu=mu), robot, q0)
        assert isinstance(problem.inequalities[0], FrictionCone)
        mon = ConstraintMonitor(problem, controller=None, plant=plant, every=10**9)
        mon._sample_contacts(plant)
        assert (mon.cone_excess[-1] <= 0) == inside
        assert (mon.cone_violation[-1] > 0) == (not inside)


@pytest.mark.slow
def test_newton_plan_on_anymal_gives_forces_and_torques():
    """ANYmal (Newton/Riccati without inequalities) standing in MuJoCo: the monitor reads its plan (forces,
    U = ID with the controller's contact targets) and evaluates a cone and the URDF's torque limits on it."""
    from idmpc.closedloop.mujoco_anymal import anymal_plant
    from idmpc.experiments.anymal import AnymalSettings, build, build_problem, initial_state
    from idmpc.robot.anymal import anymal
    robot = anymal()
    plant = anymal_plant(robot, friction=0.5)
    q0, v0 = initial_state(plant, robot, settle=0.2)
    robot, _, _, c, _ = build(AnymalSettings(controller="newton"), q0, robot)
    c.init(0.0, q0, v0)
    u = c.update(2.5e-3, q0, v0)
    problem, _ = build_problem(AnymalSettings(mu=0.5, torque_limits="urdf"), robot, q0)
    mon = ConstraintMonitor(problem, c, plant, every=1)
    mon(0, plant)
    ti, Q, V, A, U, F, _ = planned_stages(c, mon._stage_model)
    assert np.allclose(U[0], u, atol=1e-8) and F.shape == (20, 12) and np.all(F[:, 2::3] > 0)
    s = mon.summary(type("Run", (), {"__len__": lambda self: 0})())
    assert s["plan"]["samples"] == 1 and s["plan"]["friction"]["max_violation"] == 0.0
    assert s["plan"]["torque"]["max_violation"] == 0.0
    assert len(mon.cone_excess) == 1 and mon.cone_excess[0] <= 0


def test_limit_plant_gives_the_plant_the_problem_limits():
    """The swing-up's components reach the MuJoCo model (motor and joint ranges, per joint) and the Pinocchio
    plant's clipping with the same numbers."""
    from idmpc.closedloop import PinocchioPlant
    from idmpc.closedloop.mujoco_plant import MujocoPlant
    from idmpc.experiments.limit_options import limit_plant, swingup_inequalities
    r = planar_arm(4, passive=[3])
    ineq = swingup_inequalities((10.0, 20.0, 30.0), ((-4.0, 4.0), (-1.0, 1.0), (-np.inf, np.inf), (-2.0, 2.5)))
    p = quadratic_problem(r, np.zeros(4), 1.0, 0.1, 0.005, 1e-4, Horizon(N=3), inequalities=ineq)
    mj = MujocoPlant(r)
    limit_plant(mj, p)
    m = mj.mjmodel
    assert np.array_equal(m.actuator_ctrlrange, [[-10.0, 10.0], [-20.0, 20.0], [-30.0, 30.0]])
    assert m.actuator_ctrllimited.all()
    assert m.jnt_limited.tolist() == [1, 1, 0, 1]
    assert np.array_equal(m.jnt_range[[0, 1, 3]], [[-4.0, 4.0], [-1.0, 1.0], [-2.0, 2.5]])
    pp = PinocchioPlant(r)
    limit_plant(pp, p)
    pp.reset(np.zeros(4), np.zeros(4))
    pp.step(np.full(4, 100.0), 1e-3)
    assert np.array_equal(pp.applied_tau, [10.0, 20.0, 30.0, 0.0])


def test_settings_check_the_limits():
    from idmpc.experiments.anymal import AnymalSettings
    from idmpc.experiments.swingup import SwingupSettings
    with pytest.raises(ValueError, match="mu .* must be a positive finite number, got 0"):
        AnymalSettings(mu=0)
    with pytest.raises(ValueError, match=r"torque_limits must be one of \('none', 'urdf'\), got 'max'"):
        AnymalSettings(torque_limits="max")
    with pytest.raises(ValueError, match="torque limit: 4 values given, the robot has 3 actuated joints"):
        SwingupSettings(torque_limit=(1.0, 2.0, 3.0, 4.0))
    with pytest.raises(ValueError, match="joint limits contain NaN"):
        SwingupSettings(joint_limits=((0.0, float("nan")),))
    assert SwingupSettings(torque_limit=np.array([1.0, 2.0, 3.0])).torque_limit == (1.0, 2.0, 3.0)
