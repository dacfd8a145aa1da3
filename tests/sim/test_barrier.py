"""The contact barrier (rbadv.sim.contact, IPC's clamped log barrier through ipctk): the
finite-difference chain energy -> gradient -> Hessian over the body's vertex positions, against
a plane (plane-vertex pairs) and against a triangle-mesh obstacle (point-triangle and edge-edge
pairs), and the barrier's reach (nothing beyond dhat)."""
from __future__ import annotations

import numpy as np
import pytest

from rbadv.sim.contact import ContactSystem

from fdchain import check_chain
from contact_cases import DHAT, KAPPA, contact_box, contact_system

H_FD = 1e-8
"""central-difference step [m] (the gaps are ~0.5 mm)"""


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
    mesh, q = contact_box(seed)
    c = contact_system(mesh, obstacle)
    col, energy, gradient, hessian = _barrier(c, q)
    assert len(col) > 0 and energy(q) > 0
    if obstacle == "mesh":
        kinds = {("fv" if col.is_face_vertex(i) else "ee" if col.is_edge_edge(i) else "other") for i in range(len(col))}
        assert "fv" in kinds, kinds
    check_chain(energy, gradient, hessian, q, H_FD)


@pytest.mark.parametrize("obstacle", ["plane", "mesh"])
def test_barrier_vanishes_beyond_dhat(obstacle):
    """Lifted by dhat, no pair is active: zero energy and force, no Hessian, distance inf."""
    mesh, q = contact_box(0, lift=DHAT)
    c = contact_system(mesh, obstacle)
    col, energy, gradient, hessian = _barrier(c, q)
    assert len(col) == 0 and energy(q) == 0.0
    assert not gradient(q).any() and hessian(q) is None
    assert c.min_distance(col, c.collision_vertices(q)) == np.inf
