"""Mesh files: tet meshes (meshio) and triangle surfaces (trimesh) read and written."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rbadv.mesh.repair import REPAIR_HINT, boundary_counts, repair_surface, self_intersections
from rbadv.mesh.tetmesh import TetMesh, orient_tets



LARGE_SURFACE = 200_000
"""faces above which reading a surface says what it is doing first"""


def read_tet_mesh(path: str | Path) -> TetMesh:
    """Read a volume mesh with tetra cells through meshio (e.g. .msh, .vtu, .mesh)."""
    import meshio

    m = meshio.read(str(path))
    tets = [c.data for c in m.cells if c.type == "tetra"]
    if not tets:
        raise ValueError(f"{path}: no tetra cells (allowed: a tetrahedral volume mesh)")
    v = np.asarray(m.points, dtype=np.float64)[:, :3]
    t = np.concatenate(tets).astype(np.int64)
    return TetMesh(v, orient_tets(v, t))


def write_tet_mesh(path: str | Path, mesh: TetMesh) -> None:
    """Write a tet mesh through meshio (format from the suffix)."""
    import meshio

    meshio.write(str(path), meshio.Mesh(mesh.vertices, [("tetra", mesh.tets)]))


def load_surface(path: str | Path, *, repair: bool = False) -> tuple[np.ndarray, np.ndarray, dict]:
    """Read a triangle surface (OBJ/PLY/STL/OFF...) through trimesh and check that TetGen can
    mesh it; returns (vertices (N, 3) float64, faces (F, 3) int64, record).

    Coincident vertices are welded first, whatever their texture coordinates or normals
    (trimesh's ``merge_vertices(merge_tex=True, merge_norm=True)``: a textured OBJ splits its
    vertices along UV seams and reads as open otherwise); degenerate and duplicate faces and
    unused vertices are dropped. The surface must then be closed (every edge in exactly two
    faces) and free of self-intersections; with ``repair`` a surface that is not is repaired
    by :func:`repair_surface` (MeshFix) instead of refused. ``record`` says what was done:
    vertices_in_file, vertices_unused, faces_in_file, vertices_welded, faces_dropped, and with a repair its
    ``repair`` record plus the enclosed volume before (holes left open: approximate) and after.
    ValueError names the file and, for a surface that could be repaired, how to ask for it.
    """
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{path}: no such file (allowed: an OBJ/PLY/STL/OFF surface file)")
    try:
        tm = trimesh.load(str(p), force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ValueError(f"{path}: not a readable surface file ({type(exc).__name__}: {exc})"
                         " (allowed: an OBJ/PLY/STL/OFF triangle surface)") from None
    if not isinstance(tm, trimesh.Trimesh) or len(tm.faces) == 0:
        raise ValueError(f"{path}: holds no triangles (allowed: an OBJ/PLY/STL/OFF triangle surface)")
    n_v, n_f = int(len(tm.vertices)), int(len(tm.faces))
    if n_f > LARGE_SURFACE:
        import sys

        print(f"rbadv: {path}: {n_f} faces: welding and checking them (about 15 s a million faces)",
              file=sys.stderr, flush=True)
    if not np.isfinite(np.asarray(tm.vertices)).all():
        raise ValueError(f"{path}: vertices contain NaN or Inf (allowed: finite coordinates)")
    tm.remove_unreferenced_vertices()
    n_used = int(len(tm.vertices))
    tm.merge_vertices(merge_tex=True, merge_norm=True)
    welded = n_used - int(len(tm.vertices))
    tm.update_faces(tm.nondegenerate_faces())
    tm.update_faces(tm.unique_faces())
    tm.remove_unreferenced_vertices()
    v = np.asarray(tm.vertices, np.float64)
    f = np.asarray(tm.faces, np.int64)
    rec = dict(path=str(p), vertices_in_file=n_v, vertices_unused=n_v - n_used, faces_in_file=n_f, vertices_welded=welded,
               faces_dropped=n_f - int(len(f)), repaired=False)
    if len(f) < 4:
        raise ValueError(f"{path}: {len(f)} usable triangles (allowed: a closed triangle surface)")
    if not repair:
        from rbadv.mesh.repair import component_sizes

        sizes = component_sizes(v, f)
        if len(sizes) > 1:
            raise ValueError(f"{path}: {len(sizes)} separate parts ({', '.join(str(n) for n in sizes[:4])} faces)"
                             " (allowed: one connected closed surface; join the parts into one first)")
    open_e, nonmanifold = boundary_counts(f)
    problems = []
    if open_e or nonmanifold:
        problems.append(f"{open_e} open edges (holes) and {nonmanifold} edges in more than two faces")
    crossing = 0 if problems else self_intersections(v, f)
    if crossing:
        problems.append(f"{crossing} triangles intersect another")
    if problems:
        what = f"surface is not watertight or intersects itself ({'; '.join(problems)}"
        what += f", after welding {welded} coincident vertices)" if welded else ")"
        if not repair:
            raise ValueError(f"{path}: {what} (allowed: a closed triangle surface; {REPAIR_HINT})")
        from rbadv.mesh.tetgen import surface_volume

        vol0 = abs(surface_volume(v, f))
        v, f, rep = repair_surface(v, f)
        vol1 = abs(surface_volume(v, f))
        rep.update(problems="; ".join(problems), volume_before_m3=vol0, volume_after_m3=vol1,
                   volume_change=(vol1 - vol0) / vol0 if vol0 > 0 else None)
        rec.update(repaired=True, repair=rep)
    return v, f, rec


def read_surface(path: str | Path, *, repair: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of :func:`load_surface` (welded, checked, repaired on request)."""
    v, f, _ = load_surface(path, repair=repair)
    return v, f
