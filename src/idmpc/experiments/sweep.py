"""``idmpc sweep``: success rates of closed-loop trials over a grid of disturbances.

A sweep runs every trial of experiment x controller x disturbance level x seed,
on a local process pool (default: one worker process per core) or on an existing
Dask cluster (``--scheduler ADDRESS``, ``pip install idmpc[sweep]``). Each trial's
record (its parameters and the experiment's JSON summary) is written to
``OUT/trials/<name>.json`` as soon as it finishes; a sweep started again on the
same ``OUT`` skips the trials already there, so a killed sweep resumes where it
stopped. The result: ``OUT/results.json`` (success rate of each cell with its 95 %
Wilson interval), ``OUT/results.md`` (the same as a table) and ``OUT/sweep.png``
(success rate against the disturbance level, one line per controller, one panel
per axis).

The grid: the experiment's settings, the controllers, *axes* of disturbance levels
(each axis varies one disturbance, or several together, from the undisturbed
nominal cell, the others held at ``fixed``), and a number of seeds for the cells
with measurement noise (a cell without noise is deterministic: one trial).
Disturbance keys are the fields of
:class:`~idmpc.closedloop.disturbances.Disturbances` (``noise_q``, ``noise_v``,
``delay``, ``mass_scale``, ``damping``, ``friction``, ...) and, for one push, ``push_force``
(magnitude, N) with ``push_time``, ``push_duration``, ``push_direction``, ``push_frame``.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import re
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..argtypes import HelpFormatter as _Formatter
from ..argtypes import positive_int as _positive_int
from ..closedloop.disturbances import Disturbances, Push
from .common import write_json
from .pool import run_tasks

log = logging.getLogger(__name__)

EXPERIMENTS = ("swingup", "anymal")
#: keys of one push, turned into a :class:`Push` of the cell
PUSH_KEYS = ("push_force", "push_time", "push_duration", "push_direction", "push_frame")
PUSH_DEFAULTS = {"push_time": 1.0, "push_duration": 0.1, "push_direction": (1.0, 0.0, 0.0), "push_frame": None}
#: the undisturbed value of a key, where the nominal cell sits on an axis's plot
NEUTRAL = {"mass_scale": 1.0}
Z95 = 1.959963984540054


# ---------------------------------------------------------------------------------------- the grid
@dataclass(frozen=True)
class Axis:
    """Disturbance keys varied together; ``values`` holds one tuple (one value per key) per level."""

    keys: tuple[str, ...]
    values: tuple[tuple, ...]

    def __post_init__(self):
        keys = (self.keys,) if isinstance(self.keys, str) else tuple(self.keys)
        if not keys:
            raise ValueError("an axis needs at least one disturbance key")
        values = []
        for v in self.values:
            v = tuple(v) if isinstance(v, (list, tuple)) and len(keys) > 1 else (v,)
            if len(v) != len(keys):
                raise ValueError(f"axis {'+'.join(keys)}: level {v!r} has {len(v)} values for {len(keys)} keys")
            values.append(tuple(tuple(x) if isinstance(x, list) else x for x in v))
        if not values:
            raise ValueError(f"axis {'+'.join(keys)} has no level")
        object.__setattr__(self, "keys", keys)
        object.__setattr__(self, "values", tuple(values))

    @property
    def name(self) -> str:
        return "+".join(self.keys)

    def to_dict(self) -> dict:
        """As given: one value per level for one key, a list per level for several."""
        one = len(self.keys) == 1
        return {"keys": list(self.keys), "values": [v[0] if one else list(v) for v in self.values]}


@dataclass(frozen=True)
class SweepSpec:
    """The grid of a sweep (see the module)."""

    experiment: str = "swingup"
    controllers: tuple[str, ...] = ("cgmres",)
    settings: dict = field(default_factory=dict)
    fixed: dict = field(default_factory=dict)
    axes: tuple[Axis, ...] = ()
    seeds: int = 1
    nominal: bool = True

    def __post_init__(self):
        if self.experiment not in EXPERIMENTS:
            raise ValueError(f"experiment must be one of {EXPERIMENTS}, got {self.experiment!r}")
        controllers = (self.controllers,) if isinstance(self.controllers, str) else tuple(self.controllers)
        allowed = _controllers(self.experiment)
        bad = [c for c in controllers if c not in allowed]
        if not controllers or bad:
            raise ValueError(f"controllers of {self.experiment} are {allowed}, got {list(controllers)}")
        object.__setattr__(self, "controllers", controllers)
        object.__setattr__(self, "axes", tuple(a if isinstance(a, Axis) else Axis(**a) for a in self.axes))
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 1:
            raise ValueError(f"seeds must be an integer >= 1, got {self.seeds!r}")
        if not self.nominal and not self.axes:
            raise ValueError("the sweep has no cell: give an axis or keep the nominal cell")
        for settings in (self.settings,):
            if not isinstance(settings, dict):
                raise ValueError(f"settings must be a dict of the experiment's settings, got {settings!r}")
        # every cell must make valid settings and disturbances
        for c in controllers:
            experiment_settings(self.experiment, self.settings, c)
        for _, cell in self.cells():
            cell_disturbances(cell, 0)

    @classmethod
    def from_dict(cls, d: dict) -> SweepSpec:
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown grid key {', '.join(map(repr, unknown))}; known: {', '.join(sorted(known))}")
        return cls(**d)

    @classmethod
    def load(cls, path: str | Path) -> SweepSpec:
        """A grid file: JSON, or TOML (``.toml``), with the keys of :class:`SweepSpec`."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"grid file not found: {path}")
        text = path.read_text()
        try:
            if path.suffix == ".toml":
                try:
                    import tomllib
                except ImportError:  # Python 3.10 (the project allows it) has no TOML reader
                    raise ValueError(f"grid file {path}: TOML needs Python 3.11 or later; write it as JSON") from None
                d = tomllib.loads(text)
            else:
                d = json.loads(text)
        except ValueError as e:
            raise ValueError(f"grid file {path}: {e}") from None
        if isinstance(d.get("axes"), list):
            d["axes"] = [dict(a) for a in d["axes"]]
        return cls.from_dict(d)

    def to_dict(self) -> dict:
        return {"experiment": self.experiment, "controllers": list(self.controllers), "settings": self.settings,
                "fixed": self.fixed, "axes": [a.to_dict() for a in self.axes],
                "seeds": self.seeds, "nominal": self.nominal}

    def cells(self) -> list[tuple[tuple[str, tuple] | None, dict]]:
        """((axis name, level) or None for the nominal cell, the cell's disturbance keys), in grid order."""
        out = []
        if self.nominal:
            out.append((None, dict(self.fixed)))
        for a in self.axes:
            for v in a.values:
                out.append(((a.name, v), {**self.fixed, **dict(zip(a.keys, v))}))
        return out

    def trials(self) -> list[dict]:
        """Every trial: experiment, controller, axis, level, disturbance keys, seed, name."""
        out = []
        for c in self.controllers:
            for where, cell in self.cells():
                seeds = self.seeds if cell_disturbances(cell, 0).noisy else 1
                for seed in range(seeds):
                    t = {"experiment": self.experiment, "controller": c,
                         "axis": None if where is None else where[0],
                         "level": None if where is None else list(where[1]),
                         "disturbances": cell, "seed": seed, "settings": self.settings}
                    t["name"] = trial_name(t)
                    out.append(t)
        return out


def _controllers(experiment: str) -> tuple[str, ...]:
    if experiment == "anymal":
        from .anymal import CONTROLLERS
    else:
        from .swingup import CONTROLLERS
    return CONTROLLERS


def experiment_settings(experiment: str, settings: dict, controller: str):
    """The experiment's settings dataclass of a grid's settings and a controller (``ValueError`` if invalid)."""
    if experiment == "anymal":
        from .anymal import AnymalSettings as Settings
    else:
        from .swingup import SwingupSettings as Settings
    s = dict(settings)
    known = set(Settings.__dataclass_fields__) - {"controller"}
    unknown = sorted(set(s) - known)
    if unknown:
        raise ValueError(f"unknown {experiment} setting {', '.join(map(repr, unknown))}; known: "
                         f"{', '.join(sorted(known))}")
    if experiment == "swingup":
        if "links" in s and "passive" not in s:  # the tip, as the swingup command
            s["passive"] = (int(s["links"]),)
        if "passive" in s:
            s["passive"] = tuple(s["passive"])
    try:
        return Settings(**s, controller=controller)
    except TypeError as e:
        raise ValueError(f"bad {experiment} settings {settings}: {e}") from None


def cell_disturbances(cell: dict, seed: int) -> Disturbances:
    """The :class:`Disturbances` of a cell's keys and a seed."""
    d = dict(cell)
    push = {k: d.pop(k) for k in PUSH_KEYS if k in d}
    pushes = list(d.pop("pushes", ()))
    if "push_force" in push:
        p = {**PUSH_DEFAULTS, **push}
        direction = np.asarray(p["push_direction"], dtype=float)
        if direction.shape != (3,) or not np.linalg.norm(direction) > 0:
            raise ValueError(f"push_direction must be 3 numbers, not all 0, got {p['push_direction']!r}")
        force = float(p["push_force"]) * direction / np.linalg.norm(direction)
        pushes.append(Push(p["push_time"], p["push_duration"], tuple(force), p["push_frame"]))
    elif push:
        raise ValueError(f"{', '.join(push)} without push_force")
    return Disturbances.from_dict({**d, "pushes": pushes, "seed": seed})


def _label(value) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return "x".join(_label(v) for v in value)
    return str(value)


def trial_name(trial: dict) -> str:
    """A file name from a trial's parameters: experiment, controller, disturbances, seed."""
    cell = trial["disturbances"]
    parts = [trial["experiment"], trial["controller"]]
    parts += [f"{k}={_label(cell[k])}" for k in sorted(cell)] or ["nominal"]
    parts.append(f"seed{trial['seed']}")
    return re.sub(r"[^A-Za-z0-9._=+-]", "_", "__".join(parts))


# ---------------------------------------------------------------------------------------- one trial
def run_trial(trial: dict, out_dir: str) -> dict:
    """Run one trial (in whatever process); its record: the trial, ``success``, ``failure``, the summary."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    start = time.perf_counter()
    logs = Path(out_dir) / "logs" / trial["name"]
    record = {"name": trial["name"], "trial": trial}
    try:
        settings = experiment_settings(trial["experiment"], trial["settings"], trial["controller"])
        disturbances = cell_disturbances(trial["disturbances"], trial["seed"])
        if trial["experiment"] == "anymal":
            from .anymal import run_anymal
            summary = run_anymal(settings, out_dir=logs, json_path=logs / "summary.json", progress=False,
                                 disturbances=disturbances, plot=False)
        else:
            from .swingup import run_swingup
            summary = run_swingup(settings, out_dir=logs, json_path=logs / "summary.json", progress=False,
                                  plot=False, disturbances=disturbances)
        record.update(success=bool(summary["success"]), failure=summary.get("failure"), summary=summary)
    except Exception as e:  # a plant or controller that raised: the trial failed, the sweep goes on
        log.warning("trial %s raised %s: %s", trial["name"], type(e).__name__, e)
        record.update(success=False, failure=f"{type(e).__name__}: {e}", summary=None,
                      traceback=traceback.format_exc())
    record["wall_time_s"] = time.perf_counter() - start
    return record


# ---------------------------------------------------------------------------------------- the sweep
def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95 % for the default z)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (max(0.0, centre - half), min(1.0, centre + half))


def _check_out_dir(spec: SweepSpec, out: Path) -> None:
    """A sweep's directory belongs to one experiment and its settings (trials of other grids would mix)."""
    path = out / "sweep.json"
    if path.is_file():
        old = json.loads(path.read_text())
        if old.get("experiment") != spec.experiment or old.get("settings") != json.loads(json.dumps(spec.settings)):
            raise ValueError(f"{out} holds a sweep of {old.get('experiment')} with settings {old.get('settings')}; "
                             "use another --out for other settings")
    write_json(path, spec.to_dict())


def finished_trials(out: Path) -> dict[str, dict]:
    """The records already written in ``out/trials``."""
    done = {}
    for p in sorted((out / "trials").glob("*.json")):
        try:
            done[p.stem] = json.loads(p.read_text())
        except ValueError:  # a file cut short: the trial runs again
            log.warning("unreadable trial record %s: run again", p)
    return done


def run_sweep(spec: SweepSpec, out: str | Path, workers: int | None = None, scheduler=None,
              progress: bool = True) -> dict:
    """Run the trials of ``spec`` not yet in ``out``; write the records, the table and the plot; the results.

    ``workers``: local worker processes (default: every core; 1 runs in this process).
    ``scheduler``: a Dask scheduler address, or a ``dask.distributed.Client``; then
    the trials go to that cluster instead.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _check_out_dir(spec, out)
    trials = spec.trials()
    done = finished_trials(out)
    pending = [t for t in trials if t["name"] not in done]
    log.info("%d trials, %d already done, %d to run", len(trials), len(trials) - len(pending), len(pending))
    bar = None
    if progress and pending:
        from tqdm import tqdm
        bar = tqdm(total=len(trials), initial=len(trials) - len(pending), unit="trial", desc="sweep")

    def finish(record):
        write_json(out / "trials" / f"{record['name']}.json", record)
        done[record["name"]] = record
        if bar is not None:
            bar.update(1)

    try:
        run_tasks(run_trial, [(t, str(out)) for t in pending], lambda i, record: finish(record), workers=workers,
                  scheduler=scheduler, keys=[f"idmpc-trial-{t['name']}" for t in pending])
    finally:
        if bar is not None:
            bar.close()
    results = tabulate(spec, [done[t["name"]] for t in trials if t["name"] in done])
    results["files"] = write_results(results, spec, out)
    return results


def load_results(out: str | Path) -> tuple[SweepSpec, dict]:
    """The grid (``out/sweep.json``) and the results (``out/results.json``) of a sweep directory, for showing
    them elsewhere (``idmpc report --sweeps``); ``ValueError`` naming the directory and what it lacks."""
    out = Path(out)
    if not out.is_dir():
        raise ValueError(f"{out} is not a directory")
    for name in ("sweep.json", "results.json"):
        if not (out / name).is_file():
            hint = ("it is not a sweep directory" if name == "sweep.json" else
                    f"the sweep has not finished: idmpc sweep --grid {out / 'sweep.json'} --out {out} resumes it")
            raise ValueError(f"{out} has no {name} ({hint})")
    try:
        spec = SweepSpec.load(out / "sweep.json")
        results = json.loads((out / "results.json").read_text())
    except ValueError as e:
        raise ValueError(f"{out}: {e}") from None
    if not isinstance(results, dict) or not isinstance(results.get("cells"), list):
        raise ValueError(f"{out / 'results.json'} holds no table of cells")
    return spec, results


def tabulate(spec: SweepSpec, records: list[dict]) -> dict:
    """Success counts, rates and Wilson intervals per cell (controller x axis level), in grid order."""
    cells = []
    by_cell: dict[tuple, list[dict]] = {}
    for r in records:
        t = r["trial"]
        key = (t["controller"], t["axis"], json.dumps(t["level"]))
        by_cell.setdefault(key, []).append(r)
    for c in spec.controllers:
        for where, _ in spec.cells():
            level = None if where is None else list(where[1])
            key = (c, None if where is None else where[0], json.dumps(level))
            rs = by_cell.get(key, [])
            n, k = len(rs), sum(bool(r["success"]) for r in rs)
            lo, hi = wilson_interval(k, n)
            cells.append({"controller": c, "axis": key[1], "level": json.loads(key[2]),
                          "trials": n, "successes": k, "success_rate": (k / n) if n else None,
                          "ci95": [lo, hi] if n else None})
    return {"experiment": spec.experiment, "spec": spec.to_dict(), "trials": len(records), "cells": cells}


#: the columns of a sweep's table (:func:`table_rows`)
TABLE_HEADER = ("controller", "disturbance", "level", "trials", "successes", "success rate", "95 % Wilson interval")


def grid_line(spec: SweepSpec) -> str:
    """One sentence of what the table's levels alone do not say: the settings, the disturbances held in every
    cell, the seeds of the noisy cells."""
    settings = ", ".join(f"{k}={_label(v)}" for k, v in sorted(spec.settings.items())) or "the defaults"
    fixed = ", ".join(f"{k}={_label(v)}" for k, v in sorted(spec.fixed.items())) or "none"
    return f"Settings: {settings}. In every cell: {fixed}. Noisy cells: {spec.seeds} seed(s)."


def _level(cell: dict) -> str:
    return "-" if cell["level"] is None else ", ".join(_label(v) for v in cell["level"])


def table_rows(results: dict) -> list[list[str]]:
    """The rows (:data:`TABLE_HEADER`) of the cells of :func:`tabulate`, in grid order."""
    rows = []
    for c in results["cells"]:
        rate = "-" if c["success_rate"] is None else f"{c['success_rate']:.2f}"
        ci = "-" if c["ci95"] is None else f"[{c['ci95'][0]:.2f}, {c['ci95'][1]:.2f}]"
        rows.append([c["controller"], c["axis"] or "nominal", _level(c), str(c["trials"]), str(c["successes"]),
                     rate, ci])
    return rows


def failures(results: dict) -> dict[str, list[str]]:
    """Per controller, the cells where it did not succeed in every trial: "axis level (successes/trials)"."""
    out: dict[str, list[str]] = {}
    for c in results["cells"]:
        out.setdefault(c["controller"], [])
        if c["trials"] and c["successes"] < c["trials"]:
            where = "nominal" if c["axis"] is None else f"{c['axis']} {_level(c)}"
            out[c["controller"]].append(f"{where} ({c['successes']}/{c['trials']})")
    return out


def write_results(results: dict, spec: SweepSpec, out: Path) -> dict:
    files = {"json": str(write_json(out / "results.json", results))}
    lines = [f"# Sweep: {spec.experiment}", "", grid_line(spec), "", "| " + " | ".join(TABLE_HEADER) + " |",
             "|---|---|---|---:|---:|---:|---|"]
    lines += ["| " + " | ".join(row) + " |" for row in table_rows(results)]
    md = out / "results.md"
    md.write_text("\n".join(lines) + "\n")
    files["markdown"] = str(md)
    if spec.axes:
        files["plot"] = str(plot_results(results, spec, out / "sweep.png"))
    return files


def plot_results(results: dict, spec: SweepSpec, path: Path) -> Path:
    """Success rate against each axis's disturbance, one line per controller, Wilson bars.

    An axis of one key is plotted against its value (the nominal cell at the undisturbed value); an axis of
    several keys varied together against its levels in grid order (the nominal cell first), each labelled
    with its values. The controllers' points are set a little apart, so that equal rates do not hide one."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    axes = spec.axes
    fig, panels = plt.subplots(1, len(axes), figsize=(4.2 * len(axes), 3.4), squeeze=False)
    markers = "osD^v<>"
    for ax, axis in zip(panels[0], axes):
        levels = [list(v) for v in axis.values]
        categorical = len(axis.keys) > 1
        if categorical:
            xs = [0.0] + [float(i + 1) for i in range(len(levels))]
            ax.set_xticks(xs, ["nominal"] + ["+".join(_label(x) for x in v) for v in levels], rotation=20,
                          fontsize=8)
        else:
            xs = [float(NEUTRAL.get(axis.keys[0], 0.0))] + [float(v[0]) for v in levels
                                                             if isinstance(v[0], (int, float))]
        span = (max(xs) - min(xs)) or 1.0
        for i, c in enumerate(spec.controllers):
            pts = []
            for cell in results["cells"]:
                if cell["controller"] != c or cell["trials"] == 0:
                    continue
                if cell["axis"] is None:
                    x = 0.0 if categorical else NEUTRAL.get(axis.keys[0], 0.0)
                elif cell["axis"] == axis.name and cell["level"] in levels:
                    x = levels.index(cell["level"]) + 1.0 if categorical else cell["level"][0]
                else:
                    continue
                if not isinstance(x, (int, float)) or isinstance(x, bool):
                    continue
                pts.append((float(x), cell["success_rate"], *cell["ci95"]))
            if not pts:
                continue
            pts.sort()
            x, y, lo, hi = (np.array(v) for v in zip(*pts))
            dx = 0.012 * span * (i - (len(spec.controllers) - 1) / 2)
            ax.errorbar(x + dx, y, yerr=[y - lo, hi - y], marker=markers[i % len(markers)], capsize=3, label=c)
        ax.set_xlabel(axis.name)
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
    panels[0][0].set_ylabel("success rate (95 % Wilson)")
    panels[0][-1].legend()
    fig.suptitle(f"{spec.experiment}: success rate against disturbance")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------- CLI
def _parse_value(text: str):
    try:
        return json.loads(text)
    except ValueError:
        return text


def _setting(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key.strip(), _parse_value(value)


def _vary(text: str) -> Axis:
    keys, sep, values = text.partition("=")
    if not sep or not keys.strip() or not values.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=V1,V2,... or KEY1+KEY2=A1+B1,A2+B2,..., got {text!r}")
    keys = tuple(k.strip() for k in keys.split("+"))
    levels = []
    for level in values.split(","):
        parts = [_parse_value(p) for p in level.split("+")]
        levels.append(tuple(parts) if len(keys) > 1 else parts[0])
    try:
        return Axis(keys, tuple(levels))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


HELP = """\
Run a grid of closed-loop trials, experiment x controller x disturbance level x seed, on a local process
pool (default) or a Dask cluster (--scheduler), and tabulate success rates with 95 % Wilson intervals.

Each finished trial is written at once to OUT/trials/<name>.json (named by its parameters); running the
same command again resumes: finished trials are skipped. Results: OUT/results.json, OUT/results.md,
OUT/sweep.png (success rate against each axis's disturbance, one line per controller).

The grid, from options or a grid file (--grid, JSON or TOML with the keys experiment, controllers,
settings, fixed, axes = [{keys, values}], seeds, nominal; options given on the command line add to it):
  --vary KEY=V1,V2,...             an axis: KEY takes each value in turn, the rest nominal
  --vary K1+K2=A1+B1,A2+B2         keys varied together (e.g. noise_q+noise_v=1e-3+1e-2,1e-2+1e-1)
  --fixed KEY=VALUE                a disturbance held in every cell
  --set KEY=VALUE                  an experiment setting (e.g. links=2, duration=3, N=10)
Disturbance keys: noise_q, noise_v (sigma, rad / rad/s), delay (sampling periods), mass_scale,
link_mass_scale, payload, damping, friction, and one push: push_force [N] with push_time [s],
push_duration [s], push_direction [x,y,z], push_frame. Cells with noise run --seeds seeds; the others
are deterministic and run once.

Example (swing-up, mass +-10 % and +-20 %, both controllers):
  idmpc sweep --experiment swingup --controllers cgmres,newton --vary mass_scale=0.8,0.9,1.1,1.2
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``sweep`` subcommand."""
    p = subparsers.add_parser("sweep", formatter_class=_Formatter, description=HELP,
                              help="success rates of closed-loop trials over a grid of disturbances")
    p.add_argument("--grid", default=None, metavar="FILE", help="grid file (JSON or .toml)")
    p.add_argument("--experiment", choices=EXPERIMENTS, default=None, help="the experiment (default: swingup)")
    p.add_argument("--controllers", default=None, metavar="C1,C2",
                   help="controllers, comma-separated (default: cgmres)")
    p.add_argument("--set", type=_setting, action="append", default=[], metavar="KEY=VALUE",
                   help="an experiment setting (repeatable)")
    p.add_argument("--fixed", type=_setting, action="append", default=[], metavar="KEY=VALUE",
                   help="a disturbance of every cell (repeatable)")
    p.add_argument("--vary", type=_vary, action="append", default=[], metavar="KEYS=LEVELS",
                   help="an axis of disturbance levels (repeatable)")
    p.add_argument("--seeds", type=_positive_int, default=None, help="seeds per noisy cell (default: 1)")
    p.add_argument("--no-nominal", action="store_true", help="leave out the undisturbed cell")
    p.add_argument("--workers", type=_positive_int, default=None,
                   help="local worker processes (default: all cores; 1 runs serially in this process)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on this Dask scheduler (e.g. tcp://host:8786) instead of the local pool")
    p.add_argument("--out", default="out/sweep", help="output directory (resumed if it holds a sweep)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def spec_from_args(args) -> SweepSpec:
    d = SweepSpec.load(args.grid).to_dict() if args.grid else {}
    if args.experiment:
        d["experiment"] = args.experiment
    if args.controllers:
        d["controllers"] = [c.strip() for c in args.controllers.split(",") if c.strip()]
    d["settings"] = {**d.get("settings", {}), **dict(args.set)}
    d["fixed"] = {**d.get("fixed", {}), **dict(args.fixed)}
    d["axes"] = list(d.get("axes", [])) + [a.to_dict() for a in args.vary]
    if args.seeds:
        d["seeds"] = args.seeds
    if args.no_nominal:
        d["nominal"] = False
    return SweepSpec.from_dict(d)


def run(args) -> int:
    """Run the ``sweep`` subcommand; print the table; exit 0 (2 for a bad grid)."""
    try:
        spec = spec_from_args(args)
    except ValueError as e:
        log.error("bad grid: %s", e)
        return 2
    try:
        results = run_sweep(spec, args.out, workers=args.workers, scheduler=args.scheduler,
                            progress=not args.no_progress)
    except ValueError as e:
        log.error("%s", e)
        return 2
    sys.stdout.write(Path(results["files"]["markdown"]).read_text())
    sys.stdout.write(json.dumps(results["files"], indent=2) + "\n")
    return 0
