"""The scaling benchmark on a tiny grid: JSON shape, output files, CLI glue."""

import argparse
import json

import pytest

from idmpc.experiments import bench
from idmpc.experiments.floors import id_stage_calls

CELL_KEYS = {"n_joints", "n_passive", "id_ms", "fd_ms", "id_floor_ms", "fd_floor_ms", "id_diverged",
             "fd_diverged", "id_median_ms", "fd_median_ms", "reason"}


def test_run_bench_tiny_grid(tmp_path):
    json_path = tmp_path / "sub" / "b.json"
    res = bench.run_bench([4], [0, 2, 4], 3, tmp_path / "out", json_path, progress=False)
    assert set(res) >= {"machine", "settings", "updates", "cells"}
    assert res["updates"] == 3
    assert {"platform", "cpu", "cores", "python", "pinocchio", "numpy"} <= set(res["machine"])
    assert res["settings"]["N"] == 50 and res["settings"]["kmax"] == 10
    cells = res["cells"]
    assert [(c["n_joints"], c["n_passive"]) for c in cells] == [(4, 0), (4, 2)]  # n_P >= n_J skipped
    for c in cells:
        assert CELL_KEYS <= set(c)
        assert not c["id_diverged"] and not c["fd_diverged"], c["reason"]
        for k in ("id_ms", "fd_ms", "id_floor_ms", "fd_floor_ms", "id_median_ms", "fd_median_ms",
                  "id_cpu_median_ms", "fd_cpu_median_ms"):
            assert c[k] > 0
        assert c["id_updates"] == c["fd_updates"] == 3
        assert c["paper_id_ms"] == 2.5
        assert c["floor_samples"] == res["settings"]["floor_repetitions"]
        assert c["id_floor_ms"] == pytest.approx(13 * 50 * c["rnea_stage_us"] * 1e-3)
        assert c["id_floor_single_ms"] == pytest.approx(13 * 50 * c["rnea_derivatives_us"] * 1e-3)
        assert c["id_stages_per_call"] >= 1 and c["id_backend"]
        if c["id_stages_per_call"] == 1:
            assert c["rnea_stage_us"] == c["rnea_derivatives_us"]
        assert c["fd_floor_ms"] == pytest.approx(13 * 50 * c["aba_derivatives_us"] * 1e-3)
    on_disk = json.loads(json_path.read_text())
    assert on_disk["cells"] == json.loads(json.dumps(cells))
    md = (tmp_path / "out" / "bench.md").read_text()
    assert "Table 1" in md and "Table 2" in md and "(3.8)" in md
    assert "Per-call time" in md and "median update" in md and "CPU time" in md
    assert (tmp_path / "out" / "bench.png").stat().st_size > 1000


def _parse(argv):
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="command")
    bench.add_parser(sub)
    return p.parse_args(argv)


def test_cli_glue(tmp_path, capsys, caplog):
    args = _parse(["bench", "--joints", "4", "--passive", "2", "--updates", "2", "--out", str(tmp_path),
                   "--no-progress"])
    assert args.joints == [4] and args.passive == [2] and args.func is bench.run
    assert bench.run(args) == 0
    assert (tmp_path / "bench.json").exists()
    defaults = _parse(["bench"])
    assert defaults.joints == [4, 8, 16, 24, 32] and defaults.passive == [0, 2, 4, 6, 8]
    assert defaults.out == "out/bench" and defaults.json is None
    # bad usage: no cell with n_P < n_J, or a bad update count
    assert bench.run(_parse(["bench", "--joints", "2", "--passive", "4", "--out", str(tmp_path), "--no-progress"])) == 2
    assert "bench: no cell with n_P < n_J in the grid" in caplog.text
    with pytest.raises(SystemExit, match="2"):
        _parse(["bench", "--updates", "0", "--out", str(tmp_path), "--no-progress"])
    assert "argument --updates: must be >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="2"):
        _parse(["bench", "--joints", "a,b"])
    assert "argument --joints: expected comma-separated integers, got 'a,b'" in capsys.readouterr().err


def test_call_sampler_interleaves_and_counts():
    from idmpc.robot import planar_arm

    m = planar_arm(3).model
    s = bench.CallSampler(m)
    assert s.rnea == [] and s.aba == []
    s.sample(3)
    s.sample(2)
    assert len(s.rnea) == len(s.aba) == 5
    res = s.result()
    assert res["samples"] == 5 and res["rnea_derivatives_s"] > 0 and res["aba_derivatives_s"] > 0
    once = bench.measure_call_times(m, 7)
    assert once["samples"] == 7 and once["aba_derivatives_s"] > 0
    assert once["rnea_stage_s"] == once["rnea_derivatives_s"] and once["rnea_chunk"] == 1
    c = bench.CallSampler(m, rnea_chunk=4)
    c.sample(3)
    assert len(c.rnea_chunked) == 3
    res = c.result()
    assert res["rnea_chunk"] == 4 and 0 < res["rnea_stage_s"] != res["rnea_derivatives_s"]


def test_id_stage_calls():
    import numpy as np

    from idmpc.formulation import InverseDynamicsFormulation
    from idmpc.problem import Horizon, quadratic_problem
    from idmpc.robot import planar_arm

    r = planar_arm(4)
    f = InverseDynamicsFormulation(quadratic_problem(r, np.zeros(4), 1.0, 0.1, 0.1, 0.01, Horizon(N=50)))
    backend, K = id_stage_calls(f)
    assert K == f.dyn.chunk == 10 and backend == "chunked"
    from idmpc.formulation._stack_id import FusedIDResidual

    f.__dict__["_fused_id"] = FusedIDResidual(f, chunk=5)  # what the fused path sets up on first use
    assert id_stage_calls(f) == ("fused (K = 5)", 5)


def test_newton_column(tmp_path):
    """--controller newton: the Gauss-Newton real-time iteration timed beside ID and FD, with its floor."""
    import argparse
    parser = argparse.ArgumentParser()
    bench.add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["bench", "--controller", "newton", "--joints", "4", "--passive", "0,2",
                              "--updates", "5", "--out", str(tmp_path), "--no-progress"])
    assert bench.run(args) == 0
    res = json.loads((tmp_path / "bench.json").read_text())
    assert res["newton"] is True
    for c in res["cells"]:
        assert not c["newton_diverged"] and c["newton_updates"] == 5
        assert c["newton_ms"] > 0 and c["newton_floor_ms"] > 0
        # one linearisation per update: N x the stage call, not (kmax + 3) N
        assert c["newton_floor_ms"] < c["id_floor_ms"] / 5
    md = (tmp_path / "bench.md").read_text()
    assert "Gauss-Newton, mean ms per update" in md
