"""ANYmal's Newton update with and without the limits (FrictionCone(mu) on the feet and the URDF's
TorqueLimits), the two controllers interleaved update by update on the same measured states, replayed
from the log of a closed-loop run with the limits:

    idmpc anymal --controller newton --mu 0.5 --torque-limits urdf --out DIR
    .venv/bin/python tools/limits_speedup.py DIR/anymal_default_newton.npz [--start K] [--count N]

Prints a JSON line: the median update of each (ms) and their ratio, with and over without.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import numpy as np

from idmpc.closedloop import Log
from idmpc.experiments.anymal import AnymalSettings, build_problem
from idmpc.problem.inequalities import FrictionCone, TorqueLimits
from idmpc.robot.anymal import anymal
from idmpc.solver.newton import NewtonRiccati, NewtonSettings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", help="the .npz log of the constrained run")
    ap.add_argument("--start", type=int, default=800, help="first replayed step (default: 800, t = 2 s)")
    ap.add_argument("--count", type=int, default=2000, help="replayed steps (default: 2000)")
    ap.add_argument("--mu", type=float, default=0.5)
    a = ap.parse_args()
    log = Log.load(a.log)
    t, Q, V = log.t, log.q, log.v
    robot = anymal()
    settings = AnymalSettings(controller="newton")
    base, _ = build_problem(settings, robot, Q[0])
    limited = dataclasses.replace(base, inequalities=[FrictionCone(a.mu), TorqueLimits()])
    solvers = [NewtonRiccati(p, NewtonSettings(sampling_period=settings.sampling_period)) for p in (base, limited)]
    for s in solvers:
        s.init(float(t[0]), Q[0], V[0])
    times = [[], []]
    for k in range(a.start, min(a.start + a.count, len(t))):
        for j in ((0, 1) if k % 2 else (1, 0)):  # alternate which goes first
            t0 = time.perf_counter()
            solvers[j].update(float(t[k]), Q[k], V[k])
            times[j].append(time.perf_counter() - t0)
    T = np.array(times) * 1e3
    print(json.dumps({"steps": [a.start, a.start + T.shape[1]], "median_ms_without": float(np.median(T[0])),
                      "median_ms_with": float(np.median(T[1])), "ratio_of_medians": float(np.median(T[1]) /
                                                                                      np.median(T[0])),
                      "median_of_paired_ratios": float(np.median(T[1] / T[0]))}))


if __name__ == "__main__":
    main()
