"""Converged solutions of a git revision and of the working tree, compared: the correctness check of a refactoring.

    .venv/bin/python tools/ab_solutions.py --base 1ac25dc          # prints one line per problem and solver

Two problems, each solved by both solvers to a KKT error (C/GMRES: |F|) of ``--tol`` (default 1e-10):
the swing-up (``idmpc swingup``'s problem at t = 2 s, in a state on the way up) and ANYmal standing
(``idmpc anymal``'s problem at t = 0.3 s, before the twist, at the standing configuration). Each solve
runs in its own process with the revision's ``src`` (``git archive``) or the working tree's first on
``PYTHONPATH``; the script prints, per problem and solver, the largest difference between the two
revisions' solution vectors and fails (exit 1) above ``--agree`` (default 1e-8).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ab_runs import ROOT, archive  # noqa: E402

# run in the child process: solve one problem with one solver, save the solution and its KKT error
CHILD = r"""
import json, sys
import numpy as np
problem_name, solver, tol, out = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
if problem_name == "swingup":
    from idmpc.experiments import swingup as ex
    _, problem, controller = ex.build(ex.SwingupSettings(controller=solver))
    t, q, v = 2.0, np.array([-1.2, 0.6, -0.3, 0.2]), np.array([1.5, -0.5, 0.4, -0.2])
else:
    from idmpc.experiments import anymal as ex
    from idmpc.robot import anymal
    robot = anymal()
    q = ex.standing_configuration(robot=robot)
    v = np.zeros(robot.nv)
    _, problem, _, controller, _ = ex.build(ex.AnymalSettings(controller=solver), q, robot)
    t = 0.3
controller.init(t, q, v)                    # each solver's own initial solve, then converged further
if solver == "newton":
    res = controller.solve(t, q, v, tol=tol, max_iter=200)
else:                                       # Newton-GMRES with GMRES to the full dimension: exact steps
    res = controller.solve(t, q, v, tol=tol, max_iter=50, kmax=controller.formulation.dim)
np.save(out, res.U)
print(json.dumps({"converged": bool(res.converged), "residual": float(res.residual_norm),
                  "iterations": int(res.iterations)}))
"""


def solve(src: Path, problem: str, solver: str, tol: float, out: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(src), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    r = subprocess.run([sys.executable, "-c", CHILD, problem, solver, str(tol), str(out)], env=env,
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"{problem}/{solver} with {src} failed:\n{r.stderr[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", required=True, help="git revision to compare the working tree with")
    p.add_argument("--tol", type=float, default=1e-10, help="KKT error (C/GMRES: |F|) to converge to")
    p.add_argument("--agree", type=float, default=1e-8, help="largest allowed difference of the solutions")
    args = p.parse_args(argv)
    worst = 0.0
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        base = archive(args.base, d)
        for problem in ("swingup", "anymal"):
            for solver in ("cgmres", "newton"):
                runs = {name: solve(src, problem, solver, args.tol, d / f"{name}_{problem}_{solver}.npy")
                        for name, src in (("base", base), ("new", ROOT / "src"))}
                Ub, Un = (np.load(d / f"{name}_{problem}_{solver}.npy") for name in ("base", "new"))
                diff = float(np.max(np.abs(Ub - Un)))
                worst = max(worst, diff if all(r["converged"] for r in runs.values()) else np.inf)
                print(f"{problem:8s} {solver:7s} max|U_new - U_base| = {diff:.2e} (|U| max {np.max(np.abs(Un)):.2f}); "
                      f"base: {runs['base']}, new: {runs['new']}", flush=True)
    print(f"worst {worst:.2e} (allowed {args.agree:.0e})")
    return 0 if worst <= args.agree else 1


if __name__ == "__main__":
    raise SystemExit(main())
