"""The wall time of one swing-up sweep run serially and on the process pool, and their ratio.

Runs the same sweep twice, each as its own ``idmpc sweep`` process into a fresh
directory (interpreter start, imports and every worker's start included): first
with ``--workers 1`` (every trial in that process), then with ``--workers W``
(default: the number of cores). The sweep: ``--trials`` seeds of one noisy cell
(Newton, sigma_q = 1e-3 rad, sigma_v = 1e-2 rad/s, under which it swings up), so
every trial is the same work. Prints both wall times, the ratio, the load
averages before and after each run (the ratio means little on a loaded machine)
and the sum of the trials' own wall times::

    .venv/bin/python tools/sweep_speedup.py               # 40 trials of the default 10 s swing-up
    .venv/bin/python tools/sweep_speedup.py --duration 1  # the same trials, 1 s each
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CLI = "import sys; from idmpc.cli import main; sys.exit(main())"


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3]) if Path("/proc/loadavg").is_file() else "n/a"


def _sweep(workers: int, trials: int, duration: float | None, out: Path) -> dict:
    args = ["sweep", "--controllers", "newton", "--vary", "noise_q+noise_v=1e-3+1e-2", "--no-nominal",
            "--seeds", str(trials), "--workers", str(workers), "--out", str(out), "--no-progress"]
    if duration is not None:
        args += ["--set", f"duration={duration:g}"]
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src"), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    before = _load()
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", CLI, *args], env=env, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    records = [json.loads(p.read_text()) for p in (out / "trials").glob("*.json")]
    if len(records) != trials:
        raise SystemExit(f"{out}: {len(records)} trial records, expected {trials}")
    return {"workers": workers, "wall_s": wall, "trial_wall_sum_s": sum(r["wall_time_s"] for r in records),
            "successes": sum(bool(r["success"]) for r in records), "load_before": before, "load_after": _load(),
            "command": "idmpc " + " ".join(args)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--trials", type=int, default=40, help="trials of the sweep")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes of the pool run")
    p.add_argument("--duration", type=float, default=None, help="simulated seconds per trial (default: 10)")
    a = p.parse_args()
    if a.trials < 1 or a.workers < 2:
        p.error("--trials must be >= 1 and --workers >= 2")
    with tempfile.TemporaryDirectory(prefix="sweep_speedup-") as tmp:
        runs = [_sweep(w, a.trials, a.duration, Path(tmp) / f"w{w}") for w in (1, a.workers)]
    for r in runs:
        print(f"workers {r['workers']}: {r['wall_s']:.1f} s wall (trials' own wall times sum to "
              f"{r['trial_wall_sum_s']:.1f} s), {r['successes']}/{a.trials} succeeded, load {r['load_before']} -> "
              f"{r['load_after']}\n  {r['command']}")
    print(f"serial / pool: {runs[0]['wall_s'] / runs[1]['wall_s']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
