"""Small meshes and scenes for the simulator tests (independent of rbadv.mesh.generators)."""
from __future__ import annotations

import numpy as np
import trimesh

from rbadv.mesh.tetmesh import TetMesh, orient_tets

from rbadv.mesh.tetgen import tetrahedralize

# Kuhn split of a cube into 6 tets (conforming across neighbouring cubes)
_KUHN = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]])


def grid_box(size=(0.1, 0.1, 0.1), cells=(2, 2, 2), origin=(0.0, 0.0, 0.0)) -> TetMesh:
    """A structured tet mesh of a box [origin, origin + size] with 6 tets per cell."""
    nx, ny, nz = cells
    xs = [np.linspace(0, s, n + 1) + o for s, n, o in zip(size, cells, origin)]
    X, Y, Z = np.meshgrid(*xs, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    idx = np.arange(V.shape[0]).reshape(nx + 1, ny + 1, nz + 1)
    tets = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                c = [idx[i + a, j + b, k + d] for a in (0, 1) for b in (0, 1) for d in (0, 1)]
                c = np.array(c)[[0, 4, 2, 6, 1, 5, 3, 7]]  # corner bit order x, y, z -> 0..7
                tets.append(c[_KUHN])
    T = np.concatenate(tets)
    return TetMesh(V, orient_tets(V, T))


def ball(radius=0.05, subdivisions=1, max_volume=None, center=(0.0, 0.0, 0.0)) -> TetMesh:
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    m = tetrahedralize(s.vertices, s.faces, max_volume=max_volume)
    return m.transformed(translation=np.asarray(center, float))
