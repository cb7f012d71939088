"""Where the compiled SQP step's time goes: truncated variants of ``sqp_step`` timed on ANYmal's KKT blocks.

py-spy and line_profiler see :func:`idmpc.solver._newton_kernel.sqp_step` as one line. This tool
times prefixes of it instead. From the package's kernel source it builds variants that stop at
successive marks: in the backward sweep over the stages, each variant skips the rest of every
stage's body from its mark on (``continue``); after the sweep, each variant returns at its mark
(before the rollout, before the costates). With ``--part null-space`` the marks are inside the
stage's null-space elimination (``_null_space`` returns there) instead. The difference between
two consecutive variants of the same kind is the time of the section between their marks, over the N
stages (the last section of a kind ends with the whole step).

The blocks come from a short closed-loop run of ANYmal with the Newton controller (MuJoCo,
default settings, one block every 25 updates). All the variants run interleaved on the same
blocks, in one process, ``--reps`` times; the workspace is shared and first filled by the whole
step, so that a truncated variant reads valid (if stale) indices. Usage, from the repository root::

    .venv/bin/python tools/sqp_sections.py [--part loop|null-space] [--reps 40]

It prints JSON: per measurement (``--runs`` of them) the whole step's median time and each section's
(us). The sections are not independent (a truncated sweep leaves later sections' inputs stale, and
the caches differ): read differences of a few us as noise, and the spread between the runs.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
KERNEL = ROOT / "src" / "idmpc" / "solver" / "_newton_kernel.py"

#: (name of the section that starts here, mark, statement inserted before it)
LOOP = [
    ("null space and Z^T Z", "        # ---- null space of C_w", "continue"),
    ("KKT residual (least-squares costates)", "        # ---- KKT residual of the iterate", "continue"),
    ("condensation (factor rows, gradient)", "        # ---- condensation: the factor rows", "continue"),
    ("condensed dynamics, P (d + B kc)", "        # ---- condensed dynamics:", "continue"),
    ("Riccati products (P Ap, Qsx, Pvv Za, Qss)", "        # ---- Riccati\n", "continue"),
    ("gradient q, Yc, Cholesky of Qss, solve", "        for b in range(nx):\n            qx[b] = dt * gcx[b]",
     "continue"),
    ("P_i product", "        Pi = Ps[i & 1]", "continue"),
    ("P_i += Dxx, copies", "        for a in range(nv):  # + dt Dxx", "continue"),
    ("forward rollout", "    # ---- forward rollout", "return sq"),
    ("costates and multipliers", "    # ---- costates and the QP's", "return sq"),
]
NULL_SPACE = [
    ("load [C_w, I], C_x, c", "    nr = c.shape[1]\n    nw = Ju.shape[2] - nx\n    ns = nw - nr\n    for r in range(nr):",
     "return"),
    ("column counts and scales", "    for j in range(nw):\n        pos[j] = -1\n", "return"),
    ("forward elimination with pivoting", "    for k in range(nr):\n        am = 0.0", "return"),
    ("free columns", "    nl = 0\n", "return"),
    ("backward elimination", "    for k in range(nr - 1, -1, -1):  # the columns", "return"),
    ("ZB, Binv", "    for k in range(nr):\n        for l in range(ns):\n            ZB[i, k, l] = -Uc[k, l]", "return"),
    ("KB = Binv [C_x, c]", "    _mm(Binv[i], Cr, KB[i])", "return"),
]


def variants(marks, into: Path) -> dict:
    """The kernel module cut at each mark (``CUT = k`` inserted before mark k), and whole (``CUT = -1``)."""
    src = KERNEL.read_text().replace("from ._newton_assembly import", "from idmpc.solver._newton_assembly import")
    src = src.replace("cache=True", "cache=False")
    for name, mark, _ in marks:
        if src.count(mark) != 1:
            raise SystemExit(f"sqp_sections: the mark of {name!r} is not (once) in {KERNEL}: update the tool's marks")
    for k, (_, mark, stmt) in enumerate(marks):
        indent = mark[:len(mark) - len(mark.lstrip())]
        src = src.replace(mark, f"{indent}if CUT == {k}:\n{indent}    {stmt}\n" + mark)
    out = {}
    for k in [*range(len(marks)), -1]:
        path = into / f"kernel_cut_{k + 1}.py"
        path.write_text(src.replace("\n_GEMM_MIN = ", f"\nCUT = {k}\n_GEMM_MIN = ", 1))
        spec = importlib.util.spec_from_file_location(path.stem, path)
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        out[k] = mod
    return out


def blocks(duration: float) -> list:
    """KKT blocks of the Newton controller along a closed-loop ANYmal run (every 25th update past the start)."""
    sys.path.insert(0, str(ROOT / "tools"))
    import ab_newton
    q0, snaps = ab_newton.capture(duration, every=25)
    c = ab_newton.controller_of("idmpc", q0)
    out = []
    for tp, t, q, v, X, A, F in snaps[4:]:
        c.t, c.X, c.A, c.F = tp, X.copy(), A.copy(), F.copy()
        c._ref_cache = None
        c.shift(t)
        out.append(c.linearize(t, c.X, c.A, q, v, c.F))
    return out


def measure(mods: dict, bs: list, reps: int) -> dict:
    """Median time (s) of each variant's call over the blocks, interleaved."""
    b0 = bs[0]
    N, nr = b0.c.shape
    nx = b0.Aq.shape[2]
    nw = b0.Ju.shape[2] - nx
    ws = mods[-1].sqp_workspace(N, nx, nw, nr, b0.Ju.shape[1])
    outs = (np.empty((N + 1, nx)), np.empty((N, nw)), np.empty((N + 1, nx)), np.empty((N, nr)), np.empty((N, nw)))

    def args(b):
        dww, wu = np.ascontiguousarray(np.diag(b.Dww)), np.ascontiguousarray(np.diag(b.Wu))
        return (b.Dq, b.Dv, b.Dww, dww, bool(np.array_equal(b.Dww, np.diag(dww))), b.Wu, wu,
                bool(np.array_equal(b.Wu, np.diag(wu))), b.u_con, b.Ju, b.Jc, b.g, b.HT, b.gT, b.Aq, b.c, b.d0, b.d,
                float(b.dtau), nx // 2, *outs, ws)

    A = [args(b) for b in bs]
    order = [-1, *sorted(k for k in mods if k >= 0)]
    for k in order:  # compile, and fill the workspace with the whole step's values first
        for a in A:
            mods[k].sqp_step(*a)
    times = {k: [] for k in order}
    clock = time.perf_counter
    for _ in range(reps):
        for k in order:
            step = mods[k].sqp_step
            for a in A:
                t0 = clock()
                step(*a)
                times[k].append(clock() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", choices=("loop", "null-space"), default="loop")
    p.add_argument("--reps", type=int, default=40, help="passes over the blocks per variant")
    p.add_argument("--runs", type=int, default=1, help="repeat the measurement (the spread of the deltas)")
    p.add_argument("--duration", type=float, default=1.0, help="closed-loop run that gives the blocks [s]")
    args = p.parse_args(argv)
    marks = LOOP if args.part == "loop" else NULL_SPACE
    bs = blocks(args.duration)
    with tempfile.TemporaryDirectory() as tmp:
        mods = variants(marks, Path(tmp))
        runs = [measure(mods, bs, args.reps) for _ in range(args.runs)]
    sections = {}
    for k, (name, _, stmt) in enumerate(marks):
        # a section ends at the next mark of the same kind (a "continue" skips the rest of a stage's body
        # but not the passes after the sweep), or at the end of the whole step
        nxt = next((j for j in range(k + 1, len(marks)) if marks[j][2] == stmt), -1)
        sections[name] = [round((r[nxt] - r[k]) * 1e6, 1) for r in runs]
    text = json.dumps({"part": args.part, "blocks": len(bs), "N": int(bs[0].c.shape[0]),
                      "whole_step_us": [round(r[-1] * 1e6, 1) for r in runs],
                      "setup_and_passes_after_the_sweep_us": [round(r[0] * 1e6, 1) for r in runs]
                      if args.part == "loop" else None,
                      "sections_us": sections}, indent=1)
    print(re.sub(r"\[\s+([^\[\]]*?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", text))  # lists on one line
    return 0


if __name__ == "__main__":
    sys.exit(main())
