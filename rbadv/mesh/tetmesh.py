"""Tetrahedral meshes: container, orientation, surface extraction, validation.

A ``TetMesh`` holds rest positions ``vertices`` (N, 3) float64 [m] and ``tets`` (T, 4)
int64, every tet positively oriented (det[x1-x0, x2-x0, x3-x0] > 0). The outward surface
(triangles whose normals point out of the solid) and its edges are derived once.
"""
from __future__ import annotations

from dataclasses import dataclass, field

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


def surface_mesh(vertices: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The boundary as a surface of its own: (vertices used by :func:`surface_faces`, those faces
    renumbered into them)."""
    faces = surface_faces(tets)
    used, inverse = np.unique(faces, return_inverse=True)
    return vertices[used], inverse.reshape(faces.shape)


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
    ``rbadv.mesh.generators.from_file``); kept by the mesh cache"""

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


