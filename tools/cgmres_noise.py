"""Swing-up under measurement noise, one seeded run per seed: the plant's measured state gets
Gaussian noise (sigma_q on q, sigma_v on v), ``simulate``'s measurement-noise disturbance.

    PYTHONPATH=src python tools/cgmres_noise.py --seeds 0-19 --controller cgmres --sigma-q 1e-3 --sigma-v 1e-2

Prints one line per seed (success by the swing-up summary's criterion, failure time, final errors,
max |F|, update-time statistics, how often C/GMRES's re-convergence safeguard ran) and a summary;
with --json, writes the per-seed summaries. --cgmres '{"warm_start": "previous"}' runs the
unscaled warm start for comparison; --sigma-q 0 --sigma-v 0 the nominal run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from idmpc.closedloop import ClosedLoopError, simulate
from idmpc.closedloop.disturbances import Disturbances
from idmpc.experiments.swingup import SwingupSettings, build, make_plant, summarize


def run(seed, sigma_q, sigma_v, duration=10.0, controller="cgmres", settings_kwargs=None, cgmres_kwargs=None,
        simulator="pinocchio"):
    s = SwingupSettings(simulator=simulator, controller=controller, duration=duration)
    robot, problem, ctrl = build(s)
    if cgmres_kwargs:
        from dataclasses import replace
        ctrl.settings = replace(ctrl.settings, **cgmres_kwargs)
    plant = make_plant(robot, s)
    noise = Disturbances(noise_q=sigma_q, noise_v=sigma_v, seed=seed)
    q0, v0 = s.initial_state()
    triggered = []  # (update index, Newton iterations) where the safeguard re-converged
    inner = ctrl.update

    def update(t, q, v):
        u = inner(t, q, v)
        if getattr(ctrl.info, "reconverge_iterations", 0):
            triggered.append((ctrl.n_updates - 1, ctrl.info.reconverge_iterations))
        return u

    ctrl.update = update
    failure = None
    try:
        log = simulate(plant, ctrl, q0, v0, s.duration, s.sampling_period, disturbances=noise)
    except ClosedLoopError as e:
        failure, log = str(e), e.log
    summary = summarize(log, s, robot, failure)
    summary["seed"] = seed
    summary["extra"] = {k: getattr(ctrl, k) for k in ("n_reconvergences",) if hasattr(ctrl, k)}
    if triggered:
        idx = [i for i, _ in triggered if i < len(log)]
        summary["extra"]["safeguard_ms"] = [round(float(log.update_time[i]) * 1e3, 2) for i in idx]
        summary["extra"]["safeguard_newton_iterations"] = [n for _, n in triggered]
    if hasattr(plant, "close"):
        plant.close()
    return summary, log


def _seeds(text):
    out = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="0")
    p.add_argument("--sigma-q", type=float, default=1e-3)
    p.add_argument("--sigma-v", type=float, default=1e-2)
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--controller", default="cgmres")
    p.add_argument("--simulator", default="pinocchio")
    p.add_argument("--cgmres", default="{}", help="C/GMRES settings overrides, JSON")
    p.add_argument("--json")
    a = p.parse_args(argv)
    rows, times = [], []
    for seed in _seeds(a.seeds):
        t0 = time.time()
        summ, log = run(seed, a.sigma_q, a.sigma_v, a.duration, a.controller,
                        cgmres_kwargs=json.loads(a.cgmres), simulator=a.simulator)
        ut = summ["update_time_ms"]
        times.append(log.update_time)
        fail_t = f"{log.t[-1]:.3f}" if summ["failure"] else "-"
        print(f"seed {seed:3d}  success {summ['success']!s:5}  failed_at {fail_t:>7}  "
              f"final_q {summ['final_config_error']:.4f}  final_v {summ['final_velocity']:.4f}  "
              f"|F| max {summ['optimality_error']['max']:.3e}  "
              f"upd ms med {ut['median']:.3f} p99 {ut['p99']:.3f} max {ut['max']:.3f}  {summ['extra']}  "
              f"({time.time() - t0:.0f} s)", flush=True)
        rows.append(summ)
    allt = np.concatenate(times) * 1e3
    ok = sum(r["success"] for r in rows)
    fired = sum(r["extra"].get("n_reconvergences", 0) for r in rows)
    print(f"{ok}/{len(rows)} succeeded; update time over all runs: median {np.median(allt):.3f} ms, "
          f"p99 {np.percentile(allt, 99):.3f} ms, max {allt.max():.3f} ms; the safeguard ran at {fired} of "
          f"{len(allt)} updates")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, default=str, indent=1)
    return 0 if ok == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
