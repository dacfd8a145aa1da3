"""Structured tetrahedral grids: every cube cell split into six tets along its main
diagonal (Freudenthal / Kuhn triangulation); neighbouring cells share faces exactly."""
from __future__ import annotations

from itertools import permutations

import numpy as np


def lattice_points(lo, hi, counts) -> np.ndarray:
    """Lattice points, shape ((nx+1)(ny+1)(nz+1), 3), x slowest, of the box [lo, hi] [m]
    split into ``counts`` (nx, ny, nz) cells."""
    axes = [np.linspace(lo[d], hi[d], int(counts[d]) + 1) for d in range(3)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])


def grid_tets(counts) -> np.ndarray:
    """Tets (6 nx ny nz, 4) int64 over the lattice of ``lattice_points`` (orientation not
    normalised: pass through ``rbadv.mesh.tetmesh.orient_tets``)."""
    nx, ny, nz = (int(c) for c in counts)
    stride = np.array([(ny + 1) * (nz + 1), nz + 1, 1], dtype=np.int64)
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    base = (np.stack([i.ravel(), j.ravel(), k.ravel()], 1) * stride).sum(1)
    local = []
    for p in permutations(range(3)):
        a = np.zeros(3, dtype=np.int64)
        path = [a.copy()]
        for axis in p:
            a[axis] += 1
            path.append(a.copy())
        local.append([int((q * stride).sum()) for q in path])
    local = np.array(local, dtype=np.int64)  # (6, 4)
    return (base[:, None, None] + local[None, :, :]).reshape(-1, 4)
