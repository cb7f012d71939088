"""``idmpc report``: every experiment of the paper, rerun, on one page beside the paper's results.

:func:`build_report` runs

* experiment 4.1, the swing-up of the 4-link arm with a passive tip: C/GMRES on
  the inverse-dynamics formulation (ID), C/GMRES on the forward-dynamics one
  (FD) and the Ipopt baseline, each through
  :func:`~idmpc.experiments.swingup.run_swingup` (MuJoCo plant), giving
  Fig. 2, its videos and the timing comparison of Section 4.1;
* the scaling benchmark of Section 4.2, :func:`~idmpc.experiments.bench.run_bench`,
  giving Tables 1 and 2 and a plot of time against n_J;
* experiment 4.3, ANYmal's twisting motion,
  :func:`~idmpc.experiments.anymal.run_anymal`, giving Figs. 3 to 5 and a video,
* a robustness section (not in the paper): the success rates of closed-loop trials
  under disturbances, with their 95 % Wilson intervals, as tables and plots of
  :mod:`idmpc.experiments.sweep`. By default the report runs its own small grid
  (:data:`_ROBUSTNESS_GRID`: the swing-up under both solvers, plant masses,
  measurement noise and delays, a few seeds) through
  :func:`~idmpc.experiments.sweep.run_sweep` on the process pool, one worker per
  core, into ``DIR/sweeps/`` (not replaced, resumed: a report run again skips the
  trials already there); ``sweeps=[...]`` (``--sweeps DIR [DIR ...]``) shows
  finished sweep directories instead, so that sweeps of many seeds run once with
  ``idmpc sweep`` appear without rerunning them,

and writes ``DIR/index.html`` and ``DIR/index.md`` with every figure and table
of the paper beside ours, the machine, the date and the command behind each
item. A piece whose module is missing or whose run fails gets a "not
available: <reason>" entry; the page is still written.

``quick=True`` makes the same page from short runs (swing-ups of 2 s, C/GMRES (FD) for 1 s: it
diverges at 1.3 s, as the paper reports, each update near there re-converging at length; Ipopt for 0.15 s, a
2 x 2 benchmark grid with few updates, 0.5 s of ANYmal with a small kmax, a robustness
grid of 4 swing-ups of 6 s), marked as such at the top of the page; it takes a few
minutes on a 2-core machine.

``workers`` > 1 (``idmpc report --workers N``) runs the pieces that do not
depend on each other (Fig. 1, each of the three swing-ups, ANYmal) N at a time
on the process pool of ``idmpc sweep`` (:mod:`idmpc.experiments.pool`), then
the scaling benchmark alone: its times are compared with floors sampled in the
same process, and a run on the other core would change both (on a 2-core
machine, also the memory bandwidth and clock both share). The swing-ups' and
ANYmal's times per update are then measured side by side, which the page says;
the default, one worker, measures every run alone.

Nothing existing is half-overwritten: everything is built in a temporary
directory beside ``DIR``; then each top-level entry is moved into ``DIR``
(an entry it replaces is renamed aside first and deleted after), the index
files last.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import html
import logging
import os
import re
import shlex
import shutil
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

from ..argtypes import output_dir as _output_dir
from ..argtypes import positive_int
from .bench import PAPER_FD, PAPER_ID, PAPER_NP  # the paper's Tables 1 and 2, kept once

log = logging.getLogger(__name__)

__all__ = ["build_report", "add_parser", "run", "PAPER_ID", "PAPER_FD", "PAPER_SWINGUP_MS", "PAPER_ANYMAL_MS"]

#: Section 4.1: mean ms per update (C++, Core i5 2.0 GHz)
PAPER_SWINGUP_MS = {"id": 0.89, "fd": 1.37, "ipopt": 5.05}
#: Section 4.3: mean ms per update (C++, Core i7 1.8 GHz)
PAPER_ANYMAL_MS = 83.0

#: run lengths, full (False) and quick (True); None keeps the experiment's own default
_PLAN = {
    False: {"swingup_duration": 10.0, "fd_duration": 10.0, "ipopt_duration": 10.0,
            "bench_joints": (4, 8, 16, 24, 32), "bench_passive": (0, 2, 4, 6, 8), "bench_updates": 200,
            "anymal_duration": None, "anymal_kmax": None, "video_fps": 30, "anymal_video_fps": 20},
    True: {"swingup_duration": 2.0, "fd_duration": 1.0, "ipopt_duration": 0.15,
           "bench_joints": (4, 8), "bench_passive": (0, 2), "bench_updates": 20,
           "anymal_duration": 0.5, "anymal_kmax": 5, "video_fps": 10, "anymal_video_fps": 10},
}


#: the robustness section's own grid (no ``sweeps`` given), full (False) and quick (True), in the keys of
#: :class:`~idmpc.experiments.sweep.SweepSpec`: the swing-up of Section 4.1 (MuJoCo plant, the paper's
#: settings) under C/GMRES and Newton, with plant masses x0.8 to x1.2, measurement noise sigma_q in
#: {1e-3, 1e-2} rad x sigma_v in {1e-2, 1e-1} rad/s and delays of 1, 2 and 5 sampling periods (ms), 3 seeds
#: per noisy cell (40 trials of 10 s). Quick: 6 s runs (the arm settles by 5-6 s), one mass and one noise
#: level, one seed, no nominal cell (4 trials), to keep ``--quick`` within a few minutes.
_ROBUSTNESS_GRID = {
    False: {"experiment": "swingup", "controllers": ["cgmres", "newton"], "settings": {}, "seeds": 3,
            "axes": [{"keys": ["mass_scale"], "values": [0.8, 0.9, 1.1, 1.2]},
                     {"keys": ["noise_q", "noise_v"],
                      "values": [[1e-3, 1e-2], [1e-2, 1e-2], [1e-3, 1e-1], [1e-2, 1e-1]]},
                     {"keys": ["delay"], "values": [1, 2, 5]}]},
    True: {"experiment": "swingup", "controllers": ["cgmres", "newton"], "settings": {"duration": 6.0}, "seeds": 1,
           "nominal": False, "axes": [{"keys": ["mass_scale"], "values": [1.2]},
                    {"keys": ["noise_q", "noise_v"], "values": [[1e-3, 1e-2]]}]},
}


# ---------------------------------------------------------------------- page model
@dataclasses.dataclass
class _Table:
    caption: str
    header: list  # list of header rows; each a list of (text, colspan)
    rows: list  # list of list of str
    note: str = ""

    def html(self) -> str:
        out = [f"<table><caption>{html.escape(self.caption)}</caption><thead>"]
        for hrow in self.header:
            out.append("<tr>" + "".join(f"<th colspan='{span}'>{html.escape(text)}</th>" if span > 1
                                        else f"<th>{html.escape(text)}</th>" for text, span in hrow) + "</tr>")
        out.append("</thead><tbody>")
        for row in self.rows:
            out.append("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>")
        out.append("</tbody></table>")
        if self.note:
            out.append(f"<p class='note'>{html.escape(self.note)}</p>")
        return "\n".join(out)

    def markdown(self) -> str:
        flat = []
        for text, span in self.header[-1]:
            flat.extend([text] * span)
        if len(self.header) > 1:  # prefix the upper header row's labels
            upper = []
            for text, span in self.header[0]:
                upper.extend([text] * span)
            flat = [f"{u} {f}".strip() if u != f else f for u, f in zip(upper, flat)]
        lines = [f"**{self.caption}**", "", "| " + " | ".join(flat) + " |", "|" + "---|" * len(flat)]
        lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in self.rows]
        if self.note:
            lines += ["", self.note]
        return "\n".join(lines) + "\n"


@dataclasses.dataclass
class _Section:
    key: str
    title: str
    paper: str = ""  # what the paper shows (HTML-safe text)
    status: str = "ok"  # "ok", "not available", "failed"
    reason: str = ""
    notes: list = dataclasses.field(default_factory=list)
    figures: list = dataclasses.field(default_factory=list)  # (relative path, caption)
    videos: list = dataclasses.field(default_factory=list)  # (relative path, caption)
    links: list = dataclasses.field(default_factory=list)  # (relative path, caption)
    tables: list = dataclasses.field(default_factory=list)
    commands: list = dataclasses.field(default_factory=list)  # exact calls / commands
    seconds: float = 0.0


def _fmt(x, digits: int = 2) -> str:
    if x is None:
        return "-"
    try:
        x = float(x)
    except (TypeError, ValueError):
        return str(x)
    return "-" if not np.isfinite(x) else f"{x:.{digits}f}"


def _ratio(a, b, digits: int = 2) -> str:
    if a is None or b is None or not b:
        return "-"
    return f"{a / b:.{digits}f}"


def _not_available(section: _Section, reason: str) -> None:
    section.status = "not available"
    section.reason = reason
    log.warning("report: %s not available: %s", section.title, reason)


def _failed(section: _Section, exc: BaseException) -> None:
    section.status = "failed"
    section.reason = f"{type(exc).__name__}: {exc}"
    log.error("report: %s failed: %s\n%s", section.title, section.reason,
              "".join(traceback.format_exception(type(exc), exc, exc.__traceback__)))


# ---------------------------------------------------------------------- pieces
def _settings_call(cls, settings) -> str:
    """The exact constructor call of a settings dataclass, non-default fields only."""
    default = cls()
    args = [f"{f.name}={getattr(settings, f.name)!r}" for f in dataclasses.fields(cls)
            if getattr(settings, f.name) != getattr(default, f.name)]
    return f"{cls.__name__}({', '.join(args)})"


def _swingup_cli(settings, out: str) -> str:
    parts = ["idmpc", "swingup", "--simulator", settings.simulator, "--formulation", settings.formulation,
             "--controller", settings.controller, "--duration", f"{settings.duration:g}", "--out", out]
    return " ".join(shlex.quote(p) for p in parts)


def _rel(path, root: Path) -> str:
    return Path(path).resolve().relative_to(root.resolve()).as_posix()


#: the swing-up runs of Section 4.1: key, label, the settings that differ from the ID run's
_SWINGUP_RUNS = (("id", "C/GMRES (ID)", {}), ("fd", "C/GMRES (FD)", {"formulation": "fd"}),
                 ("ipopt", "Ipopt (FD)", {"controller": "ipopt"}))


def _swingup_run(root: Path, plan: dict, progress: bool, key: str, fig2: _Section, results: dict) -> None:
    """One swing-up run of Section 4.1 (``key`` of :data:`_SWINGUP_RUNS`): its Fig. 2 entries, video and result."""
    from .swingup import SwingupSettings, run_swingup
    label, kw = next((label, kw) for k, label, kw in _SWINGUP_RUNS if k == key)
    duration = plan.get(f"{key}_duration", plan["swingup_duration"])
    sub = f"swingup_{key}"
    try:
        settings = SwingupSettings(duration=duration, **kw)
    except Exception as e:
        results[key] = {"available": False, "reason": f"{type(e).__name__}: {e}"}
        fig2.notes.append(f"{label}: not available: {type(e).__name__}: {e}")
        return
    # the call shown leaves out progress: the bars change nothing computed, and a worker runs without them
    call = f"run_swingup({_settings_call(SwingupSettings, settings)}, out_dir={sub!r})"
    start = time.perf_counter()
    try:
        summary = run_swingup(settings, out_dir=root / sub, progress=progress)
    except Exception as e:
        _note_failure(fig2, label, e)
        results[key] = {"available": False, "reason": f"{type(e).__name__}: {e}"}
        return
    elapsed = time.perf_counter() - start
    results[key] = {"available": True, "summary": summary, "seconds": elapsed, "label": label}
    fig2.commands.append(f"{label}: {call}  (CLI: {_swingup_cli(settings, sub)})")
    files = summary.get("files", {})
    verdict = ("swung up" if summary.get("success") else
               f"did not swing up{': ' + summary['failure'] if summary.get('failure') else ''}")
    if files.get("figure"):
        fig2.figures.append((_rel(files["figure"], root),
                             f"{label}, {settings.simulator}, {duration:g} s: {verdict}; final |q - q_ref| max "
                             f"{_fmt(summary.get('final_config_error'), 3)} rad"))
    if files.get("log"):
        _log_video(root, Path(files["log"]), root / sub / f"{sub}.mp4", plan["video_fps"], fig2,
                   f"{label} swing-up ({duration:g} s, MuJoCo, replayed from the log)")
        if key == "id":
            _log_html(root, Path(files["log"]), root / sub / f"{sub}_3d.html", fig2,
                      f"{label}: interactive 3-D view of the run (one self-contained HTML file)")


def _swingup_importable(sections: dict) -> bool:
    """Whether the swing-up experiment imports; if not, Fig. 2 and the 4.1 timing are marked not available."""
    try:
        from .swingup import SwingupSettings, run_swingup  # noqa: F401
    except Exception as e:  # ImportError or anything the import raised
        for k in ("fig2", "timing41"):
            _not_available(sections[k], f"idmpc.experiments.swingup cannot be imported ({type(e).__name__}: {e})")
        return False
    return True


def _note_failure(section: _Section, label: str, e: BaseException) -> None:
    section.notes.append(f"{label}: not available: {type(e).__name__}: {e}")
    log.error("report: %s failed: %s: %s", label, type(e).__name__, e)
    log.debug("%s", "".join(traceback.format_exception(type(e), e, e.__traceback__)))


def _log_video(root: Path, log_path: Path, video: Path, fps: float, section: _Section, caption: str) -> None:
    try:
        from ..closedloop.video import render_log_video
        start = time.perf_counter()
        out = render_log_video(log_path, path=video, fps=fps)
        section.videos.append((_rel(out, root), caption))
        log.info("report: video %s in %.1f s", out, time.perf_counter() - start)
    except Exception as e:
        section.notes.append(f"video ({caption}): not available: {type(e).__name__}: {e}")
        log.warning("report: video %s failed: %s", video, e)


def _log_html(root: Path, log_path: Path, out: Path, section: _Section, caption: str) -> None:
    try:
        from ..view import log_to_html
        path = log_to_html(log_path, out)
        section.links.append((_rel(path, root), caption))
    except Exception as e:
        section.notes.append(f"3-D view: not available: {type(e).__name__}: {e}")
        log.warning("report: 3-D view %s failed: %s", out, e)


def _timing_table(section: _Section, results: dict) -> None:
    rows = []
    ours = {}
    for key, label in (("id", "C/GMRES (ID)"), ("fd", "C/GMRES (FD)"), ("ipopt", "Ipopt (FD, L-BFGS, MUMPS)")):
        r = results.get(key)
        if r is None or not r.get("available"):
            reason = (r or {}).get("reason", "not run")
            rows.append([label, "not available: " + reason, "-", "-", _fmt(PAPER_SWINGUP_MS[key]), "-",
                         _ratio(PAPER_SWINGUP_MS[key], PAPER_SWINGUP_MS["id"])])
            continue
        s = r["summary"]
        t = s.get("update_time_ms", {}) or {}
        ours[key] = t.get("mean")
        status = "ok" if not s.get("failure") else "diverged: " + str(s["failure"])
        rows.append([label, status, _fmt(t.get("mean"), 3), _fmt(t.get("median"), 3),
                     _fmt(PAPER_SWINGUP_MS[key]), None, _ratio(PAPER_SWINGUP_MS[key], PAPER_SWINGUP_MS["id"])])
    for row, key in zip(rows, ("id", "fd", "ipopt")):
        if row[5] is None:
            row[5] = _ratio(ours.get(key), ours.get("id"))
    if not any(r.get("available") for r in results.values()):
        _not_available(section, "no swing-up run was available")
        return
    section.tables.append(_Table(
        "Section 4.1: computation time per update, ours (this machine, Python) beside the paper (C++)",
        [[("method", 1), ("run", 1), ("ours mean [ms]", 1), ("ours median [ms]", 1), ("paper mean [ms]", 1),
          ("ours / ours ID", 1), ("paper / paper ID", 1)]], rows,
        note="Compare the ratios to ID, measured in the same report run on the same machine; absolute times are "
             "C++ on a 2020 laptop in the paper. A run that diverged is timed over the updates before divergence."))


def _bench(root: Path, plan: dict, progress: bool, section: _Section, fig: _Section, results: dict) -> None:
    try:
        from .bench import run_bench
    except Exception as e:
        _not_available(section, f"idmpc.experiments.bench cannot be imported ({type(e).__name__}: {e})")
        _not_available(fig, section.reason)
        section.tables += _bench_tables(None)
        return
    joints, passive, updates = plan["bench_joints"], plan["bench_passive"], plan["bench_updates"]
    call = (f"run_bench(joints={tuple(joints)!r}, passive={tuple(passive)!r}, updates={updates}, out='bench', "
            "json_path='bench/bench.json')")
    cli = (f"idmpc bench --joints {','.join(map(str, joints))} --passive {','.join(map(str, passive))} "
           f"--updates {updates} --out bench")
    try:
        result = run_bench(joints, passive, updates, root / "bench", root / "bench" / "bench.json", progress)
    except Exception as e:
        _failed(section, e)
        _not_available(fig, section.reason)
        section.tables += _bench_tables(None)
        return
    results["bench"] = result
    section.commands.append(f"{call}  (CLI: {cli})")
    section.tables += _bench_tables(result)
    m = result.get("machine")
    if isinstance(m, dict):
        section.notes.append("benchmark machine: " + ", ".join(f"{k} {v}" for k, v in m.items()))
    png = root / "bench" / "bench.png"
    if png.is_file():
        fig.figures.append((_rel(png, root), "time per update against n_J (log-log), ours, our floors and the paper's"))
        fig.commands.append(section.commands[-1])
    else:
        _not_available(fig, "run_bench wrote no bench/bench.png")


def _bench_tables(result: dict | None) -> list:
    cells = {}
    if result is not None:
        cells = {(int(c["n_joints"]), int(c["n_passive"])): c for c in result.get("cells", [])}
    joints = sorted(set(PAPER_ID) | {j for j, _ in cells})
    passive = sorted(set(PAPER_NP) | {p for _, p in cells})
    header = [[("n_J \\ n_P", 1)] + [(str(p), 3) for p in passive],
              [("", 1)] + [(h, 1) for _ in passive for h in ("ours", "paper", "ours/paper")]]

    def paper(table, j, p):
        row = table.get(j)
        return row[PAPER_NP.index(p)] if row is not None and p in PAPER_NP else None

    def ours(c, key):
        if c is None:
            return None
        if c.get(f"{key}_diverged"):
            return "diverged"
        return c.get(f"{key}_ms")

    tables = []
    for key, name, table in (("id", "Table 1: C/GMRES (ID)", PAPER_ID), ("fd", "Table 2: C/GMRES (FD)", PAPER_FD)):
        rows = []
        for j in joints:
            row = [str(j)]
            for p in passive:
                o = ours(cells.get((j, p)), key)
                pv = paper(table, j, p)
                row += [o if isinstance(o, str) else _fmt(o), _fmt(pv, 1),
                        _ratio(o, pv) if not isinstance(o, str) else "-"]
            rows.append(row)
        tables.append(_Table(f"{name}, ms per update, N = 50, kmax = 10: ours beside the paper's", header, rows,
                             note="'-': not run (ours) or not reported (paper: n_P >= n_J or diverged at start)."
                             + ("" if result is not None else " Ours: not available.")))
    # ratio ID / FD
    rows = []
    for j in joints:
        row = [str(j)]
        for p in passive:
            c = cells.get((j, p))
            o_id, o_fd = ours(c, "id"), ours(c, "fd")
            ok = not isinstance(o_id, str) and not isinstance(o_fd, str)
            row += [_ratio(o_id, o_fd) if ok else "-", _ratio(paper(PAPER_ID, j, p), paper(PAPER_FD, j, p)), ""]
        rows.append([x for i, x in enumerate(row) if i == 0 or (i - 1) % 3 != 2])
    header2 = [[("n_J \\ n_P", 1)] + [(str(p), 2) for p in passive],
               [("", 1)] + [(h, 1) for _ in passive for h in ("ours", "paper")]]
    tables.append(_Table("Ratio ID / FD of the times per update (Table 1 / Table 2), ours beside the paper's",
                         header2, rows, note="The paper reports ID taking about half the time of FD."))
    return tables


def _make_settings(cls, wanted: dict, notes: list):
    """An instance of the settings dataclass ``cls`` with the ``wanted`` fields that it has (aliases allowed)."""
    names = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set()
    kwargs = {}
    for key, (aliases, value) in wanted.items():
        if value is None:
            continue
        name = next((a for a in aliases if a in names), None)
        if name is None:
            notes.append(f"{cls.__name__} has no field {' / '.join(aliases)}: left at its default")
        else:
            kwargs[name] = value
    return cls(**kwargs)


def _anymal(root: Path, plan: dict, progress: bool, sections: dict, results: dict) -> None:
    keys = ("fig3", "fig4", "fig5", "anymal_video")
    try:
        from .anymal import AnymalSettings, run_anymal
    except Exception as e:
        for k in keys:
            _not_available(sections[k], f"idmpc.experiments.anymal cannot be imported ({type(e).__name__}: {e})")
        return
    notes: list = []
    try:
        settings = _make_settings(AnymalSettings, {
            "duration": (("duration", "t_final", "t_end", "T"), plan["anymal_duration"]),
            "kmax": (("kmax",), plan["anymal_kmax"])}, notes)
    except Exception as e:
        for k in keys:
            _failed(sections[k], e)
        return
    dt = float(next((getattr(settings, a) for a in ("sampling_period", "dt") if hasattr(settings, a)), 2.5e-3))
    try:
        from ..closedloop.video import VideoRecorder
        recorder = VideoRecorder(root / "anymal" / "anymal.mp4", dt, fps=plan["anymal_video_fps"])
    except Exception as e:
        recorder = None
        notes.append(f"video: not available: {type(e).__name__}: {e}")
    call = (f"run_anymal({_settings_call(AnymalSettings, settings) if dataclasses.is_dataclass(settings) else settings!r},"
            f" out_dir='anymal', json_path='anymal/anymal.json', snapshots=True, "
            f"on_step=VideoRecorder('anymal/anymal.mp4', {dt:g}, fps={plan['anymal_video_fps']}))")
    start = time.perf_counter()
    try:
        summary = run_anymal(settings, root / "anymal", json_path=root / "anymal" / "anymal.json", progress=progress,
                             snapshots=True, on_step=recorder)
    except Exception as e:
        if recorder is not None:
            recorder.abort()
        for k in keys:
            _failed(sections[k], e)
        return
    results["anymal"] = {"summary": summary, "seconds": time.perf_counter() - start}
    for k in keys:
        sections[k].commands.append(call)
        sections[k].notes.extend(notes)
    # the video
    if recorder is not None:
        try:
            video = recorder.close()
            sections["anymal_video"].videos.append(
                (_rel(video, root), f"ANYmal twisting, {getattr(settings, 'duration', '?')} s in MuJoCo, rendered "
                                    "during the run"))
        except Exception as e:
            _not_available(sections["anymal_video"], f"video: {type(e).__name__}: {e}")
    else:
        _not_available(sections["anymal_video"], "; ".join(notes))
    files = summary.get("files", {}) if isinstance(summary, dict) else {}
    log_file = next((v for k, v in _walk_files(files) if str(v).endswith(".npz")), None)
    if log_file is not None:
        _log_html(root, Path(log_file), root / "anymal" / "anymal_3d.html", sections["anymal_video"],
                  "ANYmal: interactive 3-D view of the run (one self-contained HTML file)")
    pngs = [(k, v) for k, v in _walk_files(files) if str(v).lower().endswith(".png")]
    for k, v in pngs:
        low = f"{k} {Path(v).name}".lower()
        target = ("fig3" if "snap" in low else "fig5" if any(w in low for w in ("residual", "optimality", "fig5",
                                                                                  "error", "baumgarte"))
                  else "fig4")
        sections[target].figures.append((_rel(v, root), f"{k}: {Path(v).name}"))
    for k in ("fig3", "fig4", "fig5"):
        if not sections[k].figures:
            _not_available(sections[k], "run_anymal listed no matching PNG in its summary's files")
    t = summary.get("update_time_ms") if isinstance(summary, dict) else None
    mean = t.get("mean") if isinstance(t, dict) else t
    sections["fig4"].tables.append(_Table(
        "Section 4.3: computation time per update", [[("", 1), ("ours [ms]", 1), ("paper [ms]", 1)]],
        [["C/GMRES (ID), ANYmal", _fmt(mean), _fmt(PAPER_ANYMAL_MS, 0)]],
        note="Paper: C++, Core i7 1.8 GHz, kmax = 400; ours: this machine, Python, the settings above."))


def _walk_files(obj, prefix=""):
    """(key, path) pairs of every string value in a nested dict/list of file entries."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _walk_files(v, f"{prefix}{k}" if not prefix else f"{prefix}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _walk_files(v, f"{prefix}[{i}]")
    elif isinstance(obj, (str, Path)):
        yield prefix, str(obj)


def _arm_picture(root: Path, section: _Section) -> None:
    """Fig. 1's counterpart: our 4-link arm in MuJoCo, hanging (the initial state) and upright (the goal)."""
    try:
        from PIL import Image

        from ..closedloop.mujoco_plant import MujocoPlant
        from ..robot import planar_arm
        robot = planar_arm(4, passive=[3])
        import mujoco
        plant = MujocoPlant(robot)
        try:
            images = []
            for q, z in ((np.array([-np.pi, 0.0, 0.0, 0.0]), -2.0), (np.array([0.0, 0.0, 0.0, 0.0]), 2.0)):
                plant.reset(q, np.zeros(4))
                cam = mujoco.MjvCamera()
                cam.type = mujoco.mjtCamera.mjCAMERA_FREE
                cam.lookat[:] = [0.0, 0.0, z]
                cam.distance, cam.azimuth, cam.elevation = 6.5, 90.0, 0.0
                images.append(plant.render(400, 400, cam))
        finally:
            plant.close()
        out = root / "fig1" / "arm4.png"
        out.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(np.concatenate(images, axis=1)).save(out)
        section.figures.append((_rel(out, root), "our 4-link arm in MuJoCo: hanging at rest (initial state, left) "
                                                  "and upright (q_ref = 0, right); the tip joint is passive"))
        section.commands.append("MujocoPlant(planar_arm(4, passive=[3])).render(400, 400, camera) at "
                                "q = [-pi, 0, 0, 0] and q = 0 (free camera: distance 6.5 m, azimuth 90, elevation 0)")
    except Exception as e:
        _not_available(section, f"{type(e).__name__}: {e}")


def check_sweeps(sweeps) -> list[Path]:
    """The directories of ``--sweeps`` as paths, each a finished sweep (its ``sweep.json`` and ``results.json``);
    ``ValueError`` naming the first that is not."""
    from .sweep import load_results
    if isinstance(sweeps, (str, Path)) or not sweeps:
        raise ValueError(f"sweeps must be a non-empty list of sweep directories, got {sweeps!r}")
    dirs = [Path(d) for d in sweeps]
    for d in dirs:
        load_results(d)
    return dirs


def _robustness(out_dir: Path, root: Path, quick: bool, sweeps, progress: bool, section: _Section) -> None:
    """The robustness section: each sweep's table of success rates and its plot; the report's own grid
    (:data:`_ROBUSTNESS_GRID`), run into ``out_dir/sweeps`` on the process pool, when ``sweeps`` is None."""
    try:
        from . import sweep
    except Exception as e:
        _not_available(section, f"idmpc.experiments.sweep cannot be imported ({type(e).__name__}: {e})")
        return
    if sweeps is None:
        grid = _ROBUSTNESS_GRID[bool(quick)]
        rel = f"sweeps/{grid['experiment']}{'_quick' if quick else ''}"
        section.commands.append(f"run_sweep(SweepSpec.from_dict({grid!r}), {rel!r})  "
                                f"(CLI: idmpc sweep --grid {rel}/sweep.json --out {rel})")
        try:
            spec = sweep.SweepSpec.from_dict(grid)
            section.notes.append(
                f"The report's own grid ({len(spec.trials())} trials, a few seeds per noisy cell), run on the "
                f"process pool (one worker per core) into {rel}, which a report run again resumes. The figures of "
                "20 seeds per noisy cell: run the grid with idmpc sweep, then show the finished directories with "
                "idmpc report --sweeps DIR [DIR ...].")
            sweep.run_sweep(spec, out_dir / rel, progress=progress)
        except Exception as e:
            _failed(section, e)
            return
        dirs = [(out_dir / rel, rel)]
    else:
        dirs = [(Path(d), None) for d in sweeps]
    names: set = set()
    for d, rel in dirs:
        try:
            spec, results = sweep.load_results(d)
        except ValueError as e:
            _note_failure(section, f"sweep {d}", e)
            continue
        shown = rel or str(d)
        expected = len(spec.trials())
        done = f"{results.get('trials', 0)} of {expected} trials" if results.get("trials") != expected else \
            f"{expected} trials"
        section.tables.append(_Table(
            f"{spec.experiment} under disturbances, {', '.join(spec.controllers)}: success rate per cell "
            f"({done}; {shown})", [[(h, 1) for h in sweep.TABLE_HEADER]], sweep.table_rows(results),
            note=sweep.grid_line(spec) + " 95 % Wilson score intervals."))
        for c, where in sweep.failures(results).items():
            section.notes.append(f"{spec.experiment}, {c}: " + (f"fails (success rate below 1) at {'; '.join(where)}"
                                                              if where else "succeeds in every trial of every cell"))
        if spec.axes:
            stem = re.sub(r"[^A-Za-z0-9._-]", "_", d.resolve().name)
            while stem in names:
                stem += "_"
            names.add(stem)
            try:
                png = sweep.plot_results(results, spec, _mkdir(root / "robustness") / f"{stem}.png")
                section.figures.append((_rel(png, root), f"{spec.experiment}: success rate against each axis's "
                                                         f"disturbance, one line per controller ({shown})"))
            except Exception as e:
                _note_failure(section, f"plot of {shown}", e)
        if rel is not None:
            section.links.append((f"{rel}/results.md", f"the table as Markdown, and the trials' records in "
                                                       f"{rel}/trials"))
        else:
            section.commands.append(f"idmpc sweep --grid {shlex.quote(str(d / 'sweep.json'))} --out "
                                    f"{shlex.quote(str(d))}  (this sweep; run again, it resumes or changes nothing)")


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path


# ---------------------------------------------------------------------- page
_CSS = """
body { font-family: sans-serif; max-width: 1200px; margin: 1em auto; padding: 0 1em; color: #222; }
h1 { margin-bottom: 0.2em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: 0.2em; margin-top: 1.6em; }
.quick { background: #ffe8a0; border: 2px solid #d9a400; padding: 0.6em 1em; font-weight: bold; font-size: 1.1em; }
.na { background: #fde2e2; border-left: 4px solid #c33; padding: 0.4em 0.8em; }
.note { color: #555; font-size: 0.9em; }
.paper { background: #eef3fb; border-left: 4px solid #4a78c2; padding: 0.4em 0.8em; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 3px 7px; text-align: right; }
th { background: #f0f0f0; } caption { font-weight: bold; text-align: left; padding: 4px 0; }
figure { display: inline-block; margin: 0.5em 1em 0.5em 0; vertical-align: top; max-width: 100%; }
figure img { max-width: 100%; width: 560px; border: 1px solid #ddd; }
figure video { max-width: 100%; border: 1px solid #ddd; }
figcaption { font-size: 0.85em; color: #444; max-width: 640px; }
code.cmd { display: block; background: #f6f6f6; padding: 4px 8px; margin: 2px 0; font-size: 0.85em;
           white-space: pre-wrap; word-break: break-all; }
"""

_PAPER_TEXT = {
    "fig1": "Fig. 1: the fixed-base under-actuated four-link arm; black circles actuated joints, the white "
            "circle the passive tip joint. Links 1 m, 0.1 m wide, 1 kg, uniform.",
    "fig2": "Fig. 2: time histories of the swing-up with C/GMRES (ID), N = 30, kmax = 5 (Tf = 1.5, alpha = 1, "
            "1 ms sampling): the arm swings up; C/GMRES (FD) failed for every weight tried. (The figure "
            "itself is not in the text we have; its caption and these facts are.)",
    "timing41": "Section 4.1: mean computation time per update: C/GMRES (ID) 0.89 ms, C/GMRES (FD) 1.37 ms, "
                "Ipopt (FD, BFGS, MA57, tol 0.005) 5.05 ms, C++ on a Core i5 2.0 GHz.",
    "table12": "Tables 1 and 2: ms per update of C/GMRES (ID) and (FD), N = 50, kmax = 10, for n_J = 4 to 32 "
               "joints and n_P = 0 to 8 passive tip joints; ID takes about 50% of FD; n_P matters little.",
    "bench_fig": "No figure in the paper: the plot shows Tables 1 and 2 against n_J.",
    "fig3": "Fig. 3: snapshots of ANYmal's whole-body twisting motion (raisimOgre).",
    "fig4": "Fig. 4: time histories of the base position and quaternion and |F|; q6 tracks its sinusoidal "
            "reference (dotted). 83 ms per update on a Core i7 1.8 GHz (N = 20, kmax = 400, Tf = 0.2, alpha = 0.3, "
            "2.5 ms sampling, RaiSim).",
    "fig5": "Fig. 5: the gross optimality error (solid), the error in Baumgarte's constraint (dashed), the "
            "error without it (dotted) and the error of the original contact constraint (dash-dot): most of "
            "|F| comes from the Baumgarte rows.",
    "anymal_video": "The paper has no video; MuJoCo replaces RaiSim here.",
    "robustness": "Not in the paper, which runs the nominal model only: closed-loop trials with the plant's masses "
                  "scaled, measurement noise, delays (and pushes), the controller keeping its nominal model; "
                  "success: max |q - q_ref| < 0.05 rad and max |v| < 0.1 rad/s over the last second (swing-up).",
}


def _section_html(s: _Section) -> str:
    out = [f"<h2 id='{s.key}'>{html.escape(s.title)}</h2>"]
    if s.paper:
        out.append(f"<p class='paper'><b>Paper:</b> {html.escape(s.paper)}</p>")
    if s.status != "ok":
        out.append(f"<p class='na'><b>Ours: {html.escape(s.status)}:</b> {html.escape(s.reason)}</p>")
    for t in s.tables:
        out.append(t.html())
    for path, caption in s.figures:
        out.append(f"<figure><a href='{html.escape(path)}'><img src='{html.escape(path)}' alt='{html.escape(caption)}'>"
                   f"</a><figcaption>{html.escape(caption)}</figcaption></figure>")
    for path, caption in s.videos:
        if path.lower().endswith(".gif"):
            media = f"<img src='{html.escape(path)}' alt='{html.escape(caption)}'>"
        else:
            media = (f"<video controls loop muted playsinline preload='metadata' width='640'>"
                     f"<source src='{html.escape(path)}' type='video/mp4'>"
                     f"<a href='{html.escape(path)}'>{html.escape(path)}</a></video>")
        out.append(f"<figure>{media}<figcaption>{html.escape(caption)}</figcaption></figure>")
    for path, caption in s.links:
        out.append(f"<p><a href='{html.escape(path)}'>{html.escape(caption)}</a></p>")
    for n in s.notes:
        cls = "na" if "not available" in n else "note"
        out.append(f"<p class='{cls}'>{html.escape(n)}</p>")
    if s.commands:
        out.append("<p class='note'>Produced by (paths relative to this page's directory):</p>")
        out += [f"<code class='cmd'>{html.escape(c)}</code>" for c in s.commands]
    if s.seconds:
        out.append(f"<p class='note'>wall time of this item: {s.seconds:.1f} s</p>")
    return "\n".join(out)


def _section_md(s: _Section) -> str:
    out = [f"## {s.title}", ""]
    if s.paper:
        out += [f"> **Paper:** {s.paper}", ""]
    if s.status != "ok":
        out += [f"**Ours: {s.status}:** {s.reason}", ""]
    for t in s.tables:
        out += [t.markdown()]
    for path, caption in s.figures:
        out += [f"![{caption}]({path})", "", f"*{caption}*", ""]
    for path, caption in s.videos:
        out += [f"[video: {caption}]({path})" if not path.lower().endswith(".gif") else f"![{caption}]({path})", ""]
    for path, caption in s.links:
        out += [f"[{caption}]({path})", ""]
    for n in s.notes:
        out += [f"- {n}"]
    if s.notes:
        out.append("")
    if s.commands:
        out += ["Produced by:", ""] + [f"    {c}" for c in s.commands] + [""]
    return "\n".join(out)


def _page(sections: list, header: dict) -> tuple[str, str]:
    quick = header["quick"]
    banner = ("<p class='quick'>QUICK MODE: short runs and few updates (swing-ups of "
              f"{header['plan']['swingup_duration']:g} s, C/GMRES (FD) {header['plan']['fd_duration']:g} s, Ipopt "
              f"{header['plan']['ipopt_duration']:g} s, benchmark "
              f"grid n_J {header['plan']['bench_joints']} x n_P {header['plan']['bench_passive']} with "
              f"{header['plan']['bench_updates']} updates, ANYmal {header['plan']['anymal_duration']:g} s with kmax = "
              f"{header['plan']['anymal_kmax']}). The numbers are NOT the paper's experiments: run "
              "<code>idmpc report --out DIR</code> without --quick for those.</p>") if quick else ""
    missing = [s for s in sections if s.status != "ok"]
    toc = "".join(f"<li><a href='#{s.key}'>{html.escape(s.title)}</a>"
                  + (f" <span class='na'>{html.escape(s.status)}</span>" if s.status != "ok" else "") + "</li>"
                  for s in sections)
    body = "\n".join(_section_html(s) for s in sections)
    n = header.get("workers", 1)
    workers = (f" ({n} worker processes for the independent runs; the scaling benchmark alone)" if n > 1 else "")
    html_page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>idmpc report{' (quick)' if quick else ''}</title>
<style>{_CSS}</style></head><body>
<h1>idmpc: the paper's experiments, rerun{' (QUICK)' if quick else ''}</h1>
<p>Katayama &amp; Ohtsuka, "Inverse dynamics-based formulation of finite horizon optimal control problems for
rigid-body systems": every figure and table of Section 4 beside ours.</p>
{banner}
<table><tbody>
<tr><th>date</th><td style='text-align:left'>{html.escape(header['date'])}</td></tr>
<tr><th>machine</th><td style='text-align:left'>{html.escape(header['machine'])}</td></tr>
<tr><th>command</th><td style='text-align:left'><code>{html.escape(header['command'])}</code></td></tr>
<tr><th>wall time</th><td style='text-align:left'>{header['seconds']:.0f} s{workers}</td></tr>
<tr><th>items not available</th><td style='text-align:left'>{len(missing)} of {len(sections)}</td></tr>
</tbody></table>
<ul>{toc}</ul>
{body}
</body></html>
"""
    md = [f"# idmpc: the paper's experiments, rerun{' (QUICK)' if quick else ''}", ""]
    if quick:
        md += ["**QUICK MODE: short runs and few updates; not the paper's experiments. Run `idmpc report --out DIR` "
               "without --quick for those.**", ""]
    md += [f"- date: {header['date']}", f"- machine: {header['machine']}", f"- command: `{header['command']}`",
           f"- wall time: {header['seconds']:.0f} s{workers}",
           f"- items not available: {len(missing)} of {len(sections)}", ""]
    md += [_section_md(s) for s in sections]
    return html_page, "\n".join(md)


# ---------------------------------------------------------------------- output
def _install(tmp: Path, out_dir: Path, last=("index.html", "index.md")) -> None:
    """Move each top-level entry of ``tmp`` into ``out_dir`` (replaced entries renamed aside first), ``last`` last."""
    out_dir.mkdir(parents=True, exist_ok=True)
    entries = sorted((p for p in tmp.iterdir() if p.name not in last), key=lambda p: p.name)
    entries += [tmp / n for n in last if (tmp / n).exists()]
    for src in entries:
        dst = out_dir / src.name
        if dst.is_dir() and not dst.is_symlink():
            aside = out_dir / f".{src.name}.old-{os.getpid()}"
            if aside.exists():
                shutil.rmtree(aside)
            os.replace(dst, aside)
            os.replace(src, dst)
            shutil.rmtree(aside, ignore_errors=True)
        else:
            os.replace(src, dst)  # a file is replaced atomically


def _rewrite_paths(tmp: Path, out_dir: Path) -> None:
    """The JSON and Markdown files written by the runs name the temporary directory: point them at ``out_dir``."""
    old, new = str(tmp.resolve()), str(out_dir.resolve())
    for p in tmp.rglob("*"):
        if p.suffix in (".json", ".md") and p.is_file():
            text = p.read_text(encoding="utf-8")
            if old in text:
                p.write_text(text.replace(old, new), encoding="utf-8")


# ---------------------------------------------------------------------- independent pieces
#: the page's sections in order, with their titles
_TITLES = {"fig1": "Fig. 1: the four-link arm with a passive joint",
           "fig2": "Fig. 2: swing-up of the four-link arm (Section 4.1)",
           "timing41": "Section 4.1: computation time per update, ID vs FD vs Ipopt",
           "table12": "Tables 1 and 2: scaling with n_J and n_P (Section 4.2)",
           "bench_fig": "Scaling benchmark: time per update against n_J",
           "fig3": "Fig. 3: ANYmal's twisting motion, snapshots (Section 4.3)",
           "fig4": "Fig. 4: ANYmal's base position and rotation, |F|",
           "fig5": "Fig. 5: ANYmal's optimality error, by constraint",
           "anymal_video": "ANYmal: video",
           "robustness": "Robustness: success rates under model mismatch, measurement noise and delay"}


def _swingup_job(key: str):
    def job(root, plan, progress, sections, results):
        _swingup_run(root, plan, progress, key, sections["fig2"], results)
    return job


#: the pieces that do not depend on each other: the sections each fills (the first is timed) and the function
_JOBS = {"fig1": (("fig1",), lambda root, plan, progress, sections, results: _arm_picture(root, sections["fig1"])),
         **{f"swingup_{k}": (("fig2",), _swingup_job(k)) for k, _, _ in _SWINGUP_RUNS},
         "anymal": (("fig3", "fig4", "fig5", "anymal_video"), lambda *a: _anymal(*a))}
#: the order they are handed to a pool: the longest first, so that the last to start is a short one
_POOL_ORDER = ("anymal", "swingup_ipopt", "swingup_id", "swingup_fd", "fig1")


def _job(name: str, root: str, plan: dict, progress: bool) -> tuple[dict, dict, float]:
    """Run the piece ``name`` of :data:`_JOBS` (in whatever process) into empty sections.

    Returns those sections (what the piece adds to the page), its results and its wall time.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    keys, fn = _JOBS[name]
    sections = {k: _Section(k, _TITLES[k]) for k in keys}
    results: dict = {}
    start = time.perf_counter()
    try:
        fn(Path(root), plan, progress, sections, results)
    except Exception as e:  # a bug in one piece must not lose the page
        _failed(sections[keys[0]], e)
    return sections, results, time.perf_counter() - start


def _merge(section: _Section, part: _Section) -> None:
    """Add what a piece run elsewhere put in its copy of a section to the page's section."""
    for name in ("notes", "figures", "videos", "links", "tables", "commands"):
        getattr(section, name).extend(getattr(part, name))
    if part.status != "ok" and section.status == "ok":
        section.status, section.reason = part.status, part.reason


def _run_jobs(names: list, root: Path, plan: dict, progress: bool, workers: int, sections: dict,
              results: dict) -> None:
    """Run the pieces ``names``: one after the other here, or ``workers`` at a time on the process pool.

    Their contributions are merged in the order of ``names`` whatever order they finish in,
    so the page does not depend on the number of workers. Progress bars only in this process.
    """
    from .pool import run_tasks
    order = names if workers == 1 else [n for n in _POOL_ORDER if n in names]
    done: dict = {}

    def finish(i, out):
        done[order[i]] = out

    def error(i, e):  # the worker process died (its piece's own errors are caught in it)
        keys = _JOBS[order[i]][0]
        part = {k: _Section(k, _TITLES[k]) for k in keys}
        _failed(part[keys[0]], e)
        done[order[i]] = (part, {}, 0.0)

    log.info("report: %s, %s", ", ".join(order), "in this process" if workers == 1 else f"{workers} at a time")
    run_tasks(_job, [(n, str(root), plan, progress and workers == 1) for n in order], finish, workers=workers,
              on_error=error)
    for n in names:
        part, res, seconds = done[n]
        keys = _JOBS[n][0]
        for k in keys:
            _merge(sections[k], part[k])
        sections[keys[0]].seconds += seconds
        results.update(res)


def build_report(out_dir, quick: bool = False, progress: bool = True, command: str | None = None,
                 workers: int = 1, sweeps=None) -> Path:
    """Run every experiment and write ``out_dir/index.html`` and ``out_dir/index.md``; returns the HTML path.

    ``quick`` runs short versions (see the module docstring). ``command`` is the
    command line shown on the page (default: the ``idmpc report`` command
    equivalent to this call). ``workers`` > 1 runs the independent pieces (Fig. 1,
    each swing-up, ANYmal) on that many worker processes (the pool of ``idmpc
    sweep``), then the scaling benchmark alone; the page notes that the times per
    update of those runs were measured side by side. ``sweeps``: finished sweep directories whose tables
    and plots the robustness section shows instead of running its own grid (``ValueError`` naming one that
    is not a finished sweep, before anything runs).
    """
    from .common import machine_line, write_json

    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    if sweeps is not None:
        sweeps = check_sweeps(sweeps)
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    plan = dict(_PLAN[bool(quick)])
    command = command or (f"idmpc report --out {shlex.quote(str(out_dir))}{' --quick' if quick else ''}"
                          f"{f' --workers {workers}' if workers > 1 else ''}"
                          + ("" if sweeps is None else " --sweeps " + " ".join(shlex.quote(str(d)) for d in sweeps)))
    start = time.perf_counter()
    date = _dt.datetime.now().astimezone().isoformat(timespec="seconds")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        sections = {k: _Section(k, t, paper=_PAPER_TEXT.get(k, "")) for k, t in _TITLES.items()}
        results: dict = {}
        names = ["fig1"] + ([f"swingup_{k}" for k, _, _ in _SWINGUP_RUNS] if _swingup_importable(sections) else [])
        names.append("anymal")
        _run_jobs(names, tmp, plan, progress, workers, sections, results)
        if sections["timing41"].status == "ok":
            _timing_table(sections["timing41"], results)
        if workers > 1:
            for k in ("timing41", "fig4"):
                sections[k].notes.append(
                    f"Run with --workers {workers}: these runs went {workers} at a time, so their times per update "
                    "were measured beside other runs of this report; --workers 1 measures them alone.")
        # the sweep's trials are judged by their outcome, not timed: on every core, before the benchmark
        t0 = time.perf_counter()
        log.info("report: %s", sections["robustness"].title)
        try:
            _robustness(out_dir, tmp, quick, sweeps, progress, sections["robustness"])
        except Exception as e:  # a bug in one piece must not lose the page
            _failed(sections["robustness"], e)
        sections["robustness"].seconds = time.perf_counter() - t0
        # the scaling benchmark times updates against its floors: it runs alone, after every other piece
        t0 = time.perf_counter()
        log.info("report: %s", sections["table12"].title)
        try:
            _bench(tmp, plan, progress, sections["table12"], sections["bench_fig"], results)
        except Exception as e:  # a bug in one piece must not lose the page
            _failed(sections["table12"], e)
        sections["table12"].seconds = time.perf_counter() - t0
        header = {"quick": bool(quick), "plan": plan, "date": date, "machine": machine_line(), "command": command,
                  "workers": workers, "seconds": time.perf_counter() - start}
        ordered = list(sections.values())
        page, md = _page(ordered, header)
        _rewrite_paths(tmp, out_dir)
        write_json(tmp / "report.json", {
            "header": header,
            "sections": [{"key": s.key, "title": s.title, "status": s.status, "reason": s.reason, "notes": s.notes,
                          "figures": s.figures, "videos": s.videos, "links": s.links, "commands": s.commands,
                          "seconds": s.seconds} for s in ordered],
            "swingup": {k: {kk: vv for kk, vv in v.items() if kk != "summary"} | (
                {"update_time_ms": v["summary"].get("update_time_ms"), "success": v["summary"].get("success"),
                 "failure": v["summary"].get("failure")} if "summary" in v else {})
                for k, v in results.items() if k in ("id", "fd", "ipopt")},
        })
        (tmp / "index.md").write_text(md, encoding="utf-8")
        (tmp / "index.html").write_text(page, encoding="utf-8")
        _install(tmp, out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    index = out_dir / "index.html"
    log.info("report: wrote %s in %.0f s (%d of %d items not available)", index, time.perf_counter() - start,
             sum(s.status != "ok" for s in ordered), len(ordered))
    return index


# ---------------------------------------------------------------------- CLI
def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``idmpc report --out DIR [--quick]``."""
    p = subparsers.add_parser(
        "report", help="rerun every experiment and write DIR/index.html and DIR/index.md beside the paper",
        description="Run experiment 4.1 (C/GMRES ID and FD, Ipopt), the scaling benchmark of 4.2 (Tables 1 and 2) "
                    "and experiment 4.3 (ANYmal), and write one page with every figure and table of the paper "
                    "beside ours, videos included, and a robustness section: success rates of closed-loop trials "
                    "under disturbances (its own small grid, or --sweeps of finished idmpc sweep directories). "
                    "--quick: short runs, a few minutes.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=_output_dir, default="out/report", help="output directory (created; entries replaced whole)")
    p.add_argument("--quick", action="store_true", help="short runs and few updates, marked on the page")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="worker processes for the runs that are independent (Fig. 1, the three swing-ups, ANYmal); "
                        "their times per update are then measured side by side (noted on the page); the scaling "
                        "benchmark always runs alone, after them")
    p.add_argument("--sweeps", nargs="+", type=_sweep_dir, default=None, metavar="DIR",
                   help="finished sweep directories (idmpc sweep --out DIR) whose success-rate tables and plots the "
                        "robustness section shows, instead of running its own small grid into OUT/sweeps")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)
    return p


def _sweep_dir(text: str) -> str:
    """A finished sweep directory (argparse type of ``--sweeps``)."""
    from .sweep import load_results
    try:
        load_results(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def run(args) -> int:
    """Run ``idmpc report``: 0 when the page is written (missing pieces are noted on it), 2 on a bad --out."""
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        log.error("report: --out %s exists and is not a directory", out)
        return 2
    argv = sys.argv[1:]
    command = ("idmpc " + " ".join(shlex.quote(a) for a in argv)) if "report" in argv else None
    index = build_report(out, quick=args.quick, progress=not args.no_progress, command=command,
                         workers=getattr(args, "workers", 1), sweeps=getattr(args, "sweeps", None))
    log.info("report: %s", index)
    return 0
