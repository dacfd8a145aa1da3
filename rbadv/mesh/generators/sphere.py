"""Solid spheres: the paper's ball (r = 0.121 m) and the bat scene's baseball."""
from __future__ import annotations

import numpy as np

from rbadv.mesh.tetmesh import TetMesh
from rbadv.mesh.checks import check_positive, check_target_tets
from rbadv.mesh.fit import fit_resolution
from rbadv.mesh.generators.surfaces import geodesic_sphere


def sphere(radius: float = 0.121, target_tets: int = 9056) -> TetMesh:
    """Tet mesh of a ball of ``radius`` [m] centred at the origin, about ``target_tets``
    tets (±15 %); the paper's ball has ~1,820 verts / 9,056 tets.

    The surface is a class-I geodesic sphere (icosahedron, each face split with frequency
    n; n = 8 at the paper size: 642 surface vertices), inscribed in the sphere, so the
    volume is slightly below 4/3 pi r^3 (-0.9 % at n = 8). Quality bound:
    ``quality.DEFAULT_BOUND``.
    """
    radius = check_positive("radius", radius, low=0.0, high=1e3)
    check_target_tets(target_tets)
    n0 = int(np.clip(round(8 * (target_tets / 9056) ** (1 / 3)), 1, 60))
    return fit_resolution(lambda n: geodesic_sphere(radius, n), n0, target_tets,
                          name="sphere", res_min=1, res_max=60)


def baseball(radius: float = 0.037, target_tets: int = 400) -> TetMesh:
    """Tet mesh of a baseball of ``radius`` [m] (regulation: 0.0365-0.0375 m) centred at
    the origin, about ``target_tets`` tets (±15 %); same construction as ``sphere``."""
    radius = check_positive("radius", radius, low=0.0, high=1e3)
    check_target_tets(target_tets)
    n0 = int(np.clip(round(8 * (target_tets / 9056) ** (1 / 3)), 1, 60))
    return fit_resolution(lambda n: geodesic_sphere(radius, n), n0, target_tets,
                          name="baseball", res_min=1, res_max=60)
