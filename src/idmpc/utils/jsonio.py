"""JSON conversion of numpy values, shared by logs and summaries."""

from __future__ import annotations

import numpy as np


def json_default(o):
    """``json.dumps(default=...)``: arrays as lists, numpy scalars as Python numbers, the rest as str."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    return str(o)
