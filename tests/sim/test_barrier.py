"""The contact barrier (rbadv.sim.contact, IPC's clamped log barrier through ipctk): the
finite-difference chain energy -> gradient -> Hessian over the body's vertex positions, against
a plane (plane-vertex pairs) and against a triangle-mesh obstacle (point-triangle and edge-edge
pairs), and the barrier's reach (nothing beyond dhat)."""
from __future__ import annotations

import numpy as np
import pytest

from rbadv.sim.contact import ContactGeometry, ContactSystem

from fdchain import check_chain
from simhelpers import grid_box

DHAT = 1e-3
"""barrier reach [m]"""
KAPPA = 1e9
"""barrier stiffness [J/m^4 per pair]"""
H_FD = 1e-8
"""central-difference step [m] (the gaps are ~0.5 mm)"""


def _body(seed: int, lift: float = 0.0):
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


def _system(mesh, obstacle: str) -> ContactSystem:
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


def _barrier(c: ContactSystem, q0: np.ndarray):
    """(energy, gradient, Hessian) of kappa * B on the pairs active at q0 (as the simulator's
    Newton iterate uses the collisions built at it)."""
    pot = c.barrier(KAPPA)
    col = c.collisions(c.candidates(c.collision_vertices(q0)), c.collision_vertices(q0))

    def energy(q):
        return c.barrier_value(pot, col, c.collision_vertices(q))

    def gradient(q):
        return c.barrier_grad(pot, col, c.collision_vertices(q))

    def hessian(q):
        return c.barrier_hess(pot, col, c.collision_vertices(q))

    return col, energy, gradient, hessian


@pytest.mark.parametrize("obstacle", ["plane", "mesh"])
@pytest.mark.parametrize("seed", [0, 1])
def test_barrier_energy_gradient_hessian_chain(obstacle, seed):
    mesh, q = _body(seed)
    c = _system(mesh, obstacle)
    col, energy, gradient, hessian = _barrier(c, q)
    assert len(col) > 0 and energy(q) > 0
    if obstacle == "mesh":
        kinds = {("fv" if col.is_face_vertex(i) else "ee" if col.is_edge_edge(i) else "other") for i in range(len(col))}
        assert "fv" in kinds, kinds
    check_chain(energy, gradient, hessian, q, H_FD)


@pytest.mark.parametrize("obstacle", ["plane", "mesh"])
def test_barrier_vanishes_beyond_dhat(obstacle):
    """Lifted by dhat, no pair is active: zero energy and force, no Hessian, distance inf."""
    mesh, q = _body(0, lift=DHAT)
    c = _system(mesh, obstacle)
    col, energy, gradient, hessian = _barrier(c, q)
    assert len(col) == 0 and energy(q) == 0.0
    assert not gradient(q).any() and hessian(q) is None
    assert c.min_distance(col, c.collision_vertices(q)) == np.inf
