"""Tet meshes of a user's closed surface file (OBJ/PLY/STL/OFF...)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rbadv.mesh import TetMesh, read_surface
from rbadv.meshgen.checks import check_target_tets
from rbadv.meshgen.fit import finish
from rbadv.meshgen.quality import DEFAULT_BOUND, QualityBound
from rbadv.meshgen.sizing import surface_volume, tetrahedralize_to_target


def from_surface_file(path: str | Path, target_tets: int = 5000, *, bound: QualityBound = DEFAULT_BOUND) -> TetMesh:
    """Tet mesh of the closed surface in ``path`` (read by ``rbadv.mesh.read_surface``,
    coordinates [m] kept as in the file: no re-centring), about ``target_tets`` tets
    (±15 %).

    The surface is used as given (TetGen may split its triangles for quality), so a
    target below what TetGen needs for that surface raises ValueError; inward-facing
    triangles are flipped. Quality bound: ``bound`` (default ``quality.DEFAULT_BOUND``).
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"path: {str(path)!r} is not a file (allowed: an existing OBJ/PLY/STL/OFF surface)")
    check_target_tets(target_tets)
    v, f = read_surface(p)
    if surface_volume(v, f) < 0:
        f = f[:, [0, 2, 1]]
    mesh = tetrahedralize_to_target(v, np.asarray(f, np.int64), target_tets)
    return finish(mesh, target_tets, name=f"surface {p.name}", bound=bound)
