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
