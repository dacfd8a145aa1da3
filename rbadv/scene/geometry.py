"""Static obstacle surfaces: boxes, a torus (the basketball rim) and an open bin.

All return (vertices (n, 3) [m], faces (m, 3)) closed, outward-oriented triangle meshes.
"""
from __future__ import annotations

import numpy as np

_BOX_FACES = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                       [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])


def box_mesh(center, size, rotation=None):
    """A box of edge lengths ``size`` (3,) centred at ``center`` (rotated by ``rotation``)."""
    h = np.asarray(size, float) / 2
    c = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                  [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], float) * h
    if rotation is not None:
        c = c @ np.asarray(rotation).T
    return c + np.asarray(center, float), _BOX_FACES.copy()


def torus_mesh(center, axis, major_radius, minor_radius, segments=48, tube_segments=12):
    """A torus around ``axis`` through ``center``: ring radius ``major_radius``, tube radius ``minor_radius``."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(axis, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    u = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    v = np.linspace(0, 2 * np.pi, tube_segments, endpoint=False)
    U, W = np.meshgrid(u, v, indexing="ij")
    radial = np.cos(U)[..., None] * e1 + np.sin(U)[..., None] * e2
    P = (major_radius + minor_radius * np.cos(W))[..., None] * radial + (minor_radius * np.sin(W))[..., None] * axis
    V = P.reshape(-1, 3) + np.asarray(center, float)
    i, j = np.meshgrid(np.arange(segments), np.arange(tube_segments), indexing="ij")
    a0 = i * tube_segments + j
    a1 = ((i + 1) % segments) * tube_segments + j
    a2 = ((i + 1) % segments) * tube_segments + (j + 1) % tube_segments
    a3 = i * tube_segments + (j + 1) % tube_segments
    F = np.concatenate([np.stack([a0, a1, a2], -1).reshape(-1, 3), np.stack([a0, a2, a3], -1).reshape(-1, 3)])
    return V, F


def bin_mesh(center, inner_size, wall=0.05):
    """An open-top bin: a floor and four walls (boxes) around an inner space of
    ``inner_size`` (3,) whose floor top is at ``center`` z. Its underside is at
    center z - wall: keep that above any analytic plane by more than dhat (ipctk's plane
    contacts also see obstacle vertices)."""
    cx, cy, cz = np.asarray(center, float)
    sx, sy, sz = np.asarray(inner_size, float)
    parts = [((cx, cy, cz - wall / 2), (sx + 2 * wall, sy + 2 * wall, wall)),
             ((cx - sx / 2 - wall / 2, cy, cz + sz / 2), (wall, sy + 2 * wall, sz)),
             ((cx + sx / 2 + wall / 2, cy, cz + sz / 2), (wall, sy + 2 * wall, sz)),
             ((cx, cy - sy / 2 - wall / 2, cz + sz / 2), (sx, wall, sz)),
             ((cx, cy + sy / 2 + wall / 2, cz + sz / 2), (sx, wall, sz))]
    Vs, Fs, off = [], [], 0
    for c, s in parts:
        V, F = box_mesh(c, s)
        Vs.append(V)
        Fs.append(F + off)
        off += len(V)
    return np.concatenate(Vs), np.concatenate(Fs)
