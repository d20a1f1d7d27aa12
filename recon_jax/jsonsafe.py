"""Strict JSON for the files the project writes: no NaN or Infinity (which Python's json writes
by default, and jq, JavaScript and most other readers reject).

Non-finite floats are written as null; readers of a setting that may be infinite (e.g.
ExploreConfig.feasible_max_steps, off = inf) map null back (commands.navigate.saved_exploration).
"""

from __future__ import annotations

import json
import math

import numpy as np


def plain(v):
    """JSON-safe copy of nested data: numpy scalars and arrays to Python, non-finite to None."""
    if isinstance(v, dict):
        return {str(k): plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return plain(v.tolist())
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    return v


def dumps(data, **kwargs) -> str:
    """json.dumps of plain(data), refusing anything still not strict JSON."""
    return json.dumps(plain(data), allow_nan=False, **kwargs)
