"""The cost of the inequality rows on ANYmal's horizon against the stage model's linearisation.

ANYmal with its four point contacts, N = 20 (the experiment's horizon), at one set of random stages:
``StageModel.linearize`` (u, Psi and their Jacobians) and ``StageInequalities.linearize`` (g and G_z)
with the URDF torque limits and a friction cone (mu = 0.5), the 4-facet pyramid or the exact cone,
the three timed interleaved, ``--reps`` rounds; prints the medians in microseconds. Usage, from the
repository root::

    PYTHONPATH=src .venv/bin/python tools/stage_inequalities_timing.py --reps 300
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pinocchio as pin

from idmpc.problem import Cost, FrictionCone, Horizon, PointContact, Problem, TorqueLimits
from idmpc.robot import library
from idmpc.stage import StageInequalities, StageModel

FEET = ("LF_FOOT", "LH_FOOT", "RF_FOOT", "RH_FOOT")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--reps", type=int, default=300, help="interleaved rounds (default: 300)")
    ap.add_argument("-N", type=int, default=20, help="stages (default: 20)")
    args = ap.parse_args()
    robot = library.load("anymal")
    N = args.N
    rng = np.random.default_rng(0)
    Q = np.array([pin.neutral(robot.model) for _ in range(N)])
    V, A = rng.standard_normal((N, robot.nv)), rng.standard_normal((N, robot.nv))
    F = rng.standard_normal((N, 12)) + np.tile([0.0, 0.0, 100.0], 4)
    t = np.zeros(N)
    stages, ineqs = None, {}
    for cone in ("pyramid", "exact"):
        p = Problem(robot, Cost().velocity(0.1), Cost(terminal=True).velocity(0.1), Horizon(N=N, Tf=0.5),
                    contacts=[PointContact(f) for f in FEET],
                    inequalities=[TorqueLimits(), FrictionCone(0.5, cone=cone)])
        if stages is None:
            stages = StageModel(p, N)
            stages.targets.fix(Q[0])
        ineqs[cone] = (StageInequalities(p, N), p.n_inequalities)
    U, _psi, Ju, _Jpsi = stages.linearize(Q, V, A, F)
    calls = {"StageModel.linearize": lambda: stages.linearize(Q, V, A, F)}
    for cone, (si, _m) in ineqs.items():
        calls[f"StageInequalities.linearize ({cone})"] = lambda si=si: si.linearize(t, Q, V, A, U, F, Ju)
    times = {k: [] for k in calls}
    for k, f in calls.items():
        f()
    for _ in range(args.reps):
        for k, f in calls.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    print(f"ANYmal, N = {N}, {args.reps} interleaved rounds; rows per stage: "
          + ", ".join(f"{c} {m}" for c, (_si, m) in ineqs.items()))
    for k, ts in times.items():
        print(f"  {k}: {1e6 * np.median(ts):.0f} us (median)")


if __name__ == "__main__":
    main()
