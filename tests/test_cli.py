import json
import os

import numpy as np
import pytest

from idmpc import __version__
from idmpc.cli import main
from idmpc.closedloop import Log


def test_version(capsys):
    assert main(["--version"]) == 0
    assert __version__ in capsys.readouterr().out


def test_help_lists_defaults(capsys):
    assert main(["swingup", "--help"]) == 0
    out = capsys.readouterr().out
    assert "(default: 30)" in out and "(default: mujoco)" in out


def _errors(capsys, caplog) -> str:
    """What a command told the user: argparse writes to stderr, the subcommands log (captured by pytest)."""
    return capsys.readouterr().err + caplog.text


@pytest.mark.parametrize("argv, message", [
    (["swingup", "--N", "0"], "argument --N: must be >= 1, got 0"),
    (["swingup", "--kmax", "0"], "argument --kmax: must be >= 1, got 0"),
    (["swingup", "--Tf", "0"], "argument --Tf: must be a positive number, got 0"),
    (["swingup", "--Tf", "-1"], "argument --Tf: must be a positive number, got -1"),
    (["swingup", "--Qa", "-1"], "argument --Qa: must be a number >= 0, got -1"),
    (["swingup", "--Qa", "nan"], "argument --Qa: must be a number >= 0, got nan"),
    (["swingup", "--simulator", "raisim"], "argument --simulator: invalid choice: 'raisim'"),
    (["swingup", "--passive", "7"], "passive joint 7 out of range 1..4"),
    (["swingup", "--passive", "1,2,3,4"], "at least one joint must be actuated"),
    (["nope"], "invalid choice: 'nope'"),
    ([], "usage: idmpc"),
])
def test_bad_usage_exits_2_and_names_the_problem(argv, message, tmp_path, capsys, caplog):
    assert main(argv + (["--out", str(tmp_path)] if argv and argv[0] == "swingup" else [])) == 2
    assert message in _errors(capsys, caplog)


def _under_a_file(tmp_path):
    """A path whose parent is a regular file: no one can create it, root included."""
    (tmp_path / "plain").write_text("x")
    return tmp_path / "plain" / "sub"


@pytest.mark.parametrize("command", ["swingup", "report", "anymal", "bench"])
def test_unwritable_out_exits_2_and_names_it(command, tmp_path, capsys, caplog):
    out = _under_a_file(tmp_path)
    assert main([command, "--out", str(out)]) == 2
    err = _errors(capsys, caplog)
    assert f"argument --out: cannot create the directory '{out}'" in err
    assert f"'{tmp_path / 'plain'}' is a file, not a directory" in err
    assert "Traceback" not in err
    assert main([command, "--out", str(tmp_path / "plain")]) == 2
    assert "exists and is not a directory" in _errors(capsys, caplog)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root can write in a read-only directory")
def test_read_only_out_exits_2_and_names_it(tmp_path, capsys, caplog):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert main(["swingup", "--out", str(ro / "run")]) == 2
        assert f"'{ro}' is not writable" in _errors(capsys, caplog)
    finally:
        ro.chmod(0o700)


def test_unwritable_json_exits_2_and_names_it(tmp_path, capsys, caplog):
    js = _under_a_file(tmp_path) / "s.json"
    assert main(["swingup", "--out", str(tmp_path), "--json", str(js)]) == 2
    assert f"argument --json: cannot create the file '{js}'" in _errors(capsys, caplog)
    assert main(["swingup", "--out", str(tmp_path), "--json", str(tmp_path)]) == 2
    assert "is a directory, expected a file path" in _errors(capsys, caplog)


@pytest.mark.parametrize("argv, message", [
    (["--controller", "ipopt"], "the disturbance estimate needs the inverse-dynamics model"),
    (["--formulation", "fd"], "the disturbance estimate needs the inverse-dynamics model")])
def test_disturbance_estimate_needs_the_id_model(argv, message, tmp_path, caplog):
    assert main(["swingup", "--disturbance-estimate", *argv, "--out", str(tmp_path)]) == 2
    assert message in caplog.text


def test_bad_disturbance_time_constant_exits_2(tmp_path, capsys):
    assert main(["swingup", "--disturbance-time-constant", "0", "--out", str(tmp_path)]) == 2
    assert "--disturbance-time-constant" in capsys.readouterr().err


def test_diverging_run_exits_1_and_keeps_the_log(tmp_path, capsys, monkeypatch):
    """Without the angle weight the swing-up diverges at 0.18 s; the safeguard is held to one Newton-GMRES
    iteration per update (its default of 10 re-converges at length at every update before that)."""
    import functools

    import idmpc.solver
    monkeypatch.setattr(idmpc.solver, "CGMRESSettings",
                        functools.partial(idmpc.solver.CGMRESSettings, reconverge_max_iter=1))
    js = tmp_path / "s.json"
    code = main(["swingup", "--simulator", "pinocchio", "--Qa", "0", "--duration", "2", "--out", str(tmp_path),
                 "--json", str(js), "--no-progress"])
    assert code == 1
    summary = json.loads(js.read_text())
    assert not summary["success"]
    assert "diverged at t = " in summary["failure"] and "(update " in summary["failure"]
    run = Log.load(summary["files"]["log"])
    assert 0 < len(run) == summary["n_updates"] < 2000
    assert np.all(np.isfinite(run.q))
    printed = json.loads(capsys.readouterr().out)
    assert printed["success"] is False


def test_short_swingup_json_keys(tmp_path, capsys):
    js = tmp_path / "sub" / "s.json"
    code = main(["swingup", "--simulator", "pinocchio", "--duration", "0.2", "--out", str(tmp_path / "o"),
                 "--json", str(js), "--no-progress"])
    assert code == 1  # 0.2 s is not enough to swing up: the goal is missed, exit code 1
    s = json.loads(js.read_text())
    for key in ("success", "final_config_error", "final_velocity", "max_abs_passive_torque_applied",
                "max_abs_passive_torque_planned", "n_updates", "settings"):
        assert key in s
    assert set(s["update_time_ms"]) == {"mean", "median", "p99", "max"}
    assert set(s["optimality_error"]) == {"mean", "max", "final"}
    assert s["n_updates"] == 200 and s["max_abs_passive_torque_applied"] == 0.0
    assert s["settings"]["disturbance_estimate"] is False


def test_short_swingup_with_the_disturbance_estimate(tmp_path, capsys):
    js = tmp_path / "s.json"
    code = main(["swingup", "--simulator", "pinocchio", "--controller", "newton", "--duration", "0.05",
                 "--disturbance-estimate", "--disturbance-time-constant", "0.2", "--out", str(tmp_path),
                 "--json", str(js), "--no-progress"])
    assert code == 1  # too short to swing up
    s = json.loads(js.read_text())
    assert s["settings"]["disturbance_estimate"] is True and s["settings"]["disturbance_time_constant"] == 0.2
    assert s["n_updates"] == 50 and s["failure"] is None
