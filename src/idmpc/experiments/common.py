"""Shared pieces of the experiments: machine description, timing statistics, JSON output."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path

import numpy as np

from ..utils.jsonio import json_default


def machine_line() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import pinocchio
    return (f"{platform.system()} {platform.machine()}, {cpu}, {os.cpu_count()} cores, "
            f"Python {platform.python_version()}, pin {pinocchio.__version__}, numpy {np.__version__}")


def timing_stats_ms(seconds: np.ndarray) -> dict:
    x = np.asarray(seconds, dtype=float) * 1e3
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"mean": None, "median": None, "p99": None, "max": None}
    return {"mean": float(x.mean()), "median": float(np.median(x)), "p99": float(np.percentile(x, 99)),
            "max": float(x.max())}


def write_json(path: str | Path, obj: dict) -> Path:
    """Write JSON atomically (a temporary file renamed over the target)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=json_default) + "\n")
    os.replace(tmp, path)
    return path


class FloorSampler:
    """Time one stage's Pinocchio call during a closed-loop run (the floor of DEVELOPERS.md).

    Used as (part of) ``simulate``'s ``on_step`` callback: every ``every`` steps it
    times ``repeats`` calls of ``call`` and keeps the per-call median of each
    sample, so machine drift hits the updates and the floor alike.
    """

    def __init__(self, call, every: int = 500, repeats: int = 200, stages: int = 1, measure=None):
        import time as _t
        self._clock = _t.perf_counter
        self.call, self.every, self.repeats = call, every, repeats
        #: stages evaluated by one call (a horizon model of K copies): the floor is per stage
        self.stages = int(stages)
        #: instead of timing ``call``: a function returning one sample (s per stage) itself
        self.measure = measure
        self.samples: list[float] = []

    def sample(self) -> None:
        if self.measure is not None:
            self.samples.append(float(self.measure()))
            return
        clock, call = self._clock, self.call
        times = np.empty(self.repeats)
        for i in range(self.repeats):
            s = clock()
            call()
            times[i] = clock() - s
        self.samples.append(float(np.median(times)) / self.stages)

    def __call__(self, k: int, plant=None) -> None:
        if k % self.every == 0:
            self.sample()

    @property
    def seconds(self) -> float:
        if not self.samples:
            self.sample()
        return float(np.median(self.samples))


def stage_call(robot, formulation: str, stages: int = 1):
    """The Pinocchio call of one stage evaluation: RNEA derivatives (ID) or ABA derivatives (FD).

    ``stages`` = K > 1: the call the chunked ID stage loop makes, computeRNEADerivatives on a
    horizon model of K copies (time it, then divide by K: :class:`FloorSampler` ``stages``).
    """
    import pinocchio as pin
    m = robot.model
    if stages > 1 and formulation != "fd":
        from ..formulation.stage_dynamics import horizon_model
        m = horizon_model(m, stages)
    d = m.createData()
    rng = np.random.default_rng(0)
    q = pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq)) if not robot.is_vector_space else rng.standard_normal(m.nq)
    v, a = rng.standard_normal(m.nv), rng.standard_normal(m.nv)
    if formulation == "fd":
        return lambda: pin.computeABADerivatives(m, d, q, v, a)
    return lambda: pin.computeRNEADerivatives(m, d, q, v, a)


def stages_per_call(controller) -> int:
    """How many stages one computeRNEADerivatives call of the controller's stage loop evaluates (1 for FD,
    Ipopt and single calls; K for a chunked horizon model; N for the stacked one)."""
    from .bench import id_stage_calls
    formulation = getattr(controller, "formulation", None)
    if formulation is not None and hasattr(formulation, "dyn") and hasattr(formulation, "_fused"):
        return id_stage_calls(formulation)[1]
    stages = getattr(controller, "stages", None)
    dyn = getattr(stages, "dyn", None)
    if dyn is not None:
        backend = getattr(dyn, "backend", "per_stage")
        return int(dyn.N) if backend == "stacked" else int(getattr(dyn, "chunk", 1))
    return 1
