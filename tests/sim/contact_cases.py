"""Shared contact test cases: a grid box near an obstacle and its contact system (test_barrier,
test_friction)."""
from __future__ import annotations
import numpy as np
from rbadv.sim.contact import ContactGeometry, ContactSystem
from simhelpers import grid_box


DHAT = 1e-3
"""barrier reach [m]"""
KAPPA = 1e9
"""barrier stiffness [J/m^4 per pair]"""


def contact_box(seed: int, lift: float = 0.0):
    """A 0.1 m box whose bottom vertices hover 0.2-0.8 mm above z = 0 (inside dhat), the rest
    well above; ``lift`` [m] raises it all."""
    rng = np.random.default_rng(seed)
    mesh = grid_box(cells=(2, 2, 1), origin=(-0.05, -0.05, 0.0))
    q = mesh.vertices.copy()
    q[:, :2] += 1e-3 * rng.uniform(-1, 1, (len(q), 2))
    bottom = mesh.vertices[:, 2] == 0.0
    q[bottom, 2] = rng.uniform(0.2e-3, 0.8e-3, int(bottom.sum()))
    q[~bottom, 2] += 1e-3 * rng.uniform(-1, 1, int((~bottom).sum()))
    q[:, 2] += lift
    return mesh, q


def contact_system(mesh, obstacle: str) -> ContactSystem:
    if obstacle == "plane":
        geom = ContactGeometry([(np.array([0.0, 0.0, 1.0]), np.zeros(3))], np.zeros((0, 3)),
                               np.zeros((0, 3), np.int64), False)
    else:  # a 0.4 m square of two triangles at z = 0, slightly rotated against the body's edges
        c, s = np.cos(0.3), np.sin(0.3)
        sq = np.array([[-0.2, -0.2, 0.0], [0.2, -0.2, 0.0], [0.2, 0.2, 0.0], [-0.2, 0.2, 0.0]])
        sq = sq @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T
        geom = ContactGeometry([], sq, np.array([[0, 1, 2], [0, 2, 3]]), False)
    c = ContactSystem(mesh.vertices, mesh.faces, np.zeros(len(mesh.faces), np.int64), geom, DHAT)
    c.psd_method = c.ipctk.PSDProjectionMethod.NONE  # the exact Hessian (the simulator clamps it)
    return c
