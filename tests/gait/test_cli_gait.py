"""The ``idmpc gait`` command: bad usage exits 2 naming the problem; a short trot in MuJoCo (slow)."""

import json

import numpy as np

import pytest

from idmpc.cli import main


@pytest.mark.parametrize("argv, message", [
    (["--vx", "1.5"], "command vx = 1.5 is out of its range [-1, 1]"),
    (["--vy", "0.8"], "command vy = 0.8 is out of its range [-0.5, 0.5]"),
    (["--yaw-rate", "-3"], "command yaw_rate = -3 is out of its range [-1, 1]"),
    (["--gait", "walk", "--swing-time", "0.3", "--stance-time", "0.5"], "at least 3 x swing_time"),
    (["--step-height", "0.5"], "step_height = 0.5 is out of its range [0, 0.25]"),
    (["--gait", "gallop"], "argument --gait: invalid choice: 'gallop'"),
    (["--duration", "0"], "argument --duration: must be a positive number, got 0"),
    (["--mu", "0"], "argument --mu: must be a positive number, got 0"),
    (["--torque-limits", "max"], "argument --torque-limits: invalid choice: 'max'"),
    (["--touchdown-target", "late"], "argument --touchdown-target: invalid choice: 'late'"),
    (["--foot-weight", "-1"], "argument --foot-weight: must be a positive number, got -1"),
])
def test_bad_usage_exits_2(argv, message, tmp_path, capsys, caplog):
    assert main(["gait", *argv, "--out", str(tmp_path)]) == 2
    assert message in capsys.readouterr().err + caplog.text


def test_help_lists_the_defaults(capsys):
    assert main(["gait", "--help"]) == 0
    out = capsys.readouterr().out
    assert "(default: trot)" in out and "(default: 0.3)" in out and "(default: 10.0)" in out


def test_gait_inequalities():
    """The friction cone of --mu on the four feet, and the URDF's effort limits only with "urdf"."""
    from idmpc.experiments.gait import gait_inequalities
    from idmpc.problem import FrictionCone, TorqueLimits
    from idmpc.robot.anymal import FOOT_FRAMES
    cone, torques = gait_inequalities(0.7, "urdf")
    assert isinstance(cone, FrictionCone) and float(cone._mu_in) == 0.7 and cone._contacts_in == list(FOOT_FRAMES)
    assert isinstance(torques, TorqueLimits)
    assert [type(c) for c in gait_inequalities(0.7, "none")] == [FrictionCone]
    with pytest.raises(ValueError, match="torque_limits must be one of .*none.*urdf.*, got 'max'"):
        gait_inequalities(0.7, "max")


@pytest.mark.slow
def test_trot_in_place_does_not_fall(tmp_path, capsys):
    """1.5 s in MuJoCo: stand 0.5 s, then two trot cycles in place; the summary on stdout and on disk."""
    code = main(["gait", "--vx", "0", "--duration", "1.5", "--no-progress", "--out", str(tmp_path)])
    summary = json.loads(capsys.readouterr().out)
    assert code in (0, 1)
    assert not summary["fell"] and summary["failure"] is None
    assert summary["n_updates"] == 600
    assert summary["max_base_height_error"] < 0.03
    assert abs(summary["lateral_drift_max"]) < 0.05
    on_disk = json.loads(open(summary["files"]["json"]).read())
    assert on_disk["success"] == summary["success"] and on_disk["met"] == summary["met"]


def test_cone_violation():
    """Two feet, three samples: the excess ||f_t|| - mu f_n over stance feet only, the ratio, the share."""
    from idmpc.experiments.gait import cone_violation
    forces = np.array([[3.0, 4.0, 20.0, 100.0, 0.0, 1.0],    # foot 0: |f_t| = 5, f_n = 20; foot 1 in swing
                       [6.0, 8.0, 10.0, 0.0, 0.0, 50.0],     # foot 0: 10 over 10 (outside at mu 0.5)
                       [0.0, 0.0, 30.0, 1.0, 0.0, 40.0]])
    active = np.array([[True, False], [True, True], [True, True]])
    out = cone_violation(forces, active, 0.5)
    assert out["max_cone_excess"] == pytest.approx(5.0)
    assert out["max_tangential_ratio"] == pytest.approx(1.0)
    assert out["min_normal_force"] == pytest.approx(10.0)
    assert out["outside_share"] == pytest.approx(1 / 5)
    assert cone_violation(forces, np.zeros((3, 2), bool), 0.5)["max_cone_excess"] is None


def test_swing_clearance():
    """Complete swings only (a swing still in the air at the end is left out), above the lift-off height."""
    from idmpc.experiments.gait import swing_clearance
    z = np.array([[0.02, 0.0], [0.05, 0.0], [0.12, 0.1], [0.02, 0.3], [0.02, 0.2]])
    active = np.array([[True, True], [False, True], [False, False], [True, False], [True, False]])
    out = swing_clearance(z, active)
    assert out["swings"] == 1 and out["min_swing_clearance"] == pytest.approx(0.10)
    assert swing_clearance(z, np.ones((5, 2), bool))["swings"] == 0


@pytest.mark.slow
def test_trot_keeps_its_pace():
    """3 s at 0.6 m/s in MuJoCo (cones, torque limits): over the last 2 s the mean forward velocity within
    5 % of the command (a plan whose late swings aimed at the standing feet fell 10-30 % behind as it
    walked away from them), and the other criteria met."""
    from idmpc.experiments.gait import GaitRunSettings, judge, run_gait
    summary = run_gait(GaitRunSettings(vx=0.6, duration=3.0, window=2.0))
    verdict = judge(summary)
    assert not summary["fell"] and summary["failure"] is None
    assert summary["velocity_error_ratio"] < 0.05, summary["mean_velocity"]
    assert verdict["success"], verdict["met"]
