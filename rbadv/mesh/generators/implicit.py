"""Implicit solids (negative inside) and their surfaces: smooth unions of ellipsoids,
marching tetrahedra on a Freudenthal grid, projection of points onto the zero level set."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from rbadv.mesh.generators.grid import grid_tets, lattice_points

Field = Callable[[np.ndarray], np.ndarray]
"""f(points (N, 3) [m]) -> values (N,) [m]: < 0 inside, > 0 outside"""


@dataclass(frozen=True)
class Ellipsoid:
    """An ellipsoid: ``centre`` (3,) [m], semi-axes ``radii`` (3,) [m] along the columns of
    the rotation ``axes`` (3, 3) (identity: axis aligned)."""

    centre: tuple
    radii: tuple
    axes: tuple = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Axis-aligned bounding box (lo (3,), hi (3,)) [m]."""
        half = np.sqrt(((np.asarray(self.axes, np.float64) * np.asarray(self.radii)) ** 2).sum(1))
        c = np.asarray(self.centre, np.float64)
        return c - half, c + half

    def sdf(self, p: np.ndarray) -> np.ndarray:
        """Approximate signed distance [m], shape (N,) (exact on the surface's sign, and
        first-order exact near it: Quilez's k0 (k0 - 1) / k1 bound)."""
        q = (p - np.asarray(self.centre)) @ np.asarray(self.axes, np.float64)
        r = np.asarray(self.radii, np.float64)
        k0 = np.linalg.norm(q / r, axis=1)
        k1 = np.linalg.norm(q / r**2, axis=1)
        return np.where(k1 > 0, k0 * (k0 - 1.0) / np.maximum(k1, 1e-300), -r.min())


def rotation(axis, angle: float) -> np.ndarray:
    """Rotation matrix (3, 3) by ``angle`` [rad] about unit-normalised ``axis`` (3,)."""
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


class EllipsoidUnion:
    """Smooth union of ellipsoids as one vectorised field: f(points (N, 3) [m]) -> (N,) [m]."""

    def __init__(self, parts: list[Ellipsoid], blend: float):
        self.centres = np.array([e.centre for e in parts], np.float64)  # (K, 3)
        self.axes = np.array([e.axes for e in parts], np.float64)  # (K, 3, 3)
        self.radii = np.array([e.radii for e in parts], np.float64)  # (K, 3)
        self.blend = float(blend)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        d = p[None, :, :] - self.centres[:, None, :]  # (K, N, 3)
        q = np.matmul(d, self.axes)
        r = self.radii[:, None, :]
        k0 = np.sqrt(((q / r) ** 2).sum(2))
        k1 = np.sqrt(((q / r**2) ** 2).sum(2))
        sdf = np.where(k1 > 0, k0 * (k0 - 1.0) / np.maximum(k1, 1e-300), -self.radii.min(1)[:, None])
        return smooth_union(list(sdf), self.blend)


def smooth_union(values: list[np.ndarray], blend: float) -> np.ndarray:
    """Polynomial smooth minimum of several fields, blending radius ``blend`` [m]."""
    d = values[0]
    for b in values[1:]:
        h = np.clip(0.5 + 0.5 * (b - d) / blend, 0.0, 1.0)
        d = b * (1 - h) + d * h - blend * h * (1 - h)
    return d


def gradient(field: Field, p: np.ndarray, step: float) -> np.ndarray:
    """Central-difference gradient (N, 3) of ``field`` at ``p`` (N, 3), step [m]."""
    g = np.empty_like(p)
    for d in range(3):
        e = np.zeros(3)
        e[d] = step
        g[:, d] = (field(p + e) - field(p - e)) / (2 * step)
    return g


def project(field: Field, p: np.ndarray, step: float, iterations: int = 6) -> np.ndarray:
    """Move points (N, 3) onto the zero level set by Newton steps along the gradient
    (stops early once every |f| < 1e-4 step [m])."""
    x = np.array(p, dtype=np.float64, copy=True)
    for _ in range(iterations):
        f = field(x)
        if np.abs(f).max(initial=0.0) < 1e-4 * step:
            break
        g = gradient(field, x, step)
        gg = np.maximum((g * g).sum(1), 1e-30)
        x -= (f / gg)[:, None] * g
    if not np.isfinite(x).all():
        raise RuntimeError("project: non-finite point while projecting onto the surface")
    return x


def marching_tetrahedra(field: Field, lo, hi, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Closed outward triangle surface of {field < 0} inside the box [lo, hi] [m].

    The box is cut into cubes of about ``spacing`` [m], each into six tets; one vertex per
    crossed lattice edge, so the result is a closed 2-manifold whenever the solid stays
    inside the box (lattice values exactly 0 are nudged outside). Vertices are linear
    interpolations (not yet projected); tiny triangles occur.
    """
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    counts = np.maximum(1, np.ceil((hi - lo) / spacing).astype(int))
    pts = lattice_points(lo, hi, counts)
    f = field(pts)
    if not np.isfinite(f).all():
        raise RuntimeError("marching_tetrahedra: field is not finite on the lattice")
    border = np.zeros(tuple(counts + 1), bool)
    border[[0, -1], :, :] = border[:, [0, -1], :] = border[:, :, [0, -1]] = True
    if (f.reshape(counts + 1)[border] <= 0).any():
        raise RuntimeError("marching_tetrahedra: the solid touches the bounding box")
    f = np.where(f == 0.0, 1e-12 * spacing, f)
    tets = grid_tets(counts)
    inside = f[tets] < 0
    n_in = inside.sum(1)
    tris_edges = []  # per triangle: three (a, b) lattice edges, a inside, b outside
    for n in (1, 2, 3):
        sel = tets[n_in == n]
        ins = inside[n_in == n]
        order = np.argsort(~ins, axis=1, kind="stable")  # inside vertices first
        s = np.take_along_axis(sel, order, 1)
        if n == 1:
            a = s[:, 0]
            tris_edges.append(np.stack([np.stack([a, s[:, k]], 1) for k in (1, 2, 3)], 1))
        elif n == 3:
            b = s[:, 3]
            tris_edges.append(np.stack([np.stack([s[:, k], b], 1) for k in (0, 1, 2)], 1))
        else:
            a0, a1, b0, b1 = s[:, 0], s[:, 1], s[:, 2], s[:, 3]
            e00, e01 = np.stack([a0, b0], 1), np.stack([a0, b1], 1)
            e10, e11 = np.stack([a1, b0], 1), np.stack([a1, b1], 1)
            # quad e00-e01-e11-e10 (a cycle around the tet's middle section)
            tris_edges.append(np.stack([e00, e01, e11], 1))
            tris_edges.append(np.stack([e00, e11, e10], 1))
    te = np.concatenate(tris_edges)  # (F, 3, 2)
    keys = te[:, :, 0] * len(pts) + te[:, :, 1]
    uniq, inv = np.unique(keys.ravel(), return_inverse=True)
    ea, eb = uniq // len(pts), uniq % len(pts)
    t = f[ea] / (f[ea] - f[eb])
    t = np.clip(t, 1e-6, 1 - 1e-6)
    verts = pts[ea] + t[:, None] * (pts[eb] - pts[ea])
    faces = inv.reshape(-1, 3).astype(np.int64)
    # orient: the normal must point from the inside lattice points to the outside ones
    tri = verts[faces]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out_dir = (pts[te[:, :, 1]] - pts[te[:, :, 0]]).sum(1)
    flip = (nrm * out_dir).sum(1) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return verts, faces
