"""A baseball bat: a body of revolution about the x axis, handle (knob) at x = 0, barrel
towards +x; and the handle vertices the bat scene pins to its prescribed swing."""
from __future__ import annotations

import numpy as np

from rbadv.mesh.tetmesh import TetMesh
from rbadv.mesh.checks import check_positive, check_target_tets
from rbadv.mesh.fit import fit_resolution
from rbadv.mesh.generators.surfaces import revolve_profile

# Profile of the default 0.84 m bat [m]; positions scale with the length, radii do not.
KNOB_RADIUS = 0.021
"""radius of the knob at the handle end [m]"""
HANDLE_RADIUS = 0.012
"""radius of the grip [m]"""
BARREL_RADIUS = 0.033
"""radius of the barrel [m]"""
_KNOB_EDGE = 0.004  # rounding of the knob's end face [m]
_KNOB_FLAT, _KNOB_END = 0.008 / 0.84, 0.035 / 0.84  # knob: constant, then blends into the grip
_TAPER_START, _TAPER_END = 0.30 / 0.84, 0.60 / 0.84  # grip -> barrel
_END_EDGE = 0.008  # rounding of the barrel's flat end face [m]


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def bat_radius(x: np.ndarray, length: float, barrel_radius: float = BARREL_RADIUS,
               handle_radius: float = HANDLE_RADIUS, taper_start: float = _TAPER_START) -> np.ndarray:
    """Radius [m] of the bat's side at axial positions ``x`` [m], shape like ``x``
    (valid on [knob edge, length - end edge]); ``taper_start``: where the grip starts to widen,
    as a fraction of the length (the barrel is full from 0.60/0.84 on)."""
    s = np.asarray(x, np.float64) / length
    knob = 1.0 - _smoothstep((s - _KNOB_FLAT) / (_KNOB_END - _KNOB_FLAT))
    taper = _smoothstep((s - taper_start) / (_TAPER_END - taper_start))
    return handle_radius + (KNOB_RADIUS - handle_radius) * knob + (barrel_radius - handle_radius) * taper


def bat_profile(length: float, spacing: float, barrel_radius: float = BARREL_RADIUS,
                handle_radius: float = HANDLE_RADIUS, taper_start: float = _TAPER_START) -> np.ndarray:
    """(x, r) points [m] from the knob's centre (0, 0) to the barrel's tip (length, 0),
    about ``spacing`` [m] apart along the outline: a flat knob face with a rounded edge,
    the side ``bat_radius`` and a flat barrel end with a rounded edge (flat ends keep
    TetGen from slivers made of four nearly coplanar surface points)."""
    c = _KNOB_EDGE
    e = _END_EDGE
    fine = []
    fine.append(np.column_stack([np.zeros(50), np.linspace(0.0, KNOB_RADIUS - c, 50, endpoint=False)]))
    th = np.linspace(0.0, np.pi / 2, 40, endpoint=False)
    fine.append(np.column_stack([c - c * np.cos(th), KNOB_RADIUS - c + c * np.sin(th)]))
    xs = np.linspace(c, length - e, 4000, endpoint=False)
    fine.append(np.column_stack([xs, bat_radius(xs, length, barrel_radius, handle_radius, taper_start)]))
    th = np.linspace(0.0, np.pi / 2, 60, endpoint=False)
    fine.append(np.column_stack([length - e + e * np.sin(th), barrel_radius - e + e * np.cos(th)]))
    fine.append(np.column_stack([np.full(50, length), np.linspace(barrel_radius - e, 0.0, 50)]))
    fine = np.concatenate(fine)
    fine[-1, 1] = 0.0
    seg = np.linalg.norm(np.diff(fine, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(4, int(round(s[-1] / spacing)))
    t = np.linspace(0.0, s[-1], n + 1)
    prof = np.column_stack([np.interp(t, s, fine[:, 0]), np.interp(t, s, fine[:, 1])])
    prof[0] = (0.0, 0.0)
    prof[-1] = (length, 0.0)
    return prof


def bat(length: float = 0.84, target_tets: int = 9098, barrel_radius: float = BARREL_RADIUS,
        handle_radius: float = HANDLE_RADIUS, taper_start: float = _TAPER_START) -> TetMesh:
    """Tet mesh of a baseball bat of ``length`` [m] along +x, about ``target_tets`` tets
    (±15 %); the paper's bat has ~2,214 verts / 9,098 tets.

    Origin: the centre of the knob's end face (handle end at x = 0, barrel tip at
    x = length), the axis is the x axis. Radii [m]: knob 0.021, grip ``handle_radius``
    (default 0.012), barrel ``barrel_radius`` (default 0.033); ``length`` stretches the profile,
    ``taper_start`` (a fraction of it) is where the grip starts to widen. Surface spacing is
    searched so TetGen meets the target; quality bound: ``quality.DEFAULT_BOUND``.
    """
    check_positive("length", length, low=0.2, high=5.0)
    check_positive("barrel_radius", barrel_radius, low=0.005, high=0.2)
    check_positive("handle_radius", handle_radius, low=0.002, high=min(barrel_radius, KNOB_RADIUS))
    check_positive("taper_start", taper_start, low=_KNOB_END, high=_TAPER_END - 0.05)
    check_target_tets(target_tets)

    def build(res: int):
        spacing = 2 * np.pi * barrel_radius / res
        return revolve_profile(bat_profile(length, spacing, barrel_radius, handle_radius, taper_start), spacing,
                               stagger=False)

    res0 = int(np.clip(round(22 * (target_tets / 9098) ** 0.4), 6, 400))
    return fit_resolution(build, res0, target_tets, name="bat", res_min=6, res_max=400)


def bat_handle_vertices(mesh: TetMesh, count: int = 14) -> np.ndarray:
    """Ids (count,) int64 of the ``count`` surface vertices nearest the handle end, the
    origin (0, 0, 0) of a ``bat`` mesh; ties in distance go to the smaller id."""
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"count: {count!r} (allowed: an integer >= 1)")
    surf = mesh.surface_vertices
    if count > len(surf):
        raise ValueError(f"count: {count} (allowed: at most {len(surf)}, the surface vertex count)")
    d = np.linalg.norm(mesh.vertices[surf], axis=1)
    order = np.lexsort((surf, d))
    return np.sort(surf[order[:count]]).astype(np.int64)
