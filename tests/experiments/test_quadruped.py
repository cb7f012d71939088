"""The quadruped configurations of the twisting experiment: Solo12's, and a robot without one."""

import numpy as np
import pinocchio as pin
import pytest

from idmpc.cli import main
from idmpc.experiments.anymal import AnymalSettings, build_problem, initial_state
from idmpc.experiments.quadruped import quadruped_config
from idmpc.problem.contacts import gravity_compensating_forces


def test_solo12_configuration_stands_on_its_feet():
    cfg = quadruped_config("solo12")
    robot = cfg.load()
    assert cfg.feet == ("FL_FOOT", "FR_FOOT", "HL_FOOT", "HR_FOOT")
    q = cfg.standing_configuration(robot)
    data = robot.create_data()
    pin.framesForwardKinematics(robot.model, data, q)
    z = [data.oMf[robot.frame_id(f)].translation[2] for f in cfg.feet]
    np.testing.assert_allclose(z, cfg.foot_radius, atol=1e-9)     # the symmetric pose: all feet on the floor
    # the base above the feet, the legs under the base: its length scale is its standing height over ANYmal's
    assert 0.1 < q[2] < 0.3
    anymal = quadruped_config("anymal")
    assert cfg.length_scale(robot) == pytest.approx(q[2] / anymal.standing_configuration(anymal.load())[2])
    assert anymal.length_scale(anymal.load()) == 1.0


def test_solo12_plant_settles_and_the_problem_balances_its_weight():
    cfg = quadruped_config("solo12")
    robot = cfg.load()
    plant = cfg.plant(robot)
    q0, v0 = initial_state(plant, robot, 0.2, cfg)
    plant.close()
    q_stand = cfg.standing_configuration(robot)
    assert abs(q0[2] - q_stand[2]) < 2e-3 and np.linalg.norm(v0) < 1e-2       # settled where it was put
    settings = AnymalSettings(robot="solo12", controller="newton", N=5)
    problem, refs = build_problem(settings, robot, q0)
    assert [c.frame for c in problem.contacts] == list(cfg.feet)
    weight = pin.computeTotalMass(robot.model) * 9.81
    f = np.asarray(refs["f_ref"]).reshape(4, 3)
    assert f[:, 2].sum() == pytest.approx(weight, rel=1e-6)
    np.testing.assert_allclose(refs["f_ref"], gravity_compensating_forces(robot, problem.contacts, q0))


def test_unknown_quadruped_is_named():
    with pytest.raises(ValueError, match=r"no quadruped configuration for 'spot'; configured: anymal, solo12"):
        quadruped_config("spot")
    with pytest.raises(ValueError, match="no quadruped configuration for 'go1'"):
        AnymalSettings(robot="go1")


def test_anymal_cli_unknown_robot_exits_2(tmp_path, capsys, caplog):
    assert main(["anymal", "--robot", "robots/dog.urdf", "--duration", "0.01", "--out", str(tmp_path)]) == 2
    assert "no quadruped configuration for 'robots/dog.urdf'" in capsys.readouterr().err + caplog.text


@pytest.mark.slow
def test_solo12_stands_and_twists_under_newton(tmp_path):
    """Solo12 through the first 0.75 s of the twist (t1 = 0.25 s), Newton as ANYmal's: no fall, the base
    height and the feet within the robot's scaled targets, the yaw following its reference; its replay video."""
    settings = AnymalSettings(robot="solo12", controller="newton", duration=1.0, t1=0.25, settle=0.2)
    from idmpc.experiments.anymal import _replay_video, run_anymal
    s = run_anymal(settings, out_dir=tmp_path, progress=False, plot=False)
    video = _replay_video(settings, s, fps=5)        # what --video writes (at 30 fps), beside the log
    assert video.parent == tmp_path and video.suffix in (".mp4", ".gif") and video.stat().st_size > 0
    assert s["failure"] is None and not s["fell"], s["fell_reason"]
    assert s["robot"] == "solo12" and 0.4 < s["length_scale"] < 0.6
    assert s["targets"]["max_base_height_error"] == pytest.approx(0.02 * s["length_scale"])
    assert s["max_base_height_error"] < s["targets"]["max_base_height_error"]
    assert s["max_foot_slip"] < s["targets"]["max_foot_slip"]
    assert s["yaw_tracking_rms"] < 0.02

