"""The swing-up's update with and without the disturbance estimate, interleaved update by update on the
same measured states, replayed from the log of a nominal closed-loop run:

    idmpc swingup --simulator pinocchio --controller newton --out DIR
    .venv/bin/python tools/disturbance_estimate_cost.py DIR/swingup_newton_id_pinocchio.npz [--controller newton]
        [--start K] [--count N]

The controller with the estimate is the closed loop's (``loop_controller`` of the swing-up experiment:
the momentum observer's update, then the solver's with the estimate in its model); the one without is
the bare solver. Each starts from the log's first state and then sees the logged states (the order of
the two alternates from step to step); the observer is told the torque the plant applied in the logged
run (its own controller's differs from it by the estimate, which on replayed states would feed back
into the estimate), so that its estimate is the closed loop's. Prints a JSON line: the median update of
each (ms), their ratio, the median of the paired ratios and the median of the observer's own update (us,
timed on the same states after the replay). The C/GMRES log is ``swingup_cgmres_id_pinocchio.npz``
(``--controller cgmres``).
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
    plain = SwingupSettings(controller=a.controller, simulator="pinocchio")
    robot, _, bare = build(plain)
    _, _, inner = build(dataclasses.replace(plain, disturbance_estimate=True))
    wrapped = loop_controller(inner, robot, dataclasses.replace(plain, disturbance_estimate=True))
    controllers = (bare, wrapped)
    for c in controllers:
        c.init(float(t[0]), Q[0], V[0])
    times: list[list[float]] = [[], []]
    stop = min(a.start + a.count, len(t))
    for k in range(stop):
        wrapped._applied = log.u_applied[k - 1] if k else np.zeros(robot.nv)
        for j in ((0, 1) if k % 2 else (1, 0)):  # alternate which goes first
            t0 = time.perf_counter()
            controllers[j].update(float(t[k]), Q[k], V[k])
            if k >= a.start:
                times[j].append(time.perf_counter() - t0)
    T = np.array(times) * 1e3
    observer = wrapped.observer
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
                      "final_estimate": observer.estimate.tolist()}))


if __name__ == "__main__":
    main()
