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
    out = " ".join(capsys.readouterr().out.split())
    assert "(default: trot)" in out and "(default: the robot's, anymal 0.3, solo12 0.2)" in out
    assert "(default: 10.0; with --script" in out and "(default: anymal)" in out


def test_unknown_robot_exits_2(tmp_path, caplog):
    """--robot names a configured quadruped; another name (or a URDF path) is bad usage naming the configured."""
    assert main(["gait", "--robot", "spot", "--out", str(tmp_path)]) == 2
    assert "no quadruped configuration for 'spot'; configured: anymal, solo12" in caplog.text


def test_robot_defaults_and_criteria():
    """ANYmal's defaults as they were (0.3 m/s, 0.1 m steps, the criteria unscaled); Solo12's step height and
    length criteria are ANYmal's times its standing height over ANYmal's, its speed its configuration's."""
    from idmpc.experiments.gait import CRITERIA, GaitRunSettings, criteria, judge
    from idmpc.experiments.quadruped import quadruped_config
    a = GaitRunSettings()
    assert (a.vx, a.step_height) == (0.3, 0.1) and criteria(1.0) == CRITERIA
    solo = quadruped_config("solo12")
    scale = solo.standing_scale()
    assert 0.4 < scale < 0.6
    s = GaitRunSettings(robot="solo12")
    assert s.vx == solo.gait_speed and s.step_height == pytest.approx(0.1 * scale)
    c = criteria(scale)
    assert c["max_stance_foot_slip"] == pytest.approx(0.02 * scale) and c["velocity_error_ratio"] == 0.1
    # a slip of 1.5 cm meets ANYmal's 2 cm and fails Solo12's scaled bound
    summary = {"fell": False, "velocity_error_ratio": 0.0, "lateral_drift_max": 0.0, "max_base_height_error": 0.0,
               "max_stance_foot_slip": 0.015}
    assert judge(summary)["success"] and not judge({**summary, "criteria": c})["success"]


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


def test_outputs_figures_video_and_log(tmp_path):
    """A short run (0.1 s in MuJoCo, 40 updates) writes the log with the figures' arrays, the three
    figures (PNG), the replay video and the JSON, all listed in the summary's files."""
    from idmpc.closedloop.log import Log
    from idmpc.experiments.gait import GaitRunSettings, run_gait
    from idmpc.experiments.gait_plots import plot_gait_forces
    s = run_gait(GaitRunSettings(duration=0.1), out_dir=tmp_path, video=True)
    files = s["files"]
    assert set(files) == {"log", "json", "velocity_figure", "contacts_figure", "forces_figure", "video"}
    for key in ("velocity_figure", "contacts_figure", "forces_figure"):
        with open(files[key], "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n", key
    assert files["video"].endswith((".mp4", ".gif")) and open(files["video"], "rb").read(64)
    assert json.loads(open(files["json"]).read())["files"] == files
    log = Log.load(files["log"])
    n = s["n_updates"]
    assert n == 40
    # the update against its floor: it makes at least the floor's Pinocchio calls
    timing = s["timing"]
    assert timing["update_floor_ms"] > 0 and timing["median_update_over_floor"] > 1
    assert timing["p99_update_over_floor"] >= timing["median_update_over_floor"]
    shapes = {k: log.extra[k].shape for k in ("velocity_heading", "velocity_command", "active", "foot_heights",
                                              "forces")}
    assert shapes == {"velocity_heading": (n, 3), "velocity_command": (n, 3), "active": (n, 4),
                      "foot_heights": (n, 4), "forces": (n, 12)}
    # standing before t_start: the command is zero, all four feet down, the feet's heights the plant's spheres
    assert np.all(log.extra["velocity_command"] == 0) and np.all(log.extra["active"] == 1)
    assert np.all(np.abs(log.extra["foot_heights"] - 0.01) < 5e-3)
    del log.extra["forces"]
    with pytest.raises(ValueError, match="the log has no forces: not a log of idmpc gait"):
        plot_gait_forces(log, tmp_path / "f.png", ["a", "b", "c", "d"], 0.5)


def _script(tmp_path, content):
    path = tmp_path / "script.json"
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return str(path)


@pytest.mark.parametrize("content, extra, message", [
    (None, [], "script {path}: cannot read it (No such file or directory)"),
    ("[{", [], "script {path}: not JSON"),
    ({"steps": []}, [], "script {path}: an object must have one key, \"segments\", got ['steps']"),
    ([{"duration": -1.0}], [], "script {path}: segment 0: duration must be positive, got -1"),
    ([{"duration": 1.0}, {"duration": 2.0, "gait": "gallop"}], [], "script {path}: segment 1: gait must be one of"),
    ([{"duration": 2.0, "gait": "trot", "vx": 1.2}], [],
     "script {path}: segment 0: command vx = 1.2 is out of its range [-1, 1]"),
    ([{"duration": 2.0, "gait": "trot", "vy": 0.6}], [],
     "script {path}: segment 0: command vy = 0.6 is out of its range [-0.5, 0.5]"),
    ([{"duration": 0.3, "gait": "trot"}], [], "segment 0: its duration 0.3 s is shorter than one trot cycle (0.5 s)"),
    ([{"duration": 1.0}, {"duration": 4.0, "gait": "walk"}], ["--stance-time", "0.5"],
     "segment 1: walk: stance_time 0.5 must be at least 3 x swing_time"),
])
def test_bad_scripts_exit_2(content, extra, message, tmp_path, capsys, caplog):
    path = str(tmp_path / "missing.json") if content is None else _script(tmp_path, content)
    assert main(["gait", "--script", path, *extra, "--out", str(tmp_path)]) == 2
    assert message.format(path=path) in capsys.readouterr().err + caplog.text


def test_default_script_and_its_stance_time():
    """The default script: stand, trot forward, turn by pi, trot forward (back), stand; a script with a
    walk defaults to the walk's stance time (3 x the swing time)."""
    from idmpc.experiments.gait import GaitRunSettings, load_script
    from idmpc.gait import Schedule
    sched = load_script("default")
    assert [seg.gait for seg in sched.segments] == ["stand", "trot", "trot", "trot", "stand"]
    turn = sched.segments[2]
    assert turn.yaw_rate * turn.duration == pytest.approx(np.pi) and sched.segments[1].vx == sched.segments[3].vx > 0
    s = GaitRunSettings(script="default")
    assert s.resolved_duration() == pytest.approx(0.5 + 21.0) and s.resolved_stance() == 0.25
    assert GaitRunSettings(script="default", duration=2.0).resolved_duration() == 2.0
    assert GaitRunSettings().resolved_duration() == 10.0
    walk = GaitRunSettings(script="x.json", swing_time=0.2)
    walk.schedule = lambda: Schedule([{"duration": 1.0}, {"duration": 3.2, "gait": "walk"}])
    assert walk.resolved_stance() == pytest.approx(0.6) and walk.gait_settings().stance_time == pytest.approx(0.6)


def test_segment_summary():
    """Each nonzero component within 10 % of its command, each zero one within 0.05, over the window from
    1 s (at most half the segment) after its start; a segment not run to its end is not met."""
    from idmpc.experiments.gait import segment_summary
    from idmpc.gait import Schedule
    sched = Schedule([{"duration": 1.0}, {"duration": 2.0, "gait": "trot", "vx": 0.3, "yaw_rate": 0.5},
                      {"duration": 2.0, "gait": "trot", "vx": -0.2}])
    t = np.arange(0.0, 5.0, 0.01)
    vh = np.zeros((len(t), 3))
    vh[(t >= 1.5) & (t < 3.5)] = [0.28, 0.02, 0.52]  # segment 1's window [2.5, 3.5): within 10 % and 0.05
    vh[(t >= 2.0) & (t < 2.5)] = [9.0, 9.0, 9.0]      # its transition, left out
    vh[t >= 3.5] = [-0.17, 0.0, 0.0]                   # segment 2 15 % slow, and cut at 5 s before its end
    rows = segment_summary(t, vh, sched, np.array([0.5, 1.5, 3.5]))
    assert rows[0]["window"] == [1.0, 1.5] and rows[0]["met"] and rows[0]["errors"]["vx"] == 0.0
    assert rows[1]["window"] == [2.5, 3.5] and rows[1]["met"]
    assert rows[1]["errors"] == pytest.approx({"vx": 0.02 / 0.3, "vy": 0.02, "yaw_rate": 0.02 / 0.5})
    assert not rows[2]["met"] and not rows[2]["reached"] and rows[2]["errors"]["vx"] == pytest.approx(0.15)
    late = segment_summary(t[:100], vh[:100], sched, np.array([0.5, 1.5, 3.5]))
    assert late[2]["mean"] is None and not late[2]["met"]


def test_script_run_lists_its_segments(tmp_path, capsys):
    """0.1 s of a script in MuJoCo: the summary names the script and its segments (none reached, so not
    met), the outputs carry the script's tag, and there is no video without --video (as idmpc anymal)."""
    path = _script(tmp_path, {"segments": [{"duration": 0.5}, {"duration": 0.5, "gait": "trot", "vx": 0.1}]})
    code = main(["gait", "--script", path, "--duration", "0.1", "--no-progress", "--out", str(tmp_path)])
    s = json.loads(capsys.readouterr().out)
    assert code == 1 and s["script"] == path and [row["gait"] for row in s["segments"]] == ["stand", "trot"]
    assert not any(row["reached"] for row in s["segments"]) and s["velocity_error_ratio"] is None
    assert s["files"]["log"].endswith("gait_script_script.npz") and "video" not in s["files"]
    assert "forces_figure" in s["files"]
    assert s["met"]["segments"] is False and "velocity_error_ratio" not in s["met"] and not s["success"]


@pytest.mark.slow
def test_script_stand_trot_stand(tmp_path, capsys):
    """A script in MuJoCo: stand 0.3 s, trot in place one cycle (0.5 s), stand 0.3 s (1.6 s in all, the first
    0.5 s standing before the script): it does not fall and each segment's velocity stays near zero."""
    path = _script(tmp_path, [{"duration": 0.3}, {"duration": 0.5, "gait": "trot"}, {"duration": 0.3}])
    code = main(["gait", "--script", path, "--no-progress", "--out", str(tmp_path)])
    summary = json.loads(capsys.readouterr().out)
    assert code in (0, 1) and not summary["fell"] and summary["n_updates"] == 640
    assert [row["reached"] for row in summary["segments"]] == [True, True, True]
    assert summary["met"]["segments"], summary["segments"]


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


def test_solo12_gait_controller_builds_and_updates():
    """Solo12's gait controller from its configuration alone: its feet (front/hind-first names) get the
    trot's legs, its cones and torque rows are on them, and one update from its standing pose gives finite
    joint torques within the URDF's effort limits and no force on a swing foot."""
    from idmpc.experiments.gait import GaitRunSettings, gait_controller
    s = GaitRunSettings(robot="solo12", N=8, t_start=0.0)
    cfg = s.config
    robot = cfg.load()
    q0 = cfg.standing_configuration(robot)
    c = gait_controller(s, robot, q0)
    assert c.planner.feet == cfg.feet == ("FL_FOOT", "FR_FOOT", "HL_FOOT", "HR_FOOT")
    cone = c.problem.inequalities[0]
    assert cone._contacts_in == list(cfg.feet)
    c.init(0.0, q0, np.zeros(robot.nv))
    u = c.update(0.01, q0, np.zeros(robot.nv))
    # the trot's first pair (LF with RH: Solo12's FL and HR) is in swing at t = 0.01 s
    np.testing.assert_array_equal(c.active_now, [False, True, True, False])
    assert np.all(np.isfinite(u))
    assert np.all(np.abs(u[6:]) <= robot.effort_limit[6:] + 1e-9)
    F = c.solver.F.reshape(8, 4, 3)
    np.testing.assert_array_equal(F[~c.solver.stages.active], 0.0)


@pytest.mark.slow
def test_solo12_trots(tmp_path, capsys):
    """1.5 s of Solo12 in MuJoCo at its default speed (stand 0.5 s, two trot cycles): it does not fall, its
    files carry its name, and the summary judges it by its scaled criteria."""
    code = main(["gait", "--robot", "solo12", "--duration", "1.5", "--no-progress", "--out", str(tmp_path)])
    summary = json.loads(capsys.readouterr().out)
    assert code in (0, 1)
    assert summary["robot"] == "solo12" and not summary["fell"] and summary["failure"] is None
    assert summary["n_updates"] == 600
    assert summary["criteria"]["max_base_height_error"] < 0.03
    assert summary["max_base_height_error"] < summary["criteria"]["max_base_height_error"]
    assert summary["max_stance_foot_slip"] < summary["criteria"]["max_stance_foot_slip"]
    assert summary["files"]["json"].split("/")[-1].startswith("solo12_gait_trot_vx0.2")
