"""Timing of short calls: the floors of the benchmarks are built from these."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np


def median_call_time(call: Callable[[], object], repeats: int = 200, batches: int = 5, warmup: int = 20) -> float:
    """Seconds per call of ``call``: the median over ``batches`` of the mean of ``repeats`` calls,
    after ``warmup`` untimed calls (so a preempted batch does not count)."""
    for _ in range(warmup):
        call()
    clock = time.perf_counter
    per_batch = []
    for _ in range(batches):
        t0 = clock()
        for _ in range(repeats):
            call()
        per_batch.append((clock() - t0) / repeats)
    return float(np.median(per_batch))
