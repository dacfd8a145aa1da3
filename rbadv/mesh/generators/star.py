"""A thin star prism: the paper's five-pointed star (R = 1 m)."""
from __future__ import annotations

import numpy as np

from rbadv.mesh.tetmesh import TetMesh
from rbadv.mesh.checks import check_int, check_positive, check_target_tets
from rbadv.mesh.fit import fit_resolution
from rbadv.mesh.generators.surfaces import star_prism

INNER_RATIO = 0.4
"""notch radius / tip radius of the default star"""


def star(radius: float = 1.0, thickness: float = 0.1, points: int = 5, target_tets: int = 1506,
         inner_ratio: float = INNER_RATIO) -> TetMesh:
    """Tet mesh of a star polygon (tips at ``radius`` [m], notches at ``inner_ratio`` *
    radius, ``points`` tips, the first on +x) extruded along z over ``thickness`` [m],
    about ``target_tets`` tets (±15 %); the paper's star has ~440 verts / 1,506 tets.

    Origin: the star's centre, mid-thickness (its centre of mass; the bounding box is
    not centred there for odd ``points``). Default thickness 0.1 m (a tenth of the
    radius): at the paper size each cap is split with frequency 7 (tip edges ~0.1 m), so
    TetGen fills the slab with a single layer of well-shaped tets (min radius ratio
    ~0.58). Quality bound: ``quality.DEFAULT_BOUND``.
    """
    radius = check_positive("radius", radius, low=0.0, high=1e3)
    thickness = check_positive("thickness", thickness, low=0.0, high=radius)
    points = check_int("points", points, low=3, high=24)
    inner_ratio = check_positive("inner_ratio", inner_ratio, low=0.05, high=0.95)
    check_target_tets(target_tets)
    inner = inner_ratio * radius
    tip_edge = np.hypot(radius - inner * np.cos(np.pi / points), inner * np.sin(np.pi / points))

    def build(m: int):
        layers = max(1, int(round(thickness / (tip_edge / m))))
        return star_prism(radius, inner, points, thickness, m, layers)

    # a single-layer slab has 6 * points * m^2 tets
    m0 = int(np.clip(round(np.sqrt(target_tets / (6 * points))), 1, 200))
    return fit_resolution(build, m0, target_tets, name="star", res_min=1, res_max=200)
