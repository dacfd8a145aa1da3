"""Checks of frozen inputs: each returns a validated read-only float64 copy, or raises a
ValueError that names the field and what is allowed.

Used by the engine-neutral descriptions that are built once and never change: the
:class:`rbadv.sim.plane.Plane`, the rigid scene (``rbadv.rigid.spec``) and the engines' contact
parameters.
"""
from __future__ import annotations

import numpy as np

from rbadv.runtime.errors import check_finite


def _finite(name: str, value, shape: tuple[int, ...], what: str = "") -> np.ndarray:
    """A float64 copy of ``value`` of exactly ``shape``, finite (``what``: how the message
    describes the entries, e.g. " (w, x, y, z)")."""
    arr = np.array(value, dtype=np.float64, copy=True)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}{what}, got {arr.shape}")
    check_finite(name, arr)
    return arr


def _frozen(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


def vector(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    """A finite float64 array of exactly ``shape`` (read-only copy)."""
    return _frozen(_finite(name, value, shape))


def direction(name: str, value) -> np.ndarray:
    """A nonzero 3-vector, normalised to unit length (read-only copy)."""
    arr = _finite(name, value, (3,))
    n = np.linalg.norm(arr)
    if n < 1e-12:
        raise ValueError(f"{name}: must be a nonzero direction vector")
    return _frozen(arr / n)


def quaternion(name: str, value) -> np.ndarray:
    """A unit quaternion (w, x, y, z), norm within 1e-6 of 1, renormalised (read-only copy)."""
    arr = _finite(name, value, (4,), " (w, x, y, z)")
    n = np.linalg.norm(arr)
    if abs(n - 1.0) > 1e-6:
        raise ValueError(f"{name}: quaternion must have unit norm (got norm {n})")
    return _frozen(arr / n)


def positive(name: str, value) -> float:
    """A finite float > 0."""
    v = float(value)
    check_finite(name, v)
    if not v > 0:
        raise ValueError(f"{name}: must be > 0, got {v}")
    return v


def surface_mesh(name: str, vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """A solid's triangle surface: vertices (n >= 4, 3) float64 with volume-spanning extent,
    faces (m >= 4, 3) int64 indices into them (read-only copies)."""
    v = np.array(vertices, dtype=np.float64, copy=True)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
        raise ValueError(f"{name}.vertices: expected shape (n >= 4, 3), got {v.shape}")
    check_finite(f"{name}.vertices", v)
    f = np.array(faces, copy=True)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 4:
        raise ValueError(f"{name}.faces: expected shape (m >= 4, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{name}.faces: must be integers, got dtype {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError(f"{name}.faces: indices must lie in [0, {v.shape[0] - 1}]")
    extent = np.ptp(v, axis=0)
    if np.sort(extent)[0] <= 0:
        raise ValueError(f"{name}.vertices: flat point set (extent {extent}); a solid is needed")
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f
