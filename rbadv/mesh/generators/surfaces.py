"""Closed triangle surfaces built directly (no boolean engine): sphere, box, star prism,
body of revolution. Each returns ``(vertices (N, 3) float64 [m], faces (F, 3) int64)``
with outward (counter-clockwise seen from outside) faces, a closed 2-manifold.
"""
from __future__ import annotations

import numpy as np

_PHI = (1.0 + np.sqrt(5.0)) / 2.0
_ICO_V = np.array(
    [[-1, _PHI, 0], [1, _PHI, 0], [-1, -_PHI, 0], [1, -_PHI, 0],
     [0, -1, _PHI], [0, 1, _PHI], [0, -1, -_PHI], [0, 1, -_PHI],
     [_PHI, 0, -1], [_PHI, 0, 1], [-_PHI, 0, -1], [-_PHI, 0, 1]],
    dtype=np.float64,
)
_ICO_F = np.array(
    [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11],
     [1, 5, 9], [5, 11, 4], [11, 10, 2], [10, 7, 6], [7, 1, 8],
     [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
     [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]],
    dtype=np.int64,
)


def _merge_close(points: np.ndarray, faces: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge duplicate points (within ``tol`` [same unit as points]) deterministically: the
    first occurrence is kept, faces are re-indexed."""
    key = np.round(points / tol).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first)  # keep first-occurrence order
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return points[first[order]], rank[inv.ravel()][faces]


def subdivide_triangles(corners: np.ndarray, faces: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Split each triangle of (corners (M, 3), faces (F, 3)) into n^2 congruent triangles
    (frequency ``n``), merging shared points; orientation is kept."""
    ij = [(i, j) for i in range(n + 1) for j in range(n + 1 - i)]
    index = {p: k for k, p in enumerate(ij)}
    bary = np.array([[1.0 - (i + j) / n, i / n, j / n] for i, j in ij])
    local = []
    for i in range(n):
        for j in range(n - i):
            local.append((index[(i, j)], index[(i + 1, j)], index[(i, j + 1)]))
            if i + j < n - 1:
                local.append((index[(i + 1, j)], index[(i + 1, j + 1)], index[(i, j + 1)]))
    local = np.array(local, dtype=np.int64)
    pts = np.einsum("kb,fbd->fkd", bary, corners[faces]).reshape(-1, 3)
    tri = (local[None, :, :] + (np.arange(len(faces)) * len(ij))[:, None, None]).reshape(-1, 3)
    scale = float(np.abs(corners).max()) or 1.0
    return _merge_close(pts, tri, 1e-9 * scale)


def geodesic_sphere(radius: float, frequency: int) -> tuple[np.ndarray, np.ndarray]:
    """Class-I geodesic sphere: the icosahedron, each face split with ``frequency`` n,
    projected onto the sphere of ``radius`` [m]: 10 n^2 + 2 vertices, 20 n^2 faces."""
    v, f = subdivide_triangles(_ICO_V, _ICO_F, int(frequency))
    v = v / np.linalg.norm(v, axis=1, keepdims=True) * radius
    return v, f


def box_surface(size, counts) -> tuple[np.ndarray, np.ndarray]:
    """Surface of the axis-aligned box of ``size`` (3,) [m] centred at the origin, each
    face a grid of ``counts`` (3,) cells per axis, every quad split into two triangles."""
    size = np.asarray(size, np.float64)
    counts = [int(c) for c in counts]
    tris, pts = [], []
    offset = 0
    for axis in range(3):
        a, b = [(axis + 1) % 3, (axis + 2) % 3]
        na, nb = counts[a], counts[b]
        ua = np.linspace(-size[a] / 2, size[a] / 2, na + 1)
        ub = np.linspace(-size[b] / 2, size[b] / 2, nb + 1)
        A, B = np.meshgrid(ua, ub, indexing="ij")
        for sign in (-1.0, 1.0):
            p = np.zeros((A.size, 3))
            p[:, a], p[:, b] = A.ravel(), B.ravel()
            p[:, axis] = sign * size[axis] / 2
            idx = np.arange(A.size).reshape(na + 1, nb + 1) + offset
            q00, q10 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
            q01, q11 = idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
            # (a, b, axis) is right-handed, so (q00, q10, q11) faces +axis
            t = np.concatenate([np.stack([q00, q10, q11], 1), np.stack([q00, q11, q01], 1)])
            if sign < 0:
                t = t[:, [0, 2, 1]]
            tris.append(t)
            pts.append(p)
            offset += A.size
    return _merge_close(np.concatenate(pts), np.concatenate(tris), 1e-9 * float(size.max()))


def star_polygon(radius: float, inner_radius: float, points: int) -> np.ndarray:
    """Corners of a star polygon, shape (2 * points, 2) [m], counter-clockwise, first tip
    on +x: tips at ``radius``, notches at ``inner_radius``."""
    k = np.arange(2 * points)
    ang = np.pi * k / points
    r = np.where(k % 2 == 0, radius, inner_radius)
    return np.stack([r * np.cos(ang), r * np.sin(ang)], 1)


def star_prism(radius: float, inner_radius: float, points: int, thickness: float,
               frequency: int, layers: int) -> tuple[np.ndarray, np.ndarray]:
    """Extruded star polygon, centred at the origin, extruded along z over ``thickness`` [m].

    Each cap is the central polygon (``points`` triangles centre-notch-notch) plus one
    triangle per tip, each split with ``frequency``; the side wall has ``layers`` rows.
    """
    poly = star_polygon(radius, inner_radius, points)
    nn = 2 * points
    corners2 = np.concatenate([[[0.0, 0.0]], poly])  # 0 = centre, 1 + k = polygon corner k
    faces2 = []
    for i in range(points):
        notch_a = 1 + (2 * i + 1) % nn
        notch_b = 1 + (2 * i + 3) % nn
        tip = 1 + (2 * i + 2) % nn
        faces2.append((0, notch_a, notch_b))  # central polygon, CCW in xy
        faces2.append((notch_a, tip, notch_b))  # tip triangle, CCW in xy
    corners3 = np.concatenate([corners2, np.zeros((len(corners2), 1))], 1)
    cap_v, cap_f = subdivide_triangles(corners3, np.array(faces2), frequency)
    cap_xy = cap_v[:, :2]
    # boundary loop of the cap, in CCW order, sampled like the subdivided edges
    loop = []
    for k in range(nn):
        p0, p1 = poly[k], poly[(k + 1) % nn]
        for s in range(frequency):
            loop.append(p0 + (p1 - p0) * s / frequency)
    loop = np.array(loop)
    m = len(cap_xy)
    z0, z1 = -thickness / 2, thickness / 2
    pts = [np.column_stack([cap_xy, np.full(m, z0)]), np.column_stack([cap_xy, np.full(m, z1)])]
    faces = [cap_f[:, [0, 2, 1]], cap_f + m]  # bottom faces -z, top faces +z
    nl = len(loop)
    base = 2 * m
    for r in range(1, layers):
        z = z0 + thickness * r / layers
        pts.append(np.column_stack([loop, np.full(nl, z)]))
    # ids of loop points per row: row 0 / row `layers` are the caps' boundary points
    d = np.linalg.norm(cap_xy[None, :, :] - loop[:, None, :], axis=2)
    loop_ids = d.argmin(1)
    if d.min(1).max() > 1e-9 * radius:
        raise RuntimeError("star_prism: cap boundary does not match the wall loop")
    rows = [loop_ids] + [base + (r - 1) * nl + np.arange(nl) for r in range(1, layers)] + [loop_ids + m]
    for r in range(layers):
        lo, hi = rows[r], rows[r + 1]
        lo1, hi1 = np.roll(lo, -1), np.roll(hi, -1)
        # loop CCW seen from +z: outward normal of (lo, lo1, hi1) points away from the axis
        faces.append(np.stack([lo, lo1, hi1], 1))
        faces.append(np.stack([lo, hi1, hi], 1))
    return np.concatenate(pts), np.concatenate(faces)


def _ring(x: float, r: float, n: int, phase: float) -> np.ndarray:
    t = phase + 2 * np.pi * np.arange(n) / n
    return np.column_stack([np.full(n, x), r * np.cos(t), r * np.sin(t)])


def revolve_profile(profile: np.ndarray, spacing: float, min_segments: int = 6,
                    stagger: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Body of revolution about the x axis.

    ``profile`` (P, 2) holds (x [m], r [m]) points from one pole (r = 0) to the other
    (r = 0), r > 0 in between. Ring k gets max(min_segments, round(2 pi r_k / spacing))
    points; neighbouring rings are zipped by angle, the poles are single vertices.

    stagger: every other ring turned by half a segment (better-shaped triangles). False:
    every ring has an even count n and its points at angles (j + 1/2) 2 pi / n, so that the
    directions +-y (angles 0 and pi) fall mid-facet on every ring: where two rings of equal
    count meet, the surface there is a planar quad with its normal in the x-y plane. A
    staggered surface is a zig-zag of triangles tilted by about +-pi/(2n) out of that plane,
    and a contact on the equator picks one of them (rigid engines do; see the bat scene).
    """
    prof = np.asarray(profile, np.float64)
    if prof[0, 1] != 0 or prof[-1, 1] != 0 or (prof[1:-1, 1] <= 0).any():
        raise ValueError("profile: radius must be 0 at both ends and > 0 in between")
    pts = [np.array([[prof[0, 0], 0.0, 0.0]])]
    rings = []
    start = 1
    for k in range(1, len(prof) - 1):
        n = max(min_segments, int(round(2 * np.pi * prof[k, 1] / spacing)))
        if stagger:
            phase = (np.pi / n) * (k % 2)  # stagger rings for better triangles
        else:
            n += n % 2
            phase = np.pi / n
        pts.append(_ring(prof[k, 0], prof[k, 1], n, phase))
        rings.append((start, n, phase))
        start += n
    pole_b = start
    pts.append(np.array([[prof[-1, 0], 0.0, 0.0]]))
    faces = []
    # the first pole: fan; normal must point to -x: (pole, i+1, i)
    s, n, _ = rings[0]
    for i in range(n):
        faces.append((0, s + (i + 1) % n, s + i))
    for (s0, n0, p0), (s1, n1, p1) in zip(rings[:-1], rings[1:]):
        faces.extend(_zip_rings(s0, n0, p0, s1, n1, p1))
    s, n, _ = rings[-1]
    for i in range(n):
        faces.append((pole_b, s + i, s + (i + 1) % n))
    return np.concatenate(pts), np.array(faces, dtype=np.int64)


def _zip_rings(s0, n0, p0, s1, n1, p1):
    """Triangles joining ring 0 (at smaller x) and ring 1, outward for a body along +x."""
    a0 = p0 + 2 * np.pi * np.arange(n0 + 1) / n0
    a1 = p1 + 2 * np.pi * np.arange(n1 + 1) / n1
    # walk both rings once around by increasing angle (phases differ by < one step)
    i = j = 0
    out = []
    while i < n0 or j < n1:
        adv0 = j >= n1 or (i < n0 and a0[i + 1] <= a1[j + 1])
        vi, vj = s0 + i % n0, s1 + j % n1
        if adv0:
            out.append((vi, s0 + (i + 1) % n0, vj))
            i += 1
        else:
            out.append((vi, s1 + (j + 1) % n1, vj))
            j += 1
    # angles increase counter-clockwise about +x, so (ring0_i, ring0_i+1, ring1_j) and
    # (ring0_i, ring1_j+1, ring1_j) face away from the axis (checked in the tests)
    return out
