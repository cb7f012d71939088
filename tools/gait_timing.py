"""The gait controller's update time on replayed states, and an in-process A/B against a git revision.

The states of a closed-loop ``idmpc gait`` run (its log and the JSON summary beside it, which holds the
run's settings) are replayed into a fresh controller built as the run built it: ``init`` at the first
state, then ``update(t_k, q_k, v_k)`` for every logged update in order, so that the warm starts evolve
as in the run. Only the updates from ``--start`` on are timed. The floor of one iteration
(:func:`idmpc.experiments.floors.newton_update_floor`: N x (t(stage) + mean trials x t(line-search stage))
plus the feet terms' Pinocchio calls)
is timed at one state of the window. Usage, from the repository root::

    PYTHONPATH=src MUJOCO_GL=egl .venv/bin/python -m idmpc.cli gait --duration 4 --out DIR
    PYTHONPATH=src .venv/bin/python tools/gait_timing.py DIR/gait_trot_vx0.3_vy0_w0.npz [--base REV]

With ``--base REV`` the revision's ``src/idmpc`` is extracted as a second package (``idmpc_base``, as
tools/ab_newton.py does) and its controller replays the same states, the two updates of each state
taken in alternating order: it prints both medians, the median of the paired ratios new/base (the
number to read on a loaded machine) and the largest difference between the two controllers' torques.
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def controller_of(pkg: str, settings: dict, q0):
    """The GaitController of ``run_gait`` for the run's settings (``pkg``: idmpc or idmpc_base); a revision
    without ``experiments.gait.gait_controller`` builds it as its run_gait did (a constant command)."""
    exp = importlib.import_module(pkg + ".experiments.gait")
    anymal = importlib.import_module(pkg + ".robot.anymal")
    fields = exp.GaitRunSettings.__dataclass_fields__
    s = exp.GaitRunSettings(**{k: v for k, v in settings.items() if k in fields})
    if hasattr(exp, "gait_controller"):
        return exp.gait_controller(s, anymal.anymal(), q0)
    gait = importlib.import_module(pkg + ".gait")
    stance = s.resolved_stance()
    cycles = max(0, int(math.floor((s.duration - s.t_start) / (s.swing_time + stance))))
    gs = gait.GaitSettings(gait=s.gait, swing_time=s.swing_time, stance_time=stance, step_height=s.step_height,
                           t_start=s.t_start, cycles=cycles)
    weights = {k: w for k, w in (("foot", s.foot_weight), ("joints", s.joint_weight)) if w is not None}
    return gait.GaitController(anymal.anymal(), anymal.FOOT_FRAMES, gs, gait.Command(s.vx, s.vy, s.yaw_rate), q0,
                               anymal.STANDING_JOINTS, s.sampling_period, s.N, s.T, k_v=s.k_v, k_q=s.k_q,
                               touchdown_target=s.touchdown_target, max_lead=s.max_lead, iterations=s.iterations,
                               inequalities=exp.gait_inequalities(s.mu, s.torque_limits),
                               weights=gait.GaitWeights(**weights))


def floor_ms(controller, trials: float) -> float:
    """The floor of one update at the controller's current first node [ms], as the summary of
    ``idmpc gait`` counts it (:func:`idmpc.experiments.floors.newton_update_floor`)."""
    from idmpc.experiments.floors import newton_update_floor
    s = controller.solver
    return newton_update_floor(s, s.X[0, :s.nq], s.X[0, s.nq:], s.A[0], s.F[0], trials=trials)["floor_ms"]


def stats(ms) -> dict:
    ms = np.asarray(ms)
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max())}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log", help="the .npz log of an `idmpc gait` run (its JSON summary beside it)")
    p.add_argument("--base", help="git revision to compare the working tree with (in-process A/B)")
    p.add_argument("--start", type=int, default=200, help="first timed update (default: 200, t = 0.5 s)")
    p.add_argument("--count", type=int, default=1000, help="timed updates (default: 1000)")
    a = p.parse_args(argv)
    if a.base and "numba" not in sys.modules:
        # both versions' kernels compiled in this process: a kernel loaded from numba's on-disk cache may
        # round differently from the same kernel compiled afresh, which the torque comparison would show
        os.environ["NUMBA_CACHE_DIR"] = tempfile.mkdtemp(prefix="gait_timing_numba_")
    from idmpc.closedloop import Log
    log = Log.load(a.log)
    settings = json.loads(Path(a.log).with_suffix(".json").read_text())["settings"]
    t, Q, V, U = log.t, log.q, log.v, log.u
    end = min(a.start + a.count, len(t))
    tmp = None
    names = ["new"]
    if a.base:
        from ab_newton import extract
        tmp = tempfile.TemporaryDirectory()
        extract(a.base, Path(tmp.name))
        sys.path.insert(0, tmp.name)
        names = ["base", "new"]
    cs = {n: controller_of("idmpc_base" if n == "base" else "idmpc", settings, Q[0]) for n in names}
    for c in cs.values():
        c.init(float(t[0]), Q[0], V[0])
    times = {n: [] for n in names}
    u = {n: np.empty_like(U[:end]) for n in names}
    trials = []
    clock = time.perf_counter
    for k in range(end):
        order = names if k % 2 else names[::-1]  # alternate which goes first
        for n in order:
            t0 = clock()
            u[n][k] = cs[n].update(float(t[k]), Q[k], V[k])
            dt = clock() - t0
            if k >= a.start:
                times[n].append(dt * 1e3)
        if k >= a.start:
            trials.append(cs["new"].info.trials)
    out = {"log": str(a.log), "updates": [a.start, end], "settings": {k: settings[k] for k in ("gait", "vx", "N", "T")}}
    fl = floor_ms(cs["new"], float(np.mean(trials)))
    out["floor_ms"] = fl
    for n in names:
        out[n] = {**stats(times[n]), "over_floor": float(np.median(times[n]) / fl)}
    out["max_torque_difference_to_log"] = float(np.abs(u["new"] - U[:end]).max())
    if a.base:
        out["base_rev"] = a.base
        out["paired_median_ratio_new_over_base"] = float(np.median(np.array(times["new"]) / np.array(times["base"])))
        out["max_torque_difference_new_base"] = float(np.abs(u["new"] - u["base"]).max())
        tmp.cleanup()
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
