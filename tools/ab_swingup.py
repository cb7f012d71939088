"""In-process A/B of the swing-up update on a log's states: a git revision against the working tree.

Both versions' controllers (the revision's ``src/idmpc`` extracted as ``idmpc_base``, as tools/ab_newton.py
does) start from the log's first state and then see its logged states, their updates interleaved (the
order alternating) and paired. Prints the median update of each (ms), the median of the paired ratios
new/base (the number to read) and the largest difference of their torques::

    idmpc swingup --simulator pinocchio --controller newton --out DIR
    .venv/bin/python tools/ab_swingup.py DIR/swingup_newton_id_pinocchio.npz --base 1ac25dc [--controller newton]
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ab_newton import extract  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", help="the .npz log of a swing-up run")
    ap.add_argument("--base", required=True, help="git revision to compare the working tree with")
    ap.add_argument("--controller", choices=("newton", "cgmres"), default="newton")
    ap.add_argument("--count", type=int, default=6000, help="replayed steps (default: 6000)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        extract(a.base, Path(d))
        sys.path.insert(0, d)
        from idmpc.closedloop import Log
        log = Log.load(a.log)
        controllers = []
        for pkg in ("idmpc_base", "idmpc"):
            sw = importlib.import_module(pkg + ".experiments.swingup")
            c = sw.build(sw.SwingupSettings(controller=a.controller, simulator="pinocchio"))[2]
            c.init(float(log.t[0]), log.q[0], log.v[0])
            controllers.append(c)
        n = min(a.count, len(log.t))
        T, du = np.zeros((2, n)), 0.0
        for k in range(n):
            u = [None, None]
            for j in ((0, 1) if k % 2 else (1, 0)):
                t0 = time.perf_counter()
                u[j] = controllers[j].update(float(log.t[k]), log.q[k], log.v[k])
                T[j, k] = time.perf_counter() - t0
            du = max(du, float(np.abs(u[0] - u[1]).max()))
    print(json.dumps({"controller": a.controller, "base_rev": a.base, "steps": n,
                      "base_median_ms": float(np.median(T[0]) * 1e3), "new_median_ms": float(np.median(T[1]) * 1e3),
                      "paired_median_ratio_new_over_base": float(np.median(T[1] / T[0])),
                      "max_torque_difference": du}))


if __name__ == "__main__":
    main()
