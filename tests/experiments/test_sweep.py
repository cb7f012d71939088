"""idmpc sweep: the grid, resuming, the process pool and a Dask cluster agree."""

import json

import pytest

from idmpc.cli import main
from idmpc.experiments import sweep
from idmpc.experiments.sweep import Axis, SweepSpec, run_sweep, wilson_interval

TINY = {"links": 2, "N": 5, "duration": 0.05, "simulator": "pinocchio"}


def _spec(**kw):
    d = dict(experiment="swingup", controllers=("cgmres",), settings=TINY,
             axes=(Axis(("mass_scale",), (0.8, 1.2)), Axis(("noise_q", "noise_v"), ((1e-2, 1e-1),))), seeds=2)
    d.update(kw)
    return SweepSpec(**d)


def _table(results):
    return [(c["controller"], c["axis"], c["level"], c["trials"], c["successes"], c["ci95"])
            for c in results["cells"]]


def _final_errors(out):
    return {p.stem: json.loads(p.read_text())["summary"]["final_config_error"]
            for p in sorted((out / "trials").glob("*.json"))}


def test_wilson_interval_known_values():
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    assert wilson_interval(20, 20)[1] == 1.0


def test_the_grid_counts_seeds_only_where_there_is_noise():
    trials = _spec().trials()
    names = [t["name"] for t in trials]
    assert len(names) == len(set(names)) == 1 + 2 + 2  # nominal, two masses, one noisy level x 2 seeds
    assert all("/" not in n and " " not in n for n in names)
    assert sum(t["axis"] == "noise_q+noise_v" for t in trials) == 2


@pytest.mark.parametrize("kw, message", [
    ({"controllers": ("lqr",)}, "controllers of swingup are"),
    ({"settings": {"link": 2}}, "unknown swingup setting 'link'"),
    ({"axes": (Axis(("mass_scale",), (-1.0,)),)}, "mass_scale must be a finite number > 0"),
    ({"axes": (Axis(("noise",), (0.1,)),)}, "unknown disturbance 'noise'"),
    ({"fixed": {"push_time": 1.0}}, "push_time without push_force"),
])
def test_a_bad_grid_names_the_problem(kw, message):
    with pytest.raises(ValueError, match=message):
        _spec(**kw)


def test_an_axis_level_needs_a_value_per_key():
    with pytest.raises(ValueError, match="has 1 values for 2 keys"):
        Axis(("noise_q", "noise_v"), ((0.1,),))


def test_the_cli_rejects_a_bad_grid_with_exit_code_2(tmp_path, capsys, caplog):
    assert main(["sweep", "--vary", "noise=0.1", "--out", str(tmp_path)]) == 2
    assert "unknown disturbance 'noise'" in caplog.text
    assert main(["sweep", "--vary", "mass_scale", "--out", str(tmp_path)]) == 2
    assert "expected KEY=V1,V2" in capsys.readouterr().err


def test_a_killed_sweep_resumes_and_gives_the_same_table(tmp_path, monkeypatch):
    spec = _spec()
    whole = run_sweep(spec, tmp_path / "whole", workers=1, progress=False)
    assert whole["trials"] == 5

    real, calls = sweep.run_trial, []

    def dies_after_two(trial, out):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(trial["name"])
        return real(trial, out)

    monkeypatch.setattr(sweep, "run_trial", dies_after_two)
    with pytest.raises(KeyboardInterrupt):
        run_sweep(spec, tmp_path / "killed", workers=1, progress=False)
    assert len(list((tmp_path / "killed" / "trials").glob("*.json"))) == 2

    calls.clear()
    monkeypatch.setattr(sweep, "run_trial", lambda t, o: calls.append(t["name"]) or real(t, o))
    resumed = run_sweep(spec, tmp_path / "killed", workers=1, progress=False)
    assert len(calls) == 3  # only the unfinished trials ran
    assert _table(resumed) == _table(whole)
    assert _final_errors(tmp_path / "killed") == _final_errors(tmp_path / "whole")
    assert (tmp_path / "killed" / "results.md").read_text() == (tmp_path / "whole" / "results.md").read_text()
    assert (tmp_path / "killed" / "sweep.png").is_file()


def test_the_table_says_the_settings_and_the_disturbances_of_every_cell(tmp_path):
    spec = _spec(axes=(Axis(("noise_q",), (1e-3,)),), fixed={"noise_v": 1e-2}, nominal=False, seeds=1)
    run_sweep(spec, tmp_path, workers=1, progress=False)
    text = (tmp_path / "results.md").read_text()
    assert ("Settings: N=5, duration=0.05, links=2, simulator=pinocchio. In every cell: noise_v=0.01. "
            "Noisy cells: 1 seed(s).") in text
    assert "| cgmres | noise_q | 0.001 | 1 |" in text


def test_an_out_dir_of_other_settings_is_refused(tmp_path):
    run_sweep(_spec(axes=(), seeds=1), tmp_path, workers=1, progress=False)
    with pytest.raises(ValueError, match="use another --out"):
        run_sweep(_spec(settings={**TINY, "N": 6}), tmp_path, workers=1, progress=False)


@pytest.mark.slow
def test_the_process_pool_and_a_dask_cluster_give_the_serial_results(tmp_path):
    distributed = pytest.importorskip("distributed")
    spec = _spec()
    serial = run_sweep(spec, tmp_path / "serial", workers=1, progress=False)
    pool = run_sweep(spec, tmp_path / "pool", workers=2, progress=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        dask = run_sweep(spec, tmp_path / "dask", scheduler=client, progress=False)
    assert _table(pool) == _table(serial) == _table(dask)
    assert _final_errors(tmp_path / "pool") == _final_errors(tmp_path / "serial") == _final_errors(tmp_path / "dask")
