"""Tet meshes of a user's surface file (OBJ/PLY/STL/OFF...), repaired on request.

The file is read by ``rbadv.mesh.tetmesh.load_surface``: coincident vertices welded (a textured OBJ splits
them along UV seams), then checked closed and free of self-intersections. A scan with holes or
self-intersections is refused unless the scene asks for ``repair = true`` in the mesh table; then
MeshFix (pymeshfix) closes it and TetGen meshes the result as usual. Why MeshFix + TetGen and not
fTetWild (pytetwild), with the measurements: docs/reliability.md. What was done is in the mesh's
``metadata["surface"]`` and, when anything was changed, one line on stderr.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from rbadv.mesh.tetmesh import TetMesh

from rbadv.mesh.io import load_surface
from rbadv.mesh.checks import check_target_tets
from rbadv.mesh.fit import finish
from rbadv.mesh.quality import DEFAULT_BOUND, QualityBound
from rbadv.mesh.tetgen import surface_volume, tetrahedralize_to_target


def from_surface_file(path: str | Path, target_tets: int = 5000, repair: bool = False, *,
                      bound: QualityBound = DEFAULT_BOUND) -> TetMesh:
    """Tet mesh of the closed surface in ``path`` (``rbadv.mesh.tetmesh.load_surface``; coordinates [m]
    kept as in the file: no re-centring), about ``target_tets`` tets (±15 %).

    ``repair``: a surface with holes or self-intersections is repaired (MeshFix) instead of
    refused. The surface is used as given otherwise (TetGen may split its triangles for
    quality), so a target below what TetGen needs for that surface raises ValueError;
    inward-facing triangles are flipped. Quality bound: ``bound`` (default
    ``quality.DEFAULT_BOUND``). ``metadata["surface"]``: the weld/repair record, with the tet
    mesh's volume and its change from the surface's.
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"path: {str(path)!r} is not a file (allowed: an existing OBJ/PLY/STL/OFF surface)")
    if not isinstance(repair, (bool, np.bool_)):
        raise ValueError(f"repair: {repair!r} is not true/false (allowed: true, false)")
    check_target_tets(target_tets)
    v, f, rec = load_surface(p, repair=bool(repair))
    vol = surface_volume(v, f)
    if vol < 0:
        f = f[:, [0, 2, 1]]
    mesh = tetrahedralize_to_target(v, np.asarray(f, np.int64), target_tets)
    mesh = finish(mesh, target_tets, name=f"surface {p.name}", bound=bound)
    tet_vol = float(mesh.volumes.sum())
    rec.update(surface_volume_m3=abs(vol), tet_volume_m3=tet_vol,
               tet_volume_change=(tet_vol - abs(vol)) / abs(vol) if vol else None)
    mesh.metadata["surface"] = rec
    notes = []
    if rec["vertices_welded"]:
        notes.append(f"welded {rec['vertices_welded']} coincident vertices (duplicates, texture or normal seams)")
    if rec["repaired"]:
        r = rec["repair"]
        change = "" if r["volume_change"] is None else f", volume {100 * r['volume_change']:+.2f}%"
        notes.append(f"repaired with MeshFix ({r['problems']}; {r['faces_in']} -> {r['faces_out']} faces{change})")
    if notes:
        print(f"rbadv: {p}: " + "; ".join(notes), file=sys.stderr)
    return mesh
