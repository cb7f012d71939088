"""In-process A/B of the Newton/Riccati update on ANYmal: a git revision against the working tree.

This machine's speed drifts by up to 1.8x over minutes (BENCHMARKS.md), so two runs at different times
cannot compare a change of a few percent. Here both versions run in one process, on the same states,
their updates interleaved and paired:

1. the revision's ``src/idmpc`` is extracted (``git archive``) as a second package, ``idmpc_base``;
2. a closed-loop run of the working tree's controller (MuJoCo, default settings) captures every 10th
   update's warm start (t_prev, t, x̂, X, A, F);
3. each version's controller replays every captured update from that warm start, alternating the order,
   ``--reps`` times.

It prints the median update time of each and the median of the paired ratios new/base (the number to
read), and the largest difference between the two versions' torques. Usage, from the repository root::

    .venv/bin/python tools/ab_newton.py --base f315c2c

With ``--in-loop`` the two controllers take turns in one closed loop instead (MuJoCo, default settings):
blocks of 100 updates each, handing the warm start over at every turn; each block's median (past its
first 10 updates) of the working tree's is compared with the mean of its two neighbours'.

Both in-process modes hold the two controllers in one process, which favours the version with the smaller
memory footprint: in the fifth session a set of changes measured 0.90 in replays and 0.92 in turns, but
0.975 and 1.008 in alternating full runs. ``--runs K`` is that measure, the one to trust for a claim:
K pairs of full ``idmpc anymal --controller newton --duration D`` runs (D = ``--duration``, default 3 s
here too), the revision's (extracted as ``idmpc`` on its own path) and the working tree's alternating,
each in its own process; it prints each run's median update time and floor ratio, and the median of
the pairs' ratios. About 20 s per pair at 3 s.
"""

from __future__ import annotations

import argparse
import importlib
import io
import json
import os
import re
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def archive(rev: str, into: Path) -> Path:
    """The revision's src/idmpc extracted into ``into``; returns its src folder (``into / "src"``)."""
    data = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "src/idmpc"], check=True,
                          capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(into, filter="data")
    return into / "src"


def extract(rev: str, into: Path) -> None:
    """The revision's src/idmpc as the package ``idmpc_base`` in ``into`` (its absolute imports renamed)."""
    archive(rev, into)
    pkg = into / "idmpc_base"
    (into / "src" / "idmpc").rename(pkg)
    for f in pkg.rglob("*.py"):
        text = f.read_text()
        new = re.sub(r"\b(from|import) idmpc\.", r"\1 idmpc_base.", text)
        if new != text:
            f.write_text(new)


def capture(duration: float, every: int = 10):
    """Warm starts of a closed-loop run of the working tree's controller: (q0, [(t_prev, t, q, v, X, A, F)])."""
    from idmpc.closedloop import simulate
    from idmpc.closedloop.mujoco_anymal import anymal_plant
    from idmpc.experiments.anymal import AnymalSettings, build, initial_state
    from idmpc.robot import anymal
    robot = anymal()
    plant = anymal_plant(robot)
    s = AnymalSettings(controller="newton", duration=duration)
    q0, v0 = initial_state(plant, robot, s.settle)
    controller = build(s, q0, robot)[3]
    snaps = []
    update = controller.update

    def recording(t, q, v):
        if round(t / s.sampling_period) % every == 0:
            c = controller
            snaps.append((c.t, t, q.copy(), v.copy(), c.X.copy(), c.A.copy(), c.F.copy()))
        return update(t, q, v)
    controller.update = recording
    simulate(plant, controller, q0, v0, s.duration, s.sampling_period)
    plant.close()
    return q0, snaps


def controller_of(pkg: str, q0):
    exp = importlib.import_module(pkg + ".experiments.anymal")
    robot = importlib.import_module(pkg + ".robot").anymal()
    c = exp.build(exp.AnymalSettings(controller="newton"), q0, robot)[3]
    c.init(0.0, q0, np.zeros(robot.nv))
    return c


def in_loop(duration: float, block: int = 100, skip: int = 10) -> list:
    """The two controllers in one closed loop, taking turns (see the module docstring): the median update
    time of each block of ``block`` updates past its first ``skip``, as [(version, median s)]."""
    from idmpc.closedloop import simulate
    from idmpc.closedloop.mujoco_anymal import anymal_plant
    from idmpc.experiments.anymal import AnymalSettings, build, initial_state
    from idmpc.robot import anymal
    robot = anymal()
    plant = anymal_plant(robot)
    s = AnymalSettings(controller="newton", duration=duration)
    q0, v0 = initial_state(plant, robot, s.settle)
    new = build(s, q0, robot)[3]
    base = controller_of("idmpc_base", q0)
    base.init(0.0, q0, v0)
    cs = {"base": (base, base.update), "new": (new, new.update)}
    blocks, times = [], []
    clock = time.perf_counter
    state = {"k": 0, "active": "new"}

    def taking_turns(t, q, v):
        k = state["k"]
        state["k"] += 1
        if k and k % block == 0:  # hand over the warm start
            blocks.append((state["active"], float(np.median(times[skip:]))))
            times.clear()
            prev = cs[state["active"]][0]
            state["active"] = "base" if state["active"] == "new" else "new"
            c = cs[state["active"]][0]
            c.t, c.X, c.A, c.F = prev.t, prev.X.copy(), prev.A.copy(), prev.F.copy()
            c._ref_cache = None
        update = cs[state["active"]][1]
        t0 = clock()
        u = update(t, q, v)
        times.append(clock() - t0)
        return u
    new.update = taking_turns
    simulate(plant, new, q0, v0, s.duration, s.sampling_period)
    plant.close()
    return blocks[1:]  # past the start-up


def full_runs(rev_src: Path, pairs: int, duration: float) -> dict:
    """``pairs`` alternating pairs of full ANYmal runs (revision at ``rev_src``, working tree): per run
    (median update s, median update / floor)."""
    out = {"base": [], "new": []}
    for _ in range(pairs):
        for name, src in (("base", rev_src), ("new", ROOT / "src")):
            with tempfile.TemporaryDirectory() as d:
                code = "import sys; from idmpc.cli import main; sys.exit(main())"
                env = {**os.environ, "PYTHONPATH": str(src)}
                subprocess.run([sys.executable, "-c", code, "anymal", "--controller", "newton", "--duration",
                                str(duration), "--out", d, "--no-progress"], env=env, check=False,
                               capture_output=True)
                summary = json.loads((Path(d) / "anymal_default_newton.json").read_text())
            out[name].append((summary["update_time_ms"]["median"] * 1e-3,
                              summary["timing"]["median_update_over_floor"]))
            print(name, f"{out[name][-1][0] * 1e3:.3f} ms", f"{out[name][-1][1]:.2f}x", file=sys.stderr)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", required=True, help="git revision to compare the working tree with")
    p.add_argument("--duration", type=float, default=3.0, help="closed-loop run that captures the states [s]")
    p.add_argument("--reps", type=int, default=3, help="replays of every captured state per version")
    p.add_argument("--in-loop", action="store_true", help="both controllers in one closed loop instead of replays")
    p.add_argument("--runs", type=int, default=0, metavar="K", help="K pairs of alternating full runs instead")
    args = p.parse_args(argv)
    if args.runs:
        with tempfile.TemporaryDirectory() as tmp:
            runs = full_runs(archive(args.base, Path(tmp)), args.runs, args.duration)
        b, n = np.array(runs["base"]), np.array(runs["new"])
        print(json.dumps({"base": args.base, "mode": "full runs", "pairs": args.runs, "duration_s": args.duration,
                          "base_median_ms": float(np.median(b[:, 0]) * 1e3),
                          "new_median_ms": float(np.median(n[:, 0]) * 1e3),
                          "base_floor_ratio_median": float(np.median(b[:, 1])),
                          "new_floor_ratio_median": float(np.median(n[:, 1])),
                          "paired_median_ratio_new_over_base": float(np.median(n[:, 0] / b[:, 0]))}, indent=1))
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        extract(args.base, Path(tmp))
        sys.path.insert(0, tmp)
        if args.in_loop:
            blocks = in_loop(args.duration)
            # each block of the working tree's against the mean of its neighbours (the revision's)
            ratios = [blocks[j][1] / (0.5 * (blocks[j - 1][1] + blocks[j + 1][1]))
                      for j in range(1, len(blocks) - 1) if blocks[j][0] == "new"]
            med = {v: float(np.median([m for name, m in blocks if name == v]) * 1e6) for v in ("base", "new")}
            print(json.dumps({"base": args.base, "mode": "in-loop", "blocks": len(blocks),
                              "base_median_us": med["base"], "new_median_us": med["new"],
                              "paired_median_ratio_new_over_base": float(np.median(ratios))}, indent=1))
            return 0
        q0, snaps = capture(args.duration)
        snaps = snaps[20:]  # past the start-up
        cs = {"base": controller_of("idmpc_base", q0), "new": controller_of("idmpc", q0)}
        times = {k: [] for k in cs}
        clock = time.perf_counter
        for r in range(args.reps + 1):  # the first pass warms up (numba's compilation of the copy included)
            for j, (tp, t, q, v, X, A, F) in enumerate(snaps):
                for k in (("base", "new") if (j + r) % 2 else ("new", "base")):
                    c = cs[k]
                    c.t, c.X, c.A, c.F = tp, X.copy(), A.copy(), F.copy()
                    c._ref_cache = None
                    t0 = clock()
                    c.update(t, q, v)
                    if r:
                        times[k].append(clock() - t0)
        b, n = np.array(times["base"]), np.array(times["new"])
        print(json.dumps({"base": args.base, "updates": len(b), "base_median_us": float(np.median(b) * 1e6),
                          "new_median_us": float(np.median(n) * 1e6),
                          "paired_median_ratio_new_over_base": float(np.median(n / b)),
                          "last_torque_difference": float(np.abs(cs["base"].u - cs["new"].u).max())}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
