"""Surface repair (pymeshfix): holes closed, self-intersections counted and removed."""
from __future__ import annotations

import numpy as np



REPAIR_HINT = "a scan with holes or self-intersections can be repaired: repair = true in the mesh table"


def boundary_counts(faces: np.ndarray) -> tuple[int, int]:
    """(edges used by one face, edges used by more than two) of a triangle list."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return int((counts == 1).sum()), int((counts > 2).sum())


def self_intersections(vertices: np.ndarray, faces: np.ndarray) -> int:
    """Number of triangles that intersect another triangle of the surface (pymeshfix's
    ``select_intersecting_triangles``; coincident edges and vertices that are not shared
    simplices count). TetGen 0.8.4 aborts the whole process on such input (a malloc error:
    docs/reliability.md §4), so it is checked before TetGen is called."""
    import pymeshfix

    tm = pymeshfix.PyTMesh()
    tm.set_quiet(True)
    tm.load_array(np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int32))
    return int(len(tm.select_intersecting_triangles()))


def _flush_c_stdio() -> None:
    import ctypes

    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # pragma: no cover - no C library handle
        pass


MAX_DROPPED_PART = 0.01
"""largest share of the faces a part other than the largest may hold for :func:`repair_surface`"""


def component_sizes(vertices: np.ndarray, faces: np.ndarray) -> list[int]:
    """Face counts of the surface's edge-connected parts, largest first."""
    import trimesh

    tm = trimesh.Trimesh(vertices, faces, process=False)
    parts = trimesh.graph.connected_components(tm.face_adjacency, nodes=np.arange(len(faces)), min_len=1)
    return sorted((len(c) for c in parts), reverse=True)


def repair_surface(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
    """A closed, self-intersection-free surface from a scan with holes or self-intersections, by
    MeshFix (``pymeshfix.clean_from_arrays``: keeps the largest connected component, fills every
    hole, removes intersections and degeneracies). Parts other than the largest may hold at most
    :data:`MAX_DROPPED_PART` of the faces (ValueError otherwise: MeshFix would drop them). MeshFix
    may print "could not fix everything" and still return a closed surface, so the result is
    checked here (watertight, no self-intersection): ValueError if it is not. Returns (V, F,
    record)."""
    import os
    import sys

    import pymeshfix

    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int32)
    open0, nonmanifold0 = boundary_counts(f)
    sizes = component_sizes(v, f)
    if len(sizes) > 1 and sizes[1] > MAX_DROPPED_PART * len(f):
        # MeshFix keeps only the largest part, so overlapping closed parts would lose the others'
        # volume (docs/reliability.md §4). Specks of a scan (<= 1 %) may go.
        raise ValueError(f"surface: {len(sizes)} separate parts ({', '.join(str(n) for n in sizes[:4])} faces):"
                         " MeshFix keeps only the largest (allowed: one connected surface, plus specks of at most"
                         f" {MAX_DROPPED_PART:.0%} of the faces; join overlapping parts into one closed surface first)")
    # MeshFix prints "could not fix everything" (on stderr) even when its result is closed: the
    # result is checked below instead, and the C streams stay clean (stdout carries --json)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        v2, f2 = pymeshfix.clean_from_arrays(v, f)
    finally:
        _flush_c_stdio()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, null):
            os.close(fd)
    v2 = np.asarray(v2, np.float64)
    f2 = np.asarray(f2, np.int64)
    rec = dict(tool=f"pymeshfix {pymeshfix.__version__} clean_from_arrays", vertices_in=int(len(v)),
               faces_in=int(len(f)), boundary_edges_in=open0, nonmanifold_edges_in=nonmanifold0,
               parts_dropped=len(sizes) - 1, faces_in_dropped_parts=int(sum(sizes[1:])),
               vertices_out=int(len(v2)), faces_out=int(len(f2)))
    if len(f2) < 4:
        raise ValueError(f"surface: MeshFix left {len(f2)} faces of {len(f)} (allowed: a repairable surface)")
    open1, nonmanifold1 = boundary_counts(f2)
    crossing = self_intersections(v2, f2)
    if open1 or nonmanifold1 or crossing:
        raise ValueError(f"surface: MeshFix could not close it ({open1} open and {nonmanifold1} non-manifold edges,"
                         f" {crossing} intersecting triangles remain) (allowed: a surface MeshFix can repair)")
    return v2, f2, rec
