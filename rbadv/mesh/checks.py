"""Validation of generator parameters: ValueError naming the parameter and its allowed range."""
from __future__ import annotations

import math

import numpy as np

TARGET_TETS_RANGE = (50, 500_000)
"""allowed target tet counts (inclusive)"""


def check_positive(name: str, value, *, low: float = 0.0, high: float = math.inf) -> float:
    """Return ``value`` as float if it is a finite real in (low, high], else raise ValueError."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: {value!r} is not a real number (allowed: {low:g} < {name} <= {high:g})")
    v = float(value)
    if not math.isfinite(v) or not (low < v <= high):
        raise ValueError(f"{name}: {v!r} out of range (allowed: {low:g} < {name} <= {high:g})")
    return v


def check_int(name: str, value, *, low: int, high: int) -> int:
    """Return ``value`` as int if it is an integer in [low, high], else raise ValueError."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name}: {value!r} is not an integer (allowed: {low} <= {name} <= {high})")
    if not (low <= int(value) <= high):
        raise ValueError(f"{name}: {int(value)} out of range (allowed: {low} <= {name} <= {high})")
    return int(value)


def check_bool(name: str, value) -> bool:
    """Return ``value`` as bool if it is true/false, else raise ValueError."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name}: {value!r} is not true/false (allowed: true, false)")
    return bool(value)


def check_target_tets(value) -> int:
    """``target_tets``: an integer in TARGET_TETS_RANGE."""
    return check_int("target_tets", value, low=TARGET_TETS_RANGE[0], high=TARGET_TETS_RANGE[1])
