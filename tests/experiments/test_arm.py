"""The manipulator demo (``idmpc arm``): its summary, its target, its bad input."""

import json

import numpy as np
import pinocchio as pin
import pytest

from idmpc.cli import main
from idmpc.experiments.arm import ARM_CONFIGS, CircleTarget, load_arm
from idmpc.robot.library import EXAMPLE_ROBOTS, example_robot_urdf


def _errors(capsys, caplog) -> str:
    return capsys.readouterr().err + caplog.text


def test_circle_target_starts_at_the_tool_and_ramps_its_radius():
    M0 = pin.SE3(pin.rpy.rpyToMatrix(0.1, 0.2, 0.3), np.array([0.5, 0.1, 0.3])).homogeneous
    target = CircleTarget(M0, radius=0.1, frequency=0.5, ramp=1.0, plane="yz")
    t = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 3.0])
    M = target(t)
    np.testing.assert_allclose(M[0], M0, atol=1e-15)                      # starts where the tool is
    np.testing.assert_allclose(M[:, :3, :3], np.broadcast_to(M0[:3, :3], (6, 3, 3)))   # orientation held
    np.testing.assert_allclose(M[:, 3], np.broadcast_to([0, 0, 0, 1.0], (6, 4)))
    centre = M0[:3, 3] + [0.0, 0.0, 0.1]
    after = np.linalg.norm(M[2:, :3, 3] - centre, axis=1)               # full radius once ramped up
    np.testing.assert_allclose(after, 0.1, atol=1e-12)
    np.testing.assert_allclose(M[:, 0, 3], M0[0, 3])                    # in the y-z plane
    assert target.radius_at(0.5) == pytest.approx(0.05)                 # 3 s² - 2 s³ at s = 1/2


def test_arm_cli_short_run_writes_its_summary(tmp_path, capsys):
    code = main(["arm", "--duration", "0.05", "--no-progress", "--out", str(tmp_path)])
    assert code in (0, 1)
    printed = json.loads(capsys.readouterr().out)
    summary = json.loads((tmp_path / "arm_ur5.json").read_text())
    assert printed["tracking"] == summary["tracking"]
    for key in ("position_rms_mm", "position_max_mm", "orientation_rms_mrad", "orientation_max_mrad"):
        assert np.isfinite(summary["tracking"][key])
    assert summary["tracking"]["position_max_mm"] < 1.0     # 50 ms into the ramp, the tool is on the target
    assert summary["limits"]["torque_violation"] is False and summary["limits"]["joint_limit_violation"] is False
    assert summary["limits"]["effort_limit"] == [150.0, 150.0, 150.0, 28.0, 28.0, 28.0]
    for key in ("median", "p99", "max"):
        assert summary["update_time_ms"][key] > 0 and summary["update_cpu_time_ms"][key] > 0
    assert summary["timing"]["update_floor_ms"] > 0 and summary["timing"]["median_update_over_floor"] > 0
    assert summary["n_updates"] == 50 and summary["robot"] == "ur5" and summary["tip"] == "tool0"
    for name in ("log", "path", "errors", "torques", "json"):
        assert (tmp_path / summary["files"][name].split("/")[-1]).is_file()
    assert "video" not in summary["files"]


@pytest.mark.parametrize("argv, message", [
    (["--robot", "kuka"], "robot 'kuka' is neither a manipulator of example-robot-data (panda, ur5) nor a URDF file"),
    (["--robot", "solo12"], "robot 'solo12' is a legged robot (free-flyer base), not a manipulator"),
    (["--tip", "flange"], "unknown frame 'flange' in model 'ur5'"),
    (["--robot", "URDF"], "has no known tool frame: name it with --tip"),
])
def test_arm_cli_bad_input_exits_2_naming_it(argv, message, tmp_path, capsys, caplog):
    argv = [str(example_robot_urdf(EXAMPLE_ROBOTS["ur5"].urdf)) if a == "URDF" else a for a in argv]
    assert main(["arm", *argv, "--duration", "0.01", "--out", str(tmp_path)]) == 2
    assert message in _errors(capsys, caplog)


def test_a_urdf_path_loads_as_the_named_robot():
    robot, config = load_arm(str(example_robot_urdf(EXAMPLE_ROBOTS["ur5"].urdf)))
    assert config is None and robot.nq == 6
    robot, config = load_arm("panda")
    assert config is ARM_CONFIGS["panda"] and len(config.q0) == robot.nq


@pytest.mark.slow
def test_ur5_tracks_the_circle_in_closed_loop(tmp_path):
    """2 s (the ramp, then a full circle's first half): the demo's tracking targets over the last second."""
    from idmpc.experiments.arm import ArmSettings, run_arm
    s = run_arm(ArmSettings(duration=2.0, window=1.0), out_dir=tmp_path, progress=False, plot=False)
    assert s["failure"] is None
    assert s["tracking"]["position_rms_mm"] < 1.0 and s["tracking"]["orientation_rms_mrad"] < 2.0
    assert not s["limits"]["torque_violation"] and not s["limits"]["joint_limit_violation"]
    assert s["limits"]["max_torque_over_limit_commanded"] < 0.5
    # the outcome is the control's; the update time's target is reported beside it
    assert s["success"] is True and isinstance(s["update_time_target_met"], bool)
