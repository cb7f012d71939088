"""idmpc report: the page of every experiment beside the paper."""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from idmpc.experiments import report
from idmpc.experiments.report import build_report


def _available(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ImportError:
        return False


def _tables(text: str) -> list[str]:
    return re.findall(r"<table>.*?</table>", text, flags=re.S)


# ---------------------------------------------------------------------- fast: every piece faked
class _FakePlant:
    def __init__(self):
        self.rng = np.random.default_rng(0)

    def render(self, width, height, camera=None):
        return self.rng.integers(0, 255, (height, width, 3), dtype=np.uint8)


def _png(path: Path) -> str:
    from PIL import Image
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((20, 30, 3), 128, np.uint8)).save(path)
    return str(path)


#: the swing-up runs the fakes were asked for (the robustness sweep's among them)
SWINGUP_CALLS: list = []


@pytest.fixture
def fakes(monkeypatch):
    """Fake swing-up, bench and ANYmal runs that write small files, so the page logic is tested in seconds.

    The fake swing-up fails with plant masses above x1.1; the robustness section's sweep runs its trials
    in this process (one worker), where the fakes are."""
    from idmpc.experiments import bench, pool, swingup

    SWINGUP_CALLS.clear()

    def run_swingup(settings, out_dir="out", json_path=None, progress=True, plot=True, disturbances=None):
        SWINGUP_CALLS.append((settings.controller, disturbances))
        if settings.controller == "ipopt":
            raise RuntimeError("cyipopt exploded")
        out = Path(out_dir)
        fig = _png(out / f"{settings.formulation}.png")
        if disturbances is not None and disturbances.mass_scale > 1.1:
            return {"success": False, "failure": None, "final_config_error": 0.5, "files": {"figure": fig}}
        return {"success": settings.formulation == "id", "failure": None if settings.formulation == "id" else "diverged",
                "final_config_error": 0.01, "update_time_ms": {"mean": 1.0 if settings.formulation == "id" else 2.0,
                                                               "median": 1.0},
                "files": {"figure": fig, "json": str(out / "x.json")}}

    def run_bench(joints, passive, updates, out, json_path, progress):
        _png(Path(out) / "bench.png")
        cells = [{"n_joints": j, "n_passive": p, "id_ms": 1.0 * j, "fd_ms": 2.0 * j, "id_floor_ms": 0.5,
                  "fd_floor_ms": 1.0, "id_diverged": False, "fd_diverged": p == 2} for j in joints for p in passive
                 if p < j]
        return {"machine": {"cpu": "fake"}, "cells": cells}

    @dataclass
    class AnymalSettings:
        duration: float = 10.0
        kmax: int = 400
        sampling_period: float = 2.5e-3

    def run_anymal(settings, out_dir, json_path=None, progress=True, snapshots=False, on_step=None):
        plant = _FakePlant()
        for k in range(int(round(settings.duration / settings.sampling_period))):
            on_step(k, plant)
        out = Path(out_dir)
        return {"update_time_ms": {"mean": 50.0},
                "files": {"snapshots": _png(out / "snapshots.png"), "base": _png(out / "base.png"),
                          "residuals": _png(out / "residuals.png")}}

    monkeypatch.setattr(swingup, "run_swingup", run_swingup)
    monkeypatch.setattr(bench, "run_bench", run_bench)
    fake = types.ModuleType("idmpc.experiments.anymal")
    fake.AnymalSettings, fake.run_anymal = AnymalSettings, run_anymal
    monkeypatch.setitem(sys.modules, "idmpc.experiments.anymal", fake)
    monkeypatch.setattr(report, "_log_video", lambda *a, **k: None)  # no log to replay in the fakes
    monkeypatch.setattr(report, "_arm_picture", lambda root, section: report._not_available(section, "faked"))
    monkeypatch.setattr(pool, "default_workers", lambda: 1)


def test_page_from_fakes(tmp_path, fakes):
    out = tmp_path / "a" / "report"
    (out / "bench").mkdir(parents=True)
    (out / "bench" / "old.txt").write_text("old")  # a previous output, replaced whole
    (out / "mine.txt").write_text("keep")  # an unrelated file, kept
    index = build_report(out, quick=True, progress=False)
    text = index.read_text()
    assert "QUICK MODE" in text
    tables = _tables(text)
    assert any("Table 1" in t for t in tables) and any("Table 2" in t for t in tables)
    t1 = next(t for t in tables if "Table 1" in t)
    assert "31.8" in t1 and "2.5" in t1  # the paper's numbers beside ours
    assert "ours/paper" in t1
    assert "diverged" in next(t for t in tables if "Table 2" in t)
    assert "0.89" in text and "1.37" in text and "5.05" in text  # 4.1 timing, paper
    assert "not available: RuntimeError: cyipopt exploded" in text  # Ipopt failed: noted, not fatal
    assert "Fig. 1" in text and "faked" in text
    assert text.count("<img") >= 5  # fig2 x2, bench, fig3, fig4, fig5
    assert "<video" in text and "anymal/anymal.mp4" in text
    assert "idmpc report --out" in text and "run_swingup(SwingupSettings(duration=2.0" in text
    assert "AnymalSettings(duration=0.5, kmax=5)" in text
    assert (out / "anymal" / "anymal.mp4").stat().st_size > 0
    assert not (out / "bench" / "old.txt").exists() and (out / "mine.txt").read_text() == "keep"
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]  # no temporary directory left
    md = (out / "index.md").read_text()
    assert "QUICK MODE" in md and "Table 1" in md
    data = json.loads((out / "report.json").read_text())
    assert {s["key"] for s in data["sections"]} >= {"fig2", "table12", "fig3", "fig4", "fig5"}


def test_missing_pieces(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "idmpc.experiments.anymal", None)  # import raises ImportError
    monkeypatch.setitem(sys.modules, "idmpc.experiments.bench", None)
    monkeypatch.setitem(sys.modules, "idmpc.experiments.swingup", None)
    monkeypatch.setattr(report, "_arm_picture", lambda root, section: None)
    text = build_report(tmp_path / "r", quick=False, progress=False).read_text()
    assert text.count("not available") >= 6
    assert "QUICK" not in text
    assert any("Table 1" in t and "31.8" in t for t in _tables(text))  # paper's values even without ours


def test_cli(tmp_path, fakes, capsys):
    parser = argparse.ArgumentParser()
    report.add_parser(parser.add_subparsers())
    args = parser.parse_args(["report", "--out", str(tmp_path / "r"), "--quick", "--no-progress"])
    assert report.run(args) == 0 and (tmp_path / "r" / "index.html").is_file()
    (tmp_path / "f").write_text("x")
    with pytest.raises(SystemExit, match="2"):
        parser.parse_args(["report", "--out", str(tmp_path / "f")])
    assert f"argument --out: '{tmp_path / 'f'}' exists and is not a directory" in capsys.readouterr().err


def _sections(out: Path) -> dict:
    """report.json's sections without wall times and without the note of side-by-side runs."""
    data = json.loads((out / "report.json").read_text())
    return {s["key"]: {**{k: v for k, v in s.items() if k != "seconds"},
                       "notes": [n for n in s["notes"] if "--workers" not in n]} for s in data["sections"]}


def test_workers_put_the_independent_pieces_on_the_pool_and_the_bench_after_them_alone(tmp_path, fakes,
                                                                                          monkeypatch):
    from idmpc.experiments import bench, pool
    events = []
    real_bench = bench.run_bench
    monkeypatch.setattr(bench, "run_bench", lambda *a, **k: events.append("bench") or real_bench(*a, **k))

    def backwards(fn, tasks, finish, workers=None, on_error=None, **kw):
        """The pool's contract, here (the fakes live in this process), finishing last task first."""
        events.append((workers, [t[0] for t in tasks], {t[3] for t in tasks}))
        for i in reversed(range(len(tasks))):
            finish(i, fn(*tasks[i]))

    monkeypatch.setattr(pool, "run_tasks", backwards)
    build_report(tmp_path / "serial", quick=True, progress=True)
    pieces = ["fig1", "swingup_id", "swingup_fd", "swingup_ipopt", "anymal"]
    assert events == [(1, pieces, {True}), "bench"]
    events.clear()
    text = build_report(tmp_path / "pool", quick=True, progress=True, workers=2).read_text()
    (workers, names, progress), after = events
    assert workers == 2 and sorted(names) == sorted(pieces) and names[0] == "anymal" and after == "bench"
    assert progress == {False}  # no progress bars from the workers
    assert "--workers 2" in text and "2 worker processes" in text
    data = json.loads((tmp_path / "pool" / "report.json").read_text())
    noted = [s["key"] for s in data["sections"] if any("measured beside other runs" in n for n in s["notes"])]
    assert noted == ["timing41", "fig4"]
    # the same page whatever order the pieces finished in
    assert _sections(tmp_path / "pool") == _sections(tmp_path / "serial")


def test_a_piece_runs_in_a_worker_process_and_comes_back_whole(tmp_path):
    from idmpc.experiments.pool import run_tasks
    done = {}
    plan = report._PLAN[True]
    run_tasks(report._job, [("fig1", str(tmp_path / "a"), plan, False), ("fig1", str(tmp_path / "b"), plan, False)],
              lambda i, r: done.__setitem__(i, r), workers=2)
    for i, root in enumerate(("a", "b")):
        sections, results, seconds = done[i]
        fig1 = sections["fig1"]
        assert fig1.status == "ok", fig1.reason
        assert [p for p, _ in fig1.figures] == ["fig1/arm4.png"] and (tmp_path / root / "fig1" / "arm4.png").is_file()
        assert results == {} and seconds > 0


def test_the_cli_refuses_zero_workers(capsys):
    from idmpc.cli import main
    assert main(["report", "--workers", "0"]) == 2
    assert "--workers: must be >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(ValueError, match="workers must be an integer >= 1, got 0"):
        build_report("unused", workers=0)


# ---------------------------------------------------------------------- the robustness section
@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    """A finished sweep of real trials (2-link swing-ups of 0.05 s: all fail the criterion), made before the
    fakes of a test replace the swing-up."""
    from idmpc.experiments.sweep import Axis, SweepSpec, run_sweep
    out = tmp_path_factory.mktemp("tiny") / "sweep_tiny"
    spec = SweepSpec(experiment="swingup", controllers=("cgmres", "newton"),
                     settings={"links": 2, "N": 5, "duration": 0.05, "simulator": "pinocchio"},
                     axes=(Axis(("mass_scale",), (0.8, 1.2)), Axis(("noise_q", "noise_v"), ((1e-2, 1e-1),))),
                     seeds=2)
    run_sweep(spec, out, workers=1, progress=False)
    return out


def _robustness(out: Path) -> dict:
    return next(s for s in json.loads((out / "report.json").read_text())["sections"] if s["key"] == "robustness")


def test_the_robustness_section_runs_its_grid_in_the_out_dir_and_resumes_it(tmp_path, fakes):
    out = tmp_path / "report"
    text = build_report(out, quick=True, progress=False).read_text()
    grid = report._ROBUSTNESS_GRID[True]
    trials = [c for c in SWINGUP_CALLS if c[1] is not None]
    assert len(trials) == 4 == len(list((out / "sweeps" / "swingup_quick" / "trials").glob("*.json")))
    assert {c for c, _ in trials} == set(grid["controllers"])
    table = next(t for t in _tables(text) if "success rate per cell" in t)
    assert "95 % Wilson interval" in table and "<td>[0.21, 1.00]</td>" in table  # 1 of 1 seed
    md = (out / "index.md").read_text()
    for c in grid["controllers"]:
        assert f"| {c} | mass_scale | 1.2 | 1 | 0 | 0.00 | [0.00, 0.79] |" in md
        assert f"| {c} | noise_q+noise_v | 0.001, 0.01 | 1 | 1 | 1.00 | [0.21, 1.00] |" in md
        assert f"swingup, {c}: fails (success rate below 1) at mass_scale 1.2 (0/1)" in md
    section = _robustness(out)
    assert section["status"] == "ok" and section["figures"][0][0] == "robustness/swingup_quick.png"
    assert (out / "robustness" / "swingup_quick.png").is_file()
    assert "idmpc sweep --grid sweeps/swingup_quick/sweep.json --out sweeps/swingup_quick" in md
    # run again: the finished trials are not run again, the page shows the same table
    SWINGUP_CALLS.clear()
    again = build_report(out, quick=True, progress=False).read_text()
    assert [c for c in SWINGUP_CALLS if c[1] is not None] == []
    assert next(t for t in _tables(again) if "success rate per cell" in t) == table


def test_finished_sweeps_are_shown_instead_of_the_grid(tmp_path, tiny_sweep, fakes):
    out = tmp_path / "report"
    text = build_report(out, quick=True, progress=False, sweeps=[tiny_sweep]).read_text()
    assert [c for c in SWINGUP_CALLS if c[1] is not None] == [] and not (out / "sweeps").exists()
    table = next(t for t in _tables(text) if "success rate per cell" in t)
    assert f"10 trials; {tiny_sweep}" in table and "<td>newton</td><td>noise_q+noise_v</td>" in table
    section = _robustness(out)
    assert section["figures"][0][0] == "robustness/sweep_tiny.png" and (out / "robustness" / "sweep_tiny.png").is_file()
    assert f"idmpc sweep --grid {tiny_sweep / 'sweep.json'} --out {tiny_sweep}" in " ".join(section["commands"])
    assert "swingup, cgmres: fails (success rate below 1) at nominal (0/1); mass_scale 0.8 (0/1)" in " ".join(
        section["notes"])
    assert f"--sweeps {tiny_sweep}" in text  # the page's command


def test_a_directory_that_is_not_a_finished_sweep_is_refused_with_exit_code_2(tmp_path, tiny_sweep, capsys):
    from idmpc.cli import main
    assert main(["report", "--out", str(tmp_path / "r"), "--sweeps", str(tmp_path / "none")]) == 2
    assert f"argument --sweeps: {tmp_path / 'none'} is not a directory" in capsys.readouterr().err
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / "sweep.json").write_text((tiny_sweep / "sweep.json").read_text())
    assert main(["report", "--out", str(tmp_path / "r"), "--sweeps", str(tiny_sweep), str(unfinished)]) == 2
    assert (f"{unfinished} has no results.json (the sweep has not finished: idmpc sweep --grid "
            f"{unfinished / 'sweep.json'} --out {unfinished} resumes it)") in capsys.readouterr().err
    with pytest.raises(ValueError, match="has no sweep.json"):
        build_report(tmp_path / "r", sweeps=[tmp_path])
    assert not (tmp_path / "r").exists()  # refused before anything ran


# ---------------------------------------------------------------------- the real thing
@pytest.mark.slow
def test_build_report_quick(tmp_path):
    index = build_report(tmp_path / "report", quick=True, progress=False)
    text = index.read_text()
    root = index.parent
    assert "QUICK MODE" in text and (root / "index.md").is_file()
    tables = _tables(text)
    assert any("Table 1" in t for t in tables) and any("Table 2" in t for t in tables)
    imgs = re.findall(r"<img src='([^']+)'", text)
    videos = re.findall(r"<source src='([^']+)'", text)
    for rel in imgs + videos:
        assert (root / rel).is_file(), rel
    if _available("idmpc.experiments.swingup"):
        assert len([i for i in imgs if i.endswith(".png")]) >= 4  # Fig. 1, Fig. 2 (ID, FD, Ipopt), bench
        assert len(videos) + len([i for i in imgs if i.endswith(".gif")]) >= 1
    if _available("idmpc.experiments.bench"):
        t1 = next(t for t in tables if "Table 1" in t)
        assert re.search(r"<td>\d+\.\d\d</td>", t1)  # one of our times
    assert "success rate per cell" in text and "robustness/swingup_quick.png" in imgs  # the quick grid, run
    if _available("idmpc.experiments.anymal"):
        assert "anymal/" in text
    else:
        assert "not available" in text

