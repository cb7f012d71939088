"""The scaling benchmark of Section 4.2 (Tables 1 and 2): C/GMRES (ID) against C/GMRES (FD).

For every n_J-link arm with its last n_P joints passive (n_P < n_J), both
formulations run in closed loop on a :class:`~idmpc.closedloop.PinocchioPlant`
from the hanging pose q = q_ref = [-pi, 0, ..., 0], v = 0 (the paper's setting:
this experiment only times updates), with N = 50, kmax = 10, Tf = 1, alpha = 1,
1 ms sampling and Qq = 1, Qv = 0.1, Qa = 0.1, R = 0.01. The two closed loops
are **interleaved update by update**, so that drift of this noisy machine hits
both alike. In the same cell, the per-call times of the Pinocchio routine each
formulation's stage evaluation needs (``computeRNEADerivatives`` for ID,
``computeABADerivatives`` for FD) are measured as the median of many single
calls on the cell's robot, the two routines alternating, and the samples are
taken **between the updates** (a few after every update, each preceded by one
untimed call to warm its Data), so that the floor sees the same drift as the
updates; a formulation's *floor* is (kmax + 3) x N x t(call), the Pinocchio
work of one update. Only ``CGMRES.update`` is inside the timed region of an
update (the plant step and the bookkeeping are outside).

The floor counts the calls the stage evaluation actually makes: where the ID
residual evaluates K stages per call on a horizon model of K copies
(:mod:`idmpc.stage.dynamics`, "chunked"), t(call) is the time of that
call over K, sampled the same way (a K-copy call costs less than K single calls,
so the single-call floor, also reported as ``id_floor_single_ms``, would flatter ID).

The cells run one after the other in one process, never side by side on the
process pool of ``idmpc sweep``: a cell's updates and its floor samples would
then share the machine's cores, memory bandwidth and clock with another cell's,
and the times, which are the benchmark's result, would depend on the number of
workers.

Outputs: Markdown tables beside the paper's, a log-log PNG of time against n_J,
and a JSON file. See :func:`run_bench`.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import platform
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..argtypes import int_list as _int_list
from ..argtypes import output_dir as _output_dir
from ..argtypes import output_file as _output_file
from ..argtypes import positive_int as _positive_int
from ..closedloop import ClosedLoopError, PinocchioPlant
from ..formulation import InverseDynamicsFormulation
from ..formulation.forward_dynamics import ForwardDynamicsFormulation
from ..problem import Horizon, quadratic_problem
from ..robot import planar_arm
from ..solver import CGMRES, CGMRESSettings, SolverDivergedError
from ..stage import horizon_model
from .floors import id_stage_calls, stages_per_call

log = logging.getLogger(__name__)

DEFAULT_JOINTS = (4, 8, 16, 24, 32)
DEFAULT_PASSIVE = (0, 2, 4, 6, 8)
#: updates per formulation and cell; the full default grid takes about 3 min on a 2-core machine
DEFAULT_UPDATES = 200
DEFAULT_OUT = "out/bench"

SETTINGS = {"N": 50, "kmax": 10, "Tf": 1.0, "alpha": 1.0, "sampling_period": 1e-3, "h": 1e-8,
            "Qq": 1.0, "Qv": 0.1, "Qa": 0.1, "R": 0.01, "plant": "pinocchio RK4, dt = 0.5 ms",
            "floor_repetitions": 400}

#: the paper's Tables 1 (ID) and 2 (FD), ms per update (C++, Core i5 2.0 GHz); None is "-"
PAPER_ID = {4: [2.5, 2.5, None, None, None], 8: [5.3, 5.2, 5.2, None, None],
            16: [12.3, 12.5, 12.0, 12.1, None], 24: [20.8, 20.7, 20.8, 20.8, 21.0],
            32: [31.8, 32.0, 32.1, 32.0, 31.8]}
PAPER_FD = {4: [3.8, 3.8, None, None, None], 8: [9.1, 9.6, 9.4, None, None],
            16: [22.6, 22.1, 22.0, 22.2, None], 24: [41.2, 40.3, 40.4, 40.1, 40.4],
            32: [64.8, 64.4, 65.0, 65.3, 64.8]}
PAPER_NP = (0, 2, 4, 6, 8)


def paper_value(table: dict, n_joints: int, n_passive: int):
    row = table.get(n_joints)
    if row is None or n_passive not in PAPER_NP:
        return None
    return row[PAPER_NP.index(n_passive)]


# ---------------------------------------------------------------------- machine
def machine_info() -> dict:
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {"platform": platform.platform(), "cpu": cpu, "cores": os.cpu_count(),
            "python": platform.python_version(), "pinocchio": pin.__version__, "numpy": np.__version__}


# ---------------------------------------------------------------------- pieces
def _problem(n_joints: int, n_passive: int):
    robot = planar_arm(n_joints, passive=list(range(n_joints - n_passive, n_joints)))
    q_ref = np.zeros(n_joints)
    q_ref[0] = -math.pi
    s = SETTINGS
    problem = quadratic_problem(robot, q_ref, s["Qq"], s["Qv"], s["Qa"], s["R"],
                                Horizon(N=s["N"], Tf=s["Tf"], alpha=s["alpha"]))
    return robot, problem, q_ref.copy(), np.zeros(n_joints)


class CallSampler:
    """Single-call timings of computeRNEADerivatives and computeABADerivatives on one model,
    taken a few at a time (so that they can be interleaved with other work).

    Every :meth:`sample` makes one untimed call of each routine (warming its Data after
    whatever ran before), then ``pairs`` timed calls of each, alternating which goes first.
    With ``rnea_chunk`` = K > 1 it also times computeRNEADerivatives on the horizon model
    of K copies (the call a chunked ID stage loop makes), stored per stage (time / K).
    """

    def __init__(self, model: pin.Model, rng=None, rnea_chunk: int = 1):
        rng = np.random.default_rng(0) if rng is None else rng
        self.model = model
        self._d1, self._d2 = model.createData(), model.createData()
        n = model.nv
        self._q = rng.uniform(-np.pi, np.pi, n)
        self._v, self._w = rng.standard_normal((2, n))
        self.rnea: list[float] = []
        self.aba: list[float] = []
        self.rnea_chunk = int(rnea_chunk)
        self.rnea_chunked: list[float] = []
        self._big = None
        if self.rnea_chunk > 1:
            K = self.rnea_chunk
            self._big = horizon_model(model, K)
            self._d3 = self._big.createData()
            self._qK = rng.uniform(-np.pi, np.pi, K * n)
            self._vK, self._wK = rng.standard_normal((2, K * n))
        for _ in range(20):  # warm-up
            self._calls()

    def _calls(self):
        m, q, v, w = self.model, self._q, self._v, self._w
        pin.computeRNEADerivatives(m, self._d1, q, v, w)
        pin.computeABADerivatives(m, self._d2, q, v, w)
        if self._big is not None:
            pin.computeRNEADerivatives(self._big, self._d3, self._qK, self._vK, self._wK)

    def sample(self, pairs: int = 1) -> None:
        m, d1, d2, q, v, w = self.model, self._d1, self._d2, self._q, self._v, self._w
        clock = time.perf_counter
        rnea_d, aba_d = pin.computeRNEADerivatives, pin.computeABADerivatives
        self._calls()
        t_r, t_a, t_c = self.rnea, self.aba, self.rnea_chunked
        big = self._big
        for k in range(pairs):
            if (len(t_r) + k) % 2:
                s = clock(); rnea_d(m, d1, q, v, w); t_r.append(clock() - s)  # noqa: E702
                s = clock(); aba_d(m, d2, q, v, w); t_a.append(clock() - s)  # noqa: E702
            else:
                s = clock(); aba_d(m, d2, q, v, w); t_a.append(clock() - s)  # noqa: E702
                s = clock(); rnea_d(m, d1, q, v, w); t_r.append(clock() - s)  # noqa: E702
            if big is not None:
                s = clock(); rnea_d(big, self._d3, self._qK, self._vK, self._wK)  # noqa: E702
                t_c.append((clock() - s) / self.rnea_chunk)

    def result(self) -> dict:
        out = {"rnea_derivatives_s": float(np.median(self.rnea)), "aba_derivatives_s": float(np.median(self.aba)),
               "samples": len(self.rnea), "rnea_chunk": self.rnea_chunk}
        # per stage, as the ID stage loop calls it (the single call when it makes single calls)
        out["rnea_stage_s"] = float(np.median(self.rnea_chunked)) if self.rnea_chunked else out["rnea_derivatives_s"]
        return out


def measure_call_times(model: pin.Model, repetitions: int = 400, rng=None) -> dict:
    """Median per-call seconds of computeRNEADerivatives and computeABADerivatives,
    interleaved (one call of each, in alternating order, per repetition), in one go."""
    sampler = CallSampler(model, rng)
    sampler.sample(repetitions)
    return sampler.result()


class _Loop:
    """One closed loop advanced one update at a time (the semantics of ``simulate``)."""

    def __init__(self, name, robot, formulation, q0, v0, controller=None):
        s = SETTINGS
        self.name = name
        self.plant = PinocchioPlant(robot, dt=5e-4)
        self.controller = controller if controller is not None else CGMRES(
            formulation, CGMRESSettings(kmax=s["kmax"], h=s["h"], sampling_period=s["sampling_period"]))
        self.plant.reset(q0, v0, 0.0)
        self.controller.init(0.0, q0, v0)
        self.times: list[float] = []
        self.cpu_times: list[float] = []  # the same updates in thread CPU time (not preempted time)
        self.gmres_iterations: list[int] = []
        self.residuals: list[float] = []
        self.diverged = False
        self.reason = ""
        self.k = 0

    def step(self):
        if self.diverged:
            return
        s = SETTINGS
        t = self.k * s["sampling_period"]
        q, v = self.plant.state()
        try:
            start, cpu = time.perf_counter(), time.thread_time()
            u = self.controller.update(t, q, v)
            elapsed, cpu = time.perf_counter() - start, time.thread_time() - cpu
            self.plant.step(u, s["sampling_period"])
            q, v = self.plant.state()
            if not (np.all(np.isfinite(q)) and np.all(np.isfinite(v))):
                raise SolverDivergedError(f"the plant state is not finite at t = {t:.4f} s", time=t, update=self.k)
        except (SolverDivergedError, ClosedLoopError) as e:
            self.diverged = True
            self.reason = f"{self.name}: {e}"
            return
        self.times.append(elapsed)
        self.cpu_times.append(cpu)
        self.gmres_iterations.append(getattr(self.controller.info, "gmres_iterations", 0))
        self.residuals.append(self.controller.info.residual_norm)
        self.k += 1


def bench_cell(n_joints: int, n_passive: int, updates: int, bar=None, newton: bool = False) -> dict:
    """Time ``updates`` interleaved closed-loop updates of ID and FD on one arm (and, with
    ``newton``, of the Gauss-Newton/Riccati real-time iteration on the ID problem, one iteration
    per update; its floor is N x t(call): one linearisation per update)."""
    robot, problem, q0, v0 = _problem(n_joints, n_passive)
    s = SETTINGS
    cell = {"n_joints": n_joints, "n_passive": n_passive}
    loops = []
    reasons = []
    names = ("id", "fd", "newton") if newton else ("id", "fd")
    for name in names:
        try:
            if name == "newton":
                from ..solver.newton import NewtonRiccati, NewtonSettings
                # tol ~ 0: the iteration runs at every update, even where the warm start already solves
                # the problem (the bench's arm starts at rest at its reference)
                ctrl = NewtonRiccati(problem, NewtonSettings(sampling_period=s["sampling_period"], tol=1e-300))
                loops.append(_Loop(name, robot, None, q0, v0, controller=ctrl))
            else:
                make = InverseDynamicsFormulation if name == "id" else ForwardDynamicsFormulation
                loops.append(_Loop(name, robot, make(problem), q0, v0))
        except (SolverDivergedError, ClosedLoopError) as e:
            loops.append(None)
            reasons.append(f"{name}: init failed: {e}")
    id_backend, chunk = id_stage_calls(loops[0].controller.formulation) if loops[0] is not None else ("-", 1)
    sampler = CallSampler(robot.model, rnea_chunk=chunk)
    reps = s["floor_repetitions"]
    pairs = max(1, math.ceil(reps / updates))
    for k in range(updates):
        # alternate which formulation goes first, so neither always follows the other
        order = loops if k % 2 == 0 else loops[::-1]
        for lp in order:
            if lp is not None:
                lp.step()
        if len(sampler.rnea) < reps:  # floor samples between the updates: the same drift
            sampler.sample(min(pairs, reps - len(sampler.rnea)))
        if bar is not None:
            bar.update(1)
        if all(lp is None or lp.diverged for lp in loops):
            if bar is not None:
                bar.update(updates - k - 1)
            break
    while len(sampler.rnea) < reps:  # short runs (or every loop diverged): the rest in one go
        sampler.sample(min(pairs, reps - len(sampler.rnea)))
    calls = sampler.result()
    evals = s["kmax"] + 3
    floors = {"id": evals * s["N"] * calls["rnea_stage_s"], "fd": evals * s["N"] * calls["aba_derivatives_s"]}
    if newton:
        nl = loops[2]
        k_newton = stages_per_call(nl.controller) if nl is not None else 1
        # N x the stage's call: the sampled K-copy call when Newton's stack makes the same, else single calls
        per_stage = calls["rnea_stage_s"] if k_newton == chunk else calls["rnea_derivatives_s"]
        floors["newton"] = s["N"] * per_stage
        cell["newton_stages_per_call"] = k_newton
    for name, lp in zip(names, loops):
        if lp is None:
            diverged, times, its, cpu = True, [], [], []
        else:
            diverged, times, its, cpu = lp.diverged, lp.times, lp.gmres_iterations, lp.cpu_times
            if lp.diverged:
                reasons.append(lp.reason)
        ok = bool(times) and not diverged
        cell[f"{name}_ms"] = float(np.mean(times) * 1e3) if ok else None
        cell[f"{name}_median_ms"] = float(np.median(times) * 1e3) if ok else None
        cell[f"{name}_cpu_median_ms"] = float(np.median(cpu) * 1e3) if ok else None
        cell[f"{name}_floor_ms"] = floors[name] * 1e3
        cell[f"{name}_diverged"] = bool(diverged)
        cell[f"{name}_updates"] = len(times)
        cell[f"{name}_gmres_iterations_mean"] = float(np.mean(its)) if its else None
        cell[f"{name}_max_residual"] = float(np.max(lp.residuals)) if (lp is not None and lp.residuals) else None
        if name == "newton":
            cell["newton_median_residual"] = float(np.median(lp.residuals)) if (lp is not None and lp.residuals) \
                else None
    cell["rnea_derivatives_us"] = calls["rnea_derivatives_s"] * 1e6
    cell["aba_derivatives_us"] = calls["aba_derivatives_s"] * 1e6
    cell["rnea_stage_us"] = calls["rnea_stage_s"] * 1e6  # per stage, as the ID stage loop calls it
    cell["id_floor_single_ms"] = evals * s["N"] * calls["rnea_derivatives_s"] * 1e3
    cell["floor_samples"] = calls["samples"]
    cell["id_backend"] = id_backend if loops[0] is not None else None
    cell["id_stages_per_call"] = chunk
    cell["reason"] = "; ".join(reasons)
    cell["paper_id_ms"] = paper_value(PAPER_ID, n_joints, n_passive)
    cell["paper_fd_ms"] = paper_value(PAPER_FD, n_joints, n_passive)
    return cell


# ---------------------------------------------------------------------- reports
def _fmt(x, digits=1):
    return "-" if x is None else f"{x:.{digits}f}"


def markdown_tables(result: dict) -> str:
    cells = {(c["n_joints"], c["n_passive"]): c for c in result["cells"]}
    joints = sorted({c["n_joints"] for c in result["cells"]})
    passive = sorted({c["n_passive"] for c in result["cells"]})
    head = "| n_J \\ n_P | " + " | ".join(str(p) for p in passive) + " |\n"
    sep = "|---|" + "---|" * len(passive) + "\n"

    def table(title, fn):
        out = f"### {title}\n\n" + head + sep
        for j in joints:
            out += f"| {j} | " + " | ".join(fn(cells.get((j, p))) if (j, p) in cells else "" for p in passive) + " |\n"
        return out + "\n"

    def ours_paper(key, paper_key):
        def fn(c):
            ours = _fmt(c[key])
            return f"{ours} ({_fmt(c[paper_key])})"
        return fn

    def ratio(a, b, digits=2):
        return "-" if (a is None or b is None or b == 0) else f"{a / b:.{digits}f}"

    m = result["machine"]
    s = result["settings"]
    text = ["# Scaling benchmark (Section 4.2, Tables 1 and 2)\n",
            f"Machine: {m['cpu']}, {m['cores']} cores, {m['platform']}; Python {m['python']}, "
            f"Pinocchio {m['pinocchio']}, numpy {m['numpy']}.\n",
            f"Settings: N = {s['N']}, kmax = {s['kmax']}, Tf = {s['Tf']}, alpha = {s['alpha']}, "
            f"sampling {s['sampling_period'] * 1e3:g} ms, Qq = {s['Qq']}, Qv = {s['Qv']}, Qa = {s['Qa']}, "
            f"R = {s['R']}; {result['updates']} closed-loop updates per formulation and cell, ID and FD "
            "interleaved update by update. Mean ms per update; the paper's C++ values in parentheses "
            "(Core i5 2.0 GHz): compare ratios, not absolute times.\n",
            "Floor = (kmax + 3) x N x t(call), t(call) the median per-call time of computeRNEADerivatives "
            "(ID) or computeABADerivatives (FD) measured in the same cell, between its updates "
            "(single calls, the two routines alternating). Where the ID stage loop evaluates K stages per "
            "call on a horizon model of K copies, t(call) is that call's time over K (the single-call floor "
            "is in the JSON as id_floor_single_ms).\n"]
    text.append(table("Table 1: C/GMRES (ID), ms per update, ours (paper)", ours_paper("id_ms", "paper_id_ms")))
    text.append(table("Table 2: C/GMRES (FD), ms per update, ours (paper)", ours_paper("fd_ms", "paper_fd_ms")))
    text.append(table("Median ms per update, ID / FD",
                      lambda c: f"{_fmt(c['id_median_ms'])} / {_fmt(c['fd_median_ms'])}"))
    text.append(table("Ratio ID / FD, ours (paper)",
                      lambda c: f"{ratio(c['id_ms'], c['fd_ms'])} ({ratio(c['paper_id_ms'], c['paper_fd_ms'])})"))
    text.append(table("Ratio to floor of the median update, ID / FD",
                      lambda c: f"{ratio(c['id_median_ms'], c['id_floor_ms'])} / "
                                f"{ratio(c['fd_median_ms'], c['fd_floor_ms'])}"))
    text.append("The same in thread CPU time (time.thread_time), which leaves out the time the update "
                "was preempted by other processes (the floor's median of short single calls leaves it "
                "out too); on a loaded machine this one is the comparable ratio.\n")
    text.append(table("Ratio to floor of the median update in CPU time, ID / FD",
                      lambda c: f"{ratio(c.get('id_cpu_median_ms'), c['id_floor_ms'])} / "
                                f"{ratio(c.get('fd_cpu_median_ms'), c['fd_floor_ms'])}"))
    text.append(table("Per-call time, computeRNEADerivatives / computeABADerivatives (us)",
                      lambda c: f"{_fmt(c.get('rnea_derivatives_us'), 2)} / {_fmt(c.get('aba_derivatives_us'), 2)}"))
    text.append(table("ID: stages per Pinocchio call K, and per-stage time of that call (us)",
                      lambda c: f"K = {c.get('id_stages_per_call', 1)}: {_fmt(c.get('rnea_stage_us'), 2)}"))
    text.append(table("Ratio to floor of the mean update, ID / FD (floors in ms)",
                      lambda c: f"{ratio(c['id_ms'], c['id_floor_ms'])} / {ratio(c['fd_ms'], c['fd_floor_ms'])} "
                                f"({_fmt(c['id_floor_ms'], 2)} / {_fmt(c['fd_floor_ms'], 2)})"))
    if any("newton_ms" in c for c in result["cells"]):
        text.append("Gauss-Newton/Riccati (`--controller newton`): the same ID problem, one iteration per update "
                    "(real-time iteration, warm-started by shifting), interleaved with ID and FD; its floor is "
                    "N x t(call), one linearisation per update.\n")
        text.append(table("Gauss-Newton, mean ms per update / ratio of the median to its floor N x t(call)",
                          lambda c: f"{_fmt(c.get('newton_ms'), 2)} / "
                                    f"{ratio(c.get('newton_median_ms'), c.get('newton_floor_ms'), 1)}"))
        text.append(table("Gauss-Newton mean ms per update over C/GMRES (ID)'s",
                          lambda c: ratio(c.get('newton_ms'), c['id_ms'])))
    div = [c for c in result["cells"] if c["reason"]]
    if div:
        text.append("### Divergences\n\n" + "".join(f"- n_J = {c['n_joints']}, n_P = {c['n_passive']}: "
                                                   f"{c['reason']}\n" for c in div))
    return "\n".join(text)


def plot(result: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = result["cells"]
    joints = sorted({c["n_joints"] for c in cells})

    def series(key, source=cells):
        xs, ys = [], []
        for j in joints:
            vals = [c[key] for c in source if c["n_joints"] == j and c[key] is not None]
            if vals:
                xs.append(j)
                ys.append(float(np.mean(vals)))
        return xs, ys

    fig, ax = plt.subplots(figsize=(6.4, 4.8))
    for key, label, style in (("id_ms", "C/GMRES (ID)", "o-C0"), ("fd_ms", "C/GMRES (FD)", "s-C1"),
                              ("id_floor_ms", "ID floor", "o:C0"), ("fd_floor_ms", "FD floor", "s:C1"),
                              ("paper_id_ms", "paper ID (C++)", "^--C2"), ("paper_fd_ms", "paper FD (C++)", "v--C3"),
                              ("newton_ms", "Gauss-Newton (1 iteration)", "d-C4"),
                              ("newton_floor_ms", "Gauss-Newton floor", "d:C4")):
        if not all(key in c for c in cells):
            continue
        xs, ys = series(key)
        if xs:
            ax.loglog(xs, ys, style, label=label, markersize=5)
    ax.set_xlabel("number of joints n_J")
    ax.set_ylabel("time per update [ms] (mean over n_P)")
    ax.set_xticks(joints)
    ax.set_xticklabels([str(j) for j in joints])
    ax.set_title(f"N = {result['settings']['N']}, kmax = {result['settings']['kmax']}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------------- entry points
def _grid(joints, passive):
    return [(j, p) for j in joints for p in passive if p < j]


def run_bench(joints=DEFAULT_JOINTS, passive=DEFAULT_PASSIVE, updates: int = DEFAULT_UPDATES,
              out: str | Path = DEFAULT_OUT, json_path: str | Path | None = None, progress: bool = True,
              newton: bool = False) -> dict:
    """Run the benchmark on the grid ``joints`` x ``passive`` (cells with n_P >= n_J skipped).

    ``newton=True`` adds the Gauss-Newton/Riccati column (``idmpc bench --controller newton``).

    Writes ``out/bench.md``, ``out/bench.png`` and the JSON (``json_path``, default
    ``out/bench.json``); returns the JSON's content.
    """
    joints = [int(j) for j in joints]
    passive = [int(p) for p in passive]
    if any(j < 1 for j in joints) or any(p < 0 for p in passive):
        raise ValueError("joints must be >= 1 and passive counts >= 0")
    if isinstance(updates, bool) or int(updates) != updates or updates < 1:
        raise ValueError(f"updates must be an integer >= 1, got {updates!r}")
    updates = int(updates)
    grid = _grid(joints, passive)
    if not grid:
        raise ValueError("no cell with n_P < n_J in the grid")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    json_path = Path(json_path) if json_path is not None else out / "bench.json"
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(grid) * updates, unit="upd", desc="bench", mininterval=0.5)
    start = time.perf_counter()
    cells = []
    try:
        for j, p in grid:
            if bar is not None:
                bar.set_postfix_str(f"n_J={j} n_P={p}")
            cell = bench_cell(j, p, updates, bar, newton=newton)
            cells.append(cell)
            log.info("n_J=%d n_P=%d: ID %s ms, FD %s ms %s", j, p, _fmt(cell["id_ms"], 2), _fmt(cell["fd_ms"], 2),
                     cell["reason"])
    finally:
        if bar is not None:
            bar.close()
    result = {"machine": machine_info(), "settings": dict(SETTINGS), "updates": updates, "newton": bool(newton),
              "wall_time_s": time.perf_counter() - start, "cells": cells}
    (out / "bench.md").write_text(markdown_tables(result))
    plot(result, out / "bench.png")
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(result, indent=2))
    log.info("bench: wrote %s, %s, %s", out / "bench.md", out / "bench.png", json_path)
    return result


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``bench`` subcommand to an argparse subparsers object."""
    p = subparsers.add_parser(
        "bench", help="scaling benchmark of Section 4.2 (Tables 1 and 2): C/GMRES ID vs FD",
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--joints", type=_int_list, default=",".join(map(str, DEFAULT_JOINTS)),
                   help="numbers of joints n_J, comma-separated")
    p.add_argument("--passive", type=_int_list, default=",".join(map(str, DEFAULT_PASSIVE)),
                   help="numbers of passive (tip-side) joints n_P, comma-separated; cells with n_P >= n_J are skipped")
    p.add_argument("--updates", type=_positive_int, default=DEFAULT_UPDATES,
                   help="timed closed-loop updates per formulation and cell")
    p.add_argument("--out", type=_output_dir, default=DEFAULT_OUT, help="output directory (bench.md, bench.png, bench.json)")
    p.add_argument("--json", type=_output_file, default=None, help="JSON output path (default: OUT/bench.json)")
    p.add_argument("--controller", choices=("cgmres", "newton"), default="cgmres",
                   help="newton: add the Gauss-Newton/Riccati real-time iteration (1 iteration per update) "
                        "beside C/GMRES (ID) and C/GMRES (FD)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """Run the ``bench`` subcommand: 0 ok, 1 if every cell diverged, 2 bad usage."""
    joints = args.joints if isinstance(args.joints, list) else _int_list(str(args.joints))
    passive = args.passive if isinstance(args.passive, list) else _int_list(str(args.passive))
    try:
        result = run_bench(joints, passive, args.updates, args.out, args.json, progress=not args.no_progress,
                           newton=getattr(args, "controller", "cgmres") == "newton")
    except ValueError as e:
        log.error("bench: %s", e)
        return 2
    if all(c["id_diverged"] and c["fd_diverged"] for c in result["cells"]):
        log.error("bench: every cell diverged")
        return 1
    return 0
