"""The inertial term 1/2 (q - q~)^T M (q - q~) with the consistent mass matrix
(rbadv.sim.energies.inertia) and gravity (rbadv.sim.energies.gravity): the finite-difference
chain energy -> gradient -> Hessian, and the mass matrix's three forms against each other."""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch

from rbadv.sim.assembly import Pattern
from rbadv.sim.energies import gravity, inertia, neo_hookean

from fdchain import check_chain, fd_gradient, fd_jacobian, relative_error
from simhelpers import grid_box

H_FD = 1e-6
"""central-difference step [m] (the box is 0.1 m; the energy is quadratic)"""


def _body(seed: int):
    rng = np.random.default_rng(seed)
    mesh = grid_box(cells=(2, 1, 1))
    _, vol = neo_hookean.rest_shape_inverse(torch.tensor(mesh.vertices), torch.tensor(mesh.tets))
    w = (torch.tensor(rng.uniform(500.0, 3000.0, mesh.num_tets)) * torch.tensor(rng.uniform(0.2, 1.0, mesh.num_tets))
         * vol)  # rho alpha V [kg]
    q = mesh.vertices + 0.01 * rng.standard_normal(mesh.vertices.shape)
    q_tilde = mesh.vertices + 0.01 * rng.standard_normal(mesh.vertices.shape)
    return mesh, w, q, q_tilde


def test_inertia_energy_gradient_hessian_chain():
    mesh, w, q, q_tilde = _body(0)
    tets = torch.tensor(mesh.tets)

    def energy(x):
        d = torch.tensor(x - q_tilde)
        return 0.5 * float((d * inertia.mass_times(d, tets, w)).sum())

    def gradient(x):
        return inertia.mass_times(torch.tensor(x - q_tilde), tets, w).numpy()

    M = inertia.mass_matrix(mesh.tets, w.numpy(), mesh.num_vertices)
    check_chain(energy, gradient, lambda x: sp.kron(M, sp.eye(3)), q, H_FD)


def test_mass_matrix_forms_agree():
    """mass_times, the scalar CSR mass_matrix, the per-tet 12x12 mass_blocks assembled through
    the Hessian's Pattern, and the lumped masses (row sums; they add up to the body's mass)."""
    mesh, w, q, _ = _body(1)
    tets = torch.tensor(mesh.tets)
    Mx = inertia.mass_times(torch.tensor(q), tets, w).numpy()
    M = inertia.mass_matrix(mesh.tets, w.numpy(), mesh.num_vertices)
    assert relative_error(M @ q, Mx) < 1e-13
    pat = Pattern(mesh.tets, np.arange(3 * mesh.num_vertices))
    M3 = pat.matrix(pat.scatter_blocks(inertia.mass_blocks(w.numpy())))
    assert relative_error(M3 @ q.reshape(-1), Mx) < 1e-13
    lumped = inertia.lumped_masses(tets, w, mesh.num_vertices).numpy()
    assert relative_error(lumped, np.asarray(M.sum(1)).ravel()) < 1e-13
    assert abs(lumped.sum() - float(w.sum())) <= 1e-13 * float(w.sum())


def test_gravity_energy_gradient_and_zero_hessian():
    mesh, w, q, _ = _body(2)
    lumped = inertia.lumped_masses(torch.tensor(mesh.tets), w, mesh.num_vertices)
    g = torch.tensor([0.3, -0.2, -9.81], dtype=torch.float64)

    def energy(x):
        return float(gravity.gravity_energy(torch.tensor(x), lumped, g))

    def gradient(x):
        return gravity.gravity_gradient(lumped, g).numpy()

    assert relative_error(fd_gradient(energy, q, H_FD), gradient(q)) < 1e-6
    assert np.abs(fd_jacobian(gradient, q, H_FD)).max() == 0.0
