"""Tetrahedral meshes: container, orientation, surface extraction, validation, file I/O.

A ``TetMesh`` holds rest positions ``vertices`` (N, 3) float64 [m] and ``tets`` (T, 4)
int64, every tet positively oriented (det[x1-x0, x2-x0, x3-x0] > 0). The outward surface
(triangles whose normals point out of the solid) and its edges are derived once.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# tet faces opposite vertex 0,1,2,3, ordered so that for a positive tet the normal points out
_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)


def signed_volumes(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volume of each tet [m^3], shape (T,): positive for positive orientation."""
    x = vertices[tets]
    d = x[:, 1:] - x[:, :1]
    return np.linalg.det(d) / 6.0


def orient_tets(vertices: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Return a copy of ``tets`` with negatively oriented tets flipped (swap vertices 2, 3)."""
    t = np.array(tets, dtype=np.int64, copy=True)
    neg = signed_volumes(vertices, t) < 0
    t[neg, 2], t[neg, 3] = tets[neg, 3], tets[neg, 2]
    return t


def surface_faces(tets: np.ndarray) -> np.ndarray:
    """Boundary triangles (faces belonging to exactly one tet), outward for positive tets."""
    faces = tets[:, _TET_FACES].reshape(-1, 3)
    key = np.sort(faces, axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[counts[inv.ravel()] == 1]


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges of a triangle list, shape (E, 2), sorted per row."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


@dataclass
class TetMesh:
    """A tetrahedral mesh at rest."""

    vertices: np.ndarray
    """rest positions [m], shape (N, 3), float64"""
    tets: np.ndarray
    """tetrahedra, shape (T, 4), int64, positively oriented"""
    faces: np.ndarray = field(init=False)
    """outward boundary triangles, shape (F, 3), int64"""
    edges: np.ndarray = field(init=False)
    """boundary edges, shape (E, 2), int64"""
    metadata: dict = field(default_factory=dict, compare=False)
    """how the mesh was made, JSON-ready (e.g. a surface file's weld and repair record:
    ``rbadv.meshgen.from_file``); kept by the mesh cache"""

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        self.tets = np.ascontiguousarray(self.tets, dtype=np.int64)
        self.faces = surface_faces(self.tets)
        self.edges = unique_edges(self.faces)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_tets(self) -> int:
        return int(self.tets.shape[0])

    @property
    def volumes(self) -> np.ndarray:
        """rest volume of each tet [m^3], shape (T,)"""
        return signed_volumes(self.vertices, self.tets)

    @property
    def surface_vertices(self) -> np.ndarray:
        """ids of vertices on the boundary, sorted"""
        return np.unique(self.faces)

    def bounding_box_diagonal(self) -> float:
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))

    def transformed(self, rotation: np.ndarray | None = None, translation=None) -> "TetMesh":
        """A copy moved rigidly: x -> R x + t (R must be a rotation)."""
        v = self.vertices
        if rotation is not None:
            v = v @ np.asarray(rotation, dtype=np.float64).T
        if translation is not None:
            v = v + np.asarray(translation, dtype=np.float64)
        return TetMesh(v, self.tets.copy(), metadata=dict(self.metadata))


def validate_mesh(mesh: TetMesh, *, name: str = "mesh", rel_volume_tol: float = 1e-12) -> None:
    """Raise ValueError for NaN vertices, bad indices, degenerate or inverted tets, or a
    surface that is not a closed 2-manifold (every boundary edge in exactly two faces)."""
    v, t = mesh.vertices, mesh.tets
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"{name}.vertices: expected shape (N, 3), got {v.shape}")
    if t.ndim != 2 or t.shape[1] != 4:
        raise ValueError(f"{name}.tets: expected shape (T, 4), got {t.shape}")
    if len(t) == 0:
        raise ValueError(f"{name}.tets: mesh has no tetrahedra (allowed: at least 1)")
    if not np.isfinite(v).all():
        raise ValueError(f"{name}.vertices: contains NaN or Inf (allowed: finite values)")
    if t.min() < 0 or t.max() >= len(v):
        raise ValueError(f"{name}.tets: vertex index out of range (allowed: 0..{len(v) - 1})")
    if (np.sort(t, axis=1)[:, 1:] == np.sort(t, axis=1)[:, :-1]).any():
        raise ValueError(f"{name}.tets: a tet repeats a vertex (degenerate)")
    vol = signed_volumes(v, t)
    scale = mesh.bounding_box_diagonal() ** 3
    tiny = np.abs(vol) <= rel_volume_tol * scale
    if tiny.any():
        raise ValueError(
            f"{name}.tets: {int(tiny.sum())} degenerate tets (|volume| <= {rel_volume_tol:g} * diag^3),"
            f" first index {int(np.flatnonzero(tiny)[0])}"
        )
    if (vol < 0).any():
        raise ValueError(
            f"{name}.tets: {int((vol < 0).sum())} inverted tets (negative volume; allowed: positive"
            f" orientation), first index {int(np.flatnonzero(vol < 0)[0])}; use orient_tets()"
        )
    f = mesh.faces
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    if (counts != 2).any():
        raise ValueError(
            f"{name}: surface is not a closed 2-manifold ({int((counts != 2).sum())} boundary edges"
            " not shared by exactly two faces)"
        )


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


def tetrahedralize(
    surface_vertices: np.ndarray,
    surface_faces: np.ndarray,
    *,
    max_volume: float | None = None,
    min_ratio: float = 1.5,
) -> TetMesh:
    """Tetrahedralise a closed triangle surface with TetGen (quality mesh, ``-pq``).

    ``max_volume`` [m^3] bounds tet volumes (smaller -> more tets); the surface is kept
    (no Steiner points on it beyond TetGen's quality refinement).
    """
    import tetgen

    tg = tetgen.TetGen(np.asarray(surface_vertices, np.float64), np.asarray(surface_faces, np.int32))
    kw = dict(order=1, mindihedral=10.0, minratio=min_ratio, quality=True, verbose=0)
    if max_volume is not None:
        if not (np.isfinite(max_volume) and max_volume > 0):
            raise ValueError(f"max_volume: {max_volume!r} outside the allowed range (0, inf) m^3")
        kw["maxvolume"] = float(max_volume)
        kw["fixedvolume"] = True  # the tetgen wrapper ignores maxvolume without it
    out = tg.tetrahedralize(**kw)
    v, t = out[0], out[1]
    v = np.asarray(v, np.float64)
    t = np.asarray(t, np.int64)
    mesh = TetMesh(v, orient_tets(v, t))
    return mesh


REPAIR_HINT = "a scan with holes or self-intersections can be repaired: repair = true in the mesh table"


def _boundary_counts(faces: np.ndarray) -> tuple[int, int]:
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


def _component_sizes(vertices: np.ndarray, faces: np.ndarray) -> list[int]:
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
    open0, nonmanifold0 = _boundary_counts(f)
    sizes = _component_sizes(v, f)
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
    open1, nonmanifold1 = _boundary_counts(f2)
    crossing = self_intersections(v2, f2)
    if open1 or nonmanifold1 or crossing:
        raise ValueError(f"surface: MeshFix could not close it ({open1} open and {nonmanifold1} non-manifold edges,"
                         f" {crossing} intersecting triangles remain) (allowed: a surface MeshFix can repair)")
    return v2, f2, rec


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
    open_e, nonmanifold = _boundary_counts(f)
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
        from rbadv.meshgen.sizing import surface_volume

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
