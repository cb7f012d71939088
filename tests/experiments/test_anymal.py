"""Experiment 4.3 pieces: ANYmal stands in MuJoCo under C/GMRES (ID) with four contacts; CLI glue."""

import argparse
import json

import numpy as np
import pytest

from idmpc.closedloop.log import Log
from idmpc.experiments import anymal as exp


@pytest.mark.slow
def test_anymal_stands_half_a_second(tmp_path):
    """0.5 s of standing (the twist starts at t1 = 2 s), kmax = 10 for speed."""
    settings = exp.AnymalSettings(duration=0.5, kmax=10)
    s = exp.run_anymal(settings, out_dir=tmp_path, progress=False)
    assert s["failure"] is None
    assert not s["fell"], s["fell_reason"]
    assert s["min_base_height"] > 0.3
    assert s["max_foot_slip"] < 0.01
    assert s["max_base_height_error"] < 0.03
    for key in ("yaw_tracking_rms", "yaw_amplitude_ratio", "update_time_ms", "optimality_error", "plant",
                "settings", "success", "max_contact_error", "timing"):
        assert key in s
    assert {"mean", "median", "p99", "max"} <= set(s["update_time_ms"])
    assert {"total", "stationarity", "baumgarte", "without_baumgarte"} <= set(s["optimality_error"])
    assert s["n_updates"] == 200
    run = Log.load(s["files"]["log"])
    assert len(run) == 200 and "contact_error" in run.extra and "residual_baumgarte" in run.extra
    for k in ("fig4", "fig5", "json"):
        assert (tmp_path / s["files"][k].split("/")[-1]).exists()
    assert json.loads((tmp_path / "anymal_default.json").read_text())["fell"] is False


def test_references_and_yaw():
    s = exp.AnymalSettings()
    assert s.yaw_ref(1.0) == 0.0 and s.yaw_ref(13.0) == 0.0
    assert np.isclose(s.yaw_ref(2.0 + 5.0 / 4), 0.12)
    assert np.isclose(s.yaw_rate_ref(2.0), 0.12 * 2 * np.pi / 5.0)
    th = 0.1
    q = np.zeros((1, 19))
    q[0, 5:7] = [np.sin(th / 2), np.cos(th / 2)]
    assert np.isclose(exp.yaw_of(q)[0], th)
    Qq, Qv, Qa, Qu, Qf = exp.paper_weights()
    assert Qq.shape == (19,) and Qu.shape == (18,) and Qf.shape == (12,)


def test_cli_parser_and_bad_usage(tmp_path, capsys, caplog):
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    exp.add_parser(sub)
    args = parser.parse_args(["anymal", "--out", str(tmp_path)])
    assert (args.duration, args.N, args.kmax, args.weights) == (14.0, 20, 400, "default")
    assert not args.snapshots and not args.no_progress and args.json is None
    with pytest.raises(SystemExit):
        parser.parse_args(["anymal", "--weights", "other"])
    assert "argument --weights: invalid choice: 'other'" in capsys.readouterr().err
    bad = parser.parse_args(["anymal", "--duration", "0.001", "--out", str(tmp_path)])
    assert exp.run(bad) == 2
    assert "bad settings: duration 0.001 is not a multiple of the sampling period" in caplog.text
    with pytest.raises(ValueError, match="weights"):
        exp.AnymalSettings(weights="nope")


@pytest.mark.slow
def test_anymal_stands_and_twists_under_newton(tmp_path):
    """Gauss-Newton/Riccati (one iteration per update) on the same problem: 0.5 s standing, then through
    the start of the twist to t = 2.6 s; the KKT error after each update is recorded outside the timing."""
    settings = exp.AnymalSettings(duration=2.6, controller="newton")
    s = exp.run_anymal(settings, out_dir=tmp_path, progress=False)
    assert s["failure"] is None
    assert not s["fell"], s["fell_reason"]
    assert s["max_foot_slip"] < 0.01
    assert s["max_base_height_error"] < 0.02
    assert s["targets"]["yaw_amplitude_ratio"] == [0.9, 1.1]
    # measured: KKT error median ~4e-3 before an update (new x̂, shifted horizon), ~1e-6 after it
    assert s["kkt_after_update"]["median"] < 1e-2 * s["optimality_error"]["total"]["mean"]
    assert {"total", "stationarity", "dynamics", "passive_torque", "contact"} <= set(s["optimality_error"])
    assert s["timing"]["floor"].startswith("N x (1 t(stage) + mean trials")
    tm = s["timing"]
    assert 0 < tm["stage_line_search_us"] < tm["stage_pinocchio_us"]  # fk + rnea against fk + RNEA derivatives
    # one linearisation per update, and each line-search trial point's Pinocchio calls
    assert 0 < tm["line_search_trials_mean"] <= tm["line_search_trials_max"]  # 0 where a step needs none
    assert tm["pinocchio_per_update_ms"] == pytest.approx(settings.N * (
        tm["stage_pinocchio_us"] + tm["line_search_trials_mean"] * tm["stage_line_search_us"]) * 1e-3)
    # the floor: sampled every FLOOR_EVERY updates during the run (1040 updates: 4 samples)
    assert tm["stage_pinocchio_samples"] == (len(range(exp.FLOOR_EVERY, 1040, exp.FLOOR_EVERY)))
    assert tm["stage_pinocchio_after_run_us"] > 0
    run = Log.load(s["files"]["log"])
    assert "kkt_after_update" in run.extra and len(run) == 1040
    assert s["files"]["json"].endswith("anymal_default_newton.json")


def test_newton_settings_are_checked():
    with pytest.raises(ValueError, match="controller"):
        exp.AnymalSettings(controller="ddp")
    with pytest.raises(ValueError, match="newton_iterations"):
        exp.AnymalSettings(newton_iterations=0)


def test_floor_sampler_takes_a_measure_and_its_median():
    """FloorSampler with ``measure``: a sample every ``every`` steps is what the measure returns (s per
    stage), the floor their median; without samples it takes one."""
    from idmpc.experiments.floors import FloorSampler
    values = iter([3.0, 1.0, 2.0, 9.0])
    f = FloorSampler(None, every=2, measure=lambda: next(values))
    for k in range(6):
        f(k)
    assert f.samples == [3.0, 1.0, 2.0]
    assert f.seconds == 2.0
    g = FloorSampler(None, measure=lambda: 5.0)
    assert g.seconds == 5.0 and g.samples == [5.0]
