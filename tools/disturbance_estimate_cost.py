"""The swing-up's update with and without the disturbance estimate, toggled update by update in one
controller, on the measured states of a nominal closed-loop run's log:

    idmpc swingup --simulator pinocchio --controller newton --out DIR
    .venv/bin/python tools/disturbance_estimate_cost.py DIR/swingup_newton_id_pinocchio.npz [--controller newton]
        [--start K] [--count N]

One solver, started from the log's first state, sees every logged state once; the updates alternate
between the closed loop's with the estimate (``loop_controller`` of the swing-up experiment: the momentum
observer's update, ``set_disturbance`` of its estimate, then the solver's update, all timed) and the bare
solver's (its model's disturbance set to None before the timer starts, so that only the solver's own
update is timed, as in a run without the estimate). Both kinds thus share the warm start and the memory
of one controller: two controllers in one process (one with, one without) put twice the buffers in the
caches and favour whichever touches less memory, which biased an earlier version of this tool (about
+10 % where one controller measures about +3 %). The observer sees every state (on the bare updates
outside the timer), told the torque the plant applied in the logged run (its own controller's differs
from it by the estimate, which on replayed states would feed back into the estimate), so its estimate
is the closed loop's. In a nominal run the estimate stays near zero, so the alternation does not move
the solution. Prints a JSON line: the median update of each kind (ms), their ratio, the median of the
ratios of consecutive pairs, and the median of the observer's own update (us, timed on the same states
after the replay). The C/GMRES log is ``swingup_cgmres_id_pinocchio.npz`` (``--controller cgmres``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from idmpc.closedloop import Log
from idmpc.experiments.swingup import SwingupSettings, build, loop_controller


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", help="the .npz log of a nominal swing-up run")
    ap.add_argument("--controller", choices=("newton", "cgmres"), default="newton")
    ap.add_argument("--start", type=int, default=0, help="first timed step (default: 0; every step is replayed)")
    ap.add_argument("--count", type=int, default=10000, help="timed steps (default: 10000)")
    a = ap.parse_args()
    log = Log.load(a.log)
    t, Q, V = log.t, log.q, log.v
    settings = SwingupSettings(controller=a.controller, simulator="pinocchio", disturbance_estimate=True)
    robot, _, solver = build(settings)
    wrapped = loop_controller(solver, robot, settings)
    observer = wrapped.observer
    wrapped.init(float(t[0]), Q[0], V[0])
    times: list[list[float]] = [[], []]  # without, with
    stop = min(a.start + a.count, len(t))
    for k in range(stop):
        applied = log.u_applied[k - 1] if k else np.zeros(robot.nv)
        with_estimate = k % 2 == 1
        if with_estimate:
            wrapped._applied = applied
            t0 = time.perf_counter()
            wrapped.update(float(t[k]), Q[k], V[k])
        else:
            observer.update(Q[k], V[k], applied)  # keeps the observer on every state
            solver.set_disturbance(None)
            t0 = time.perf_counter()
            solver.update(float(t[k]), Q[k], V[k])
        if k >= a.start:
            times[with_estimate].append(time.perf_counter() - t0)
    n = min(len(times[0]), len(times[1]))
    T = np.array([times[0][:n], times[1][:n]]) * 1e3
    estimate = observer.estimate.tolist()
    observer.reset()
    obs = []
    tau = np.zeros(robot.nv)
    for k in range(a.start, stop):
        t0 = time.perf_counter()
        observer.update(Q[k], V[k], tau)
        obs.append(time.perf_counter() - t0)
        tau = log.u_applied[k]
    print(json.dumps({"controller": a.controller, "steps": [a.start, stop],
                      "median_ms_without": float(np.median(T[0])), "median_ms_with": float(np.median(T[1])),
                      "ratio_of_medians": float(np.median(T[1]) / np.median(T[0])),
                      "median_of_paired_ratios": float(np.median(T[1] / T[0])),
                      "observer_update_us_median": float(np.median(obs) * 1e6),
                      "final_estimate": estimate}))


if __name__ == "__main__":
    main()
