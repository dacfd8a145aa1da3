"""A rabbit-shaped solid: a smooth union of ellipsoids (body, haunches, head, muzzle, two
unequal ears, tail, four feet), meshed by marching tetrahedra and isotropic remeshing."""
from __future__ import annotations

import numpy as np

from rbadv.mesh.tetmesh import TetMesh, unique_edges
from rbadv.mesh.checks import check_positive, check_target_tets
from rbadv.mesh.fit import fit_resolution
from rbadv.mesh.generators.implicit import Ellipsoid, EllipsoidUnion, marching_tetrahedra, rotation
from rbadv.mesh.generators.remesh import remesh

BLEND = 0.025
"""smooth-union blending radius of the default-size bunny [m]"""
FEATURE_EDGE = 1.3
"""on each part, surface edges are at most this times its smallest semi-axis (ears:
0.022 m for their 0.034 m thickness), growing away from it at half the distance"""


def _ear(base, radii, tilt_back: float, tilt_out: float) -> Ellipsoid:
    """An ear rising from ``base`` (3,) [m]: long axis z tilted back (about y) and out
    (about x) by the given angles [rad], flat in the x direction."""
    R = rotation((1.0, 0.0, 0.0), tilt_out) @ rotation((0.0, 1.0, 0.0), -tilt_back)
    direction = R[:, 2]
    centre = np.asarray(base) + direction * radii[2]
    return Ellipsoid(tuple(centre), tuple(radii), tuple(map(tuple, R)))


def bunny_parts(scale: float = 1.0) -> list[Ellipsoid]:
    """The ellipsoids of the bunny, lengths [m] for ``scale`` 1 (0.42 m nose to tail).

    Frame of the parts: x forward (towards the nose), y to the bunny's left, z up, the
    feet resting on z = 0. The left ear stands up, the right one droops sideways, so the
    shape has no mirror symmetry.
    """
    parts = [
        Ellipsoid((-0.030, 0.0, 0.115), (0.130, 0.095, 0.100)),  # body
        Ellipsoid((-0.085, 0.0, 0.095), (0.090, 0.105, 0.090)),  # haunches
        Ellipsoid((0.105, 0.0, 0.195), (0.075, 0.062, 0.066)),  # head
        Ellipsoid((0.165, 0.0, 0.180), (0.040, 0.042, 0.036)),  # muzzle
        _ear((0.080, 0.030, 0.235), (0.017, 0.034, 0.112), tilt_back=0.30, tilt_out=-0.15),  # left
        _ear((0.080, -0.030, 0.235), (0.017, 0.034, 0.105), tilt_back=0.55, tilt_out=0.85),  # right
        Ellipsoid((-0.190, 0.0, 0.140), (0.035, 0.035, 0.035)),  # tail
        Ellipsoid((0.085, 0.040, 0.022), (0.045, 0.024, 0.022)),  # front feet
        Ellipsoid((0.085, -0.040, 0.022), (0.045, 0.024, 0.022)),
        Ellipsoid((-0.070, 0.075, 0.028), (0.085, 0.032, 0.028)),  # hind feet
        Ellipsoid((-0.070, -0.075, 0.028), (0.085, 0.032, 0.028)),
    ]
    if scale == 1.0:
        return parts
    return [Ellipsoid(tuple(np.asarray(p.centre) * scale), tuple(np.asarray(p.radii) * scale), p.axes) for p in parts]


def bunny_field(scale: float = 1.0):
    """The bunny's implicit function f(points (N, 3) [m]) -> (N,) [m], negative inside."""
    return EllipsoidUnion(bunny_parts(scale), BLEND * scale)


def _lattice_surface(scale: float, grid: float) -> tuple[np.ndarray, np.ndarray]:
    """Marching-tetrahedra surface of the bunny on a lattice of ``grid`` [m]."""
    boxes = [e.bounds() for e in bunny_parts(scale)]
    margin = BLEND * scale + 3 * grid
    lo = np.min([b[0] for b in boxes], axis=0) - margin
    hi = np.max([b[1] for b in boxes], axis=0) + margin
    return marching_tetrahedra(bunny_field(scale), lo, hi, grid)


def _grid_for(edge_length: float, scale: float) -> float:
    return min(0.5 * edge_length, 0.0125 * scale)  # ~1/3 of the ears' 0.034 m thickness


def bunny_surface(edge_length: float, scale: float = 1.0, *, lattice=None) -> tuple[np.ndarray, np.ndarray]:
    """Closed outward surface of the bunny with edges of about ``edge_length`` [m], in the
    parts' frame (see ``bunny_parts``). ``lattice``: a marching-tetrahedra surface to
    start from (from ``_lattice_surface``), computed if None."""
    if lattice is None:
        lattice = _lattice_surface(scale, _grid_for(edge_length, scale))
    parts = bunny_parts(scale)

    def sizing(p: np.ndarray) -> np.ndarray:
        local = [FEATURE_EDGE * min(e.radii) + 0.5 * np.maximum(e.sdf(p), 0.0) for e in parts]
        return np.minimum(edge_length, np.min(local, axis=0))

    field = bunny_field(scale)
    v, f = remesh(*lattice, field, sizing)
    off = float(np.abs(field(v)).max())
    if off > 0.1 * edge_length:
        raise RuntimeError(f"bunny_surface: a vertex lies {off:.3g} m off the surface (edge {edge_length:.3g} m)")
    euler = len(v) - len(unique_edges(f)) + len(f)
    if euler != 2:
        raise RuntimeError(f"bunny_surface: Euler characteristic {euler} (expected 2: one closed genus-0 surface)")
    return v, f


def bunny(scale: float = 1.0, target_tets: int = 2274) -> TetMesh:
    """Tet mesh of the rabbit-shaped solid, about ``target_tets`` tets (±15 %); the
    paper's bunny has ~699 verts / 2,274 tets.

    Size at ``scale`` 1: about 0.42 m nose to tail (x), 0.25 m wide (y), 0.41 m tall (z).
    Origin: the centre of the bounding box (the centre of mass is off it: the bunny is
    asymmetric); x forward, z up. The surface is remeshed to edges of scale / res [m]
    with res searched for the target. Quality bound: ``quality.DEFAULT_BOUND``.
    """
    scale = check_positive("scale", scale, low=0.0, high=100.0)
    check_target_tets(target_tets)
    lattices: dict[float, tuple] = {}

    def build(res: int):
        edge = scale / res
        grid = _grid_for(edge, scale)
        if grid not in lattices:
            lattices[grid] = _lattice_surface(scale, grid)
        v, f = bunny_surface(edge, scale, lattice=lattices[grid])
        return v - (v.min(0) + v.max(0)) / 2, f

    res0 = int(np.clip(round(42 * (target_tets / 2274) ** 0.4), 8, 400))
    return fit_resolution(build, res0, target_tets, name="bunny", res_min=8, res_max=400)
