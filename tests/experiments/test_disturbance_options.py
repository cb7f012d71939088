"""The disturbance options of the experiment commands."""

import json

import pytest

from idmpc.cli import build_parser, main
from idmpc.closedloop.disturbances import Push
from idmpc.experiments.disturbance_options import disturbances_from_args


def _parse(*argv):
    return build_parser().parse_args(["swingup", *argv])


def test_options_make_the_disturbances():
    args = _parse("--noise-q", "0.01", "--noise-v", "0.1,0.2", "--delay", "2", "--mass-scale", "1.2",
                  "--link-mass-scale", "link2=0.5", "--payload", "tip=0.3", "--damping", "0.05",
                  "--push", "1,0.1,10,0,0,tip", "--push", "2,0.2,0,5,0", "--disturbance-seed", "4")
    d = disturbances_from_args(args)
    assert (d.noise_q, d.noise_v, d.delay, d.mass_scale, d.seed) == (0.01, (0.1, 0.2), 2, 1.2, 4)
    assert d.link_mass_scale == {"link2": 0.5} and d.payload == {"tip": 0.3} and d.damping == 0.05
    assert d.pushes == (Push(1.0, 0.1, (10.0, 0.0, 0.0), "tip"), Push(2.0, 0.2, (0.0, 5.0, 0.0)))
    assert disturbances_from_args(_parse()) is None


@pytest.mark.parametrize("argv, message", [
    (["--push", "1,2,3"], "expected TIME,DURATION,FX,FY,FZ[,FRAME], got '1,2,3'"),
    (["--push", "1,-2,3,0,0"], "push duration must be a finite number > 0"),
    (["--noise-q", "-1"], "expected numbers >= 0, got '-1'"),
    (["--delay", "x"], "expected an integer, got 'x'"),
    (["--payload", "tip"], "expected NAME=NUMBER"),
])
def test_bad_options_exit_2_naming_the_problem(argv, message, capsys):
    assert main(["swingup", *argv]) == 2
    assert message in capsys.readouterr().err


def test_names_unknown_to_the_robot_exit_2(tmp_path, caplog):
    assert main(["swingup", "--links", "2", "--payload", "hand=1", "--out", str(tmp_path)]) == 2
    assert "unknown frame 'hand' in model 'arm2'" in caplog.text
    assert main(["swingup", "--links", "2", "--noise-v", "0.1,0.1,0.1", "--out", str(tmp_path)]) == 2
    assert "noise_v has 3 entries; robot 'arm2' has nv = 2" in caplog.text


def test_a_disturbed_swingup_records_its_disturbances(tmp_path):
    code = main(["swingup", "--links", "2", "--N", "5", "--duration", "0.05", "--simulator", "pinocchio",
                 "--noise-q", "0.01", "--delay", "1", "--mass-scale", "1.1", "--push", "0.01,0.01,1,0,0,tip",
                 "--disturbance-seed", "9", "--out", str(tmp_path), "--no-progress"])
    assert code in (0, 1)
    summary = json.loads(next(tmp_path.glob("*.json")).read_text())
    d = summary["disturbances"]
    assert (d["noise_q"], d["delay"], d["mass_scale"], d["seed"]) == (0.01, 1, 1.1, 9)
    assert d["pushes"] == [{"time": 0.01, "duration": 0.01, "force": [1.0, 0.0, 0.0], "frame": "tip"}]
    from idmpc.closedloop.log import Log
    run = Log.load(summary["files"]["log"])
    assert run.meta["disturbances"] == d
    assert "q_measured" in run.extra and "push_force" in run.extra
