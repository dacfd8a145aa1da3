"""Results to plain JSON types: arrays to lists, numpy scalars to Python, NaN and Inf to null
(a run's history and summary keep a failed value as null; metadata that must be finite is
``rbadv.recording.schema.to_jsonable``'s)."""
from __future__ import annotations

import math

import numpy as np


def jsonable(x):
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (np.integer, int)):
        return int(x)
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    return x
