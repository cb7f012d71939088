"""Alternating full runs of a git revision and the working tree: the speed check of a refactoring.

For each benchmark below, K pairs of runs, the revision's and the working tree's alternating, each in its
own process (the revision's ``src`` extracted by ``git archive`` and put first on ``PYTHONPATH``). It
prints every run's median and its ratio to a Pinocchio call timed in the same run (the stage's call; in
the benchmark's cells, the C/GMRES floor), and, per benchmark, the median over the pairs of the ratios
new / base of both (the second is the one that the machine's phases, which move a run's median by up to
1.8x within minutes, leave alone)::

    .venv/bin/python tools/ab_runs.py --base 1ac25dc --runs 3

Benchmarks (their JSON summaries' medians): the swing-up update under C/GMRES and under Newton
(``idmpc swingup --simulator pinocchio``), ``idmpc bench --joints 4,32`` (the ID and FD medians of
every cell), and the ANYmal Newton update (``idmpc anymal --controller newton --duration 3``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CLI = "import sys; from idmpc.cli import main; sys.exit(main())"


def _swingup(controller):
    def run(out):
        return ["swingup", "--simulator", "pinocchio", "--controller", controller, "--out", out, "--no-progress"], \
            lambda d: _with_floor(json.loads(next(Path(d).glob("*.json")).read_text()),
                                  lambda s: s["stage_call_us"] * 1e-3)
    return run


def _with_floor(summary: dict, stage_ms) -> dict:
    """The run's median update [ms] and its ratio to the stage's Pinocchio call timed in the same run
    (``stage_ms`` of the summary: the same call in every revision, where the floors' definitions changed;
    the machine's phase moves both alike, so the ratio compares runs taken minutes apart)."""
    update = summary["update_time_ms"]["median"]
    return {"update": update, "update / stage call": update / stage_ms(summary)}


def _bench(out):
    def read(d):
        cells = json.loads((Path(d) / "bench.json").read_text())["cells"]
        out = {}
        for c in cells:
            for k in ("id", "fd"):
                cell = f"{k} nJ={c['n_joints']} nP={c['n_passive']}"
                out[cell] = c[f"{k}_median_ms"]
                out[f"{cell} / floor"] = c[f"{k}_median_ms"] / c[f"{k}_floor_ms"]
        return out
    return ["bench", "--joints", "4,32", "--out", out, "--no-progress"], read


def _anymal(out):
    return ["anymal", "--controller", "newton", "--duration", "3", "--out", out, "--no-progress"], \
        lambda d: _with_floor(json.loads((Path(d) / "anymal_default_newton.json").read_text()),
                              lambda s: s["timing"]["stage_pinocchio_us"] * 1e-3)


BENCHMARKS = {"swingup cgmres": _swingup("cgmres"), "swingup newton": _swingup("newton"), "bench": _bench,
              "anymal newton": _anymal}


def archive(rev: str, into: Path) -> Path:
    """The revision's ``src`` directory, extracted under ``into``."""
    tar = into / "src.tar"
    subprocess.run(["git", "-C", str(ROOT), "archive", "-o", str(tar), rev, "src"], check=True)
    with tarfile.open(tar) as t:
        t.extractall(into, filter="data")
    return into / "src"


def run_once(name: str, src: Path) -> dict:
    with tempfile.TemporaryDirectory() as d:
        args, read = BENCHMARKS[name](d)
        env = {**os.environ, "PYTHONPATH": str(src)}
        subprocess.run([sys.executable, "-c", CLI, *args], env=env, check=False, capture_output=True)
        return read(d)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", required=True, help="git revision to compare the working tree with")
    p.add_argument("--runs", type=int, default=3, metavar="K", help="pairs of alternating runs per benchmark")
    p.add_argument("--only", default=None, help="comma-separated benchmark names (default: all)")
    args = p.parse_args(argv)
    names = args.only.split(",") if args.only else list(BENCHMARKS)
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        p.error(f"unknown benchmark(s) {unknown}; known: {list(BENCHMARKS)}")
    result = {}
    with tempfile.TemporaryDirectory() as tmp:
        base_src = archive(args.base, Path(tmp))
        for name in names:
            pairs = []
            for k in range(args.runs):
                order = (("base", base_src), ("new", ROOT / "src"))
                got = {v: run_once(name, src) for v, src in (order if k % 2 == 0 else order[::-1])}
                pairs.append(got)
                print(name, k, json.dumps(got), file=sys.stderr, flush=True)
            for key in pairs[0]["base"]:
                b = np.array([pr["base"][key] for pr in pairs])
                n = np.array([pr["new"][key] for pr in pairs])
                result[f"{name}: {key}"] = {"base_median": float(np.median(b)), "new_median": float(np.median(n)),
                                            "ratio_new_over_base": float(np.median(n / b))}
    print(json.dumps({"base": args.base, "runs": args.runs, "results": result}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
