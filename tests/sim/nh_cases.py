"""Shared elastic test cases: a randomly stretched grid box, its Hessian pattern and the kernel's
arguments (test_neo_hookean, test_inversion_barrier)."""
from __future__ import annotations
import numpy as np
import torch
from rbadv.sim.assembly import Pattern
from rbadv.sim.energies import neo_hookean as nh
from rbadv.sim.material import stable_neo_hookean_params
from simhelpers import grid_box


H_FD = 1e-7
"""central-difference step [m] (the box is 0.1 m)"""


def stretched_box(seed: int, stretch: float = 0.08, min_det: float = 0.3):
    """A 0.1 m box of 6 tets, its vertices moved by up to ``stretch`` of its size (no tet
    inverted), with per-tet (mu, lambda) of random (E, nu) and alpha^3 scales."""
    rng = np.random.default_rng(seed)
    mesh = grid_box(cells=(1, 1, 1))
    rest = torch.tensor(mesh.vertices)
    tets = torch.tensor(mesh.tets)
    dm_inv, vol = nh.rest_shape_inverse(rest, tets)
    T = mesh.num_tets
    E = torch.tensor(rng.uniform(1e6, 1e8, T))
    nu = torch.tensor(rng.uniform(0.2, 0.45, T))
    mu, lam = stable_neo_hookean_params(E, nu)
    a3 = torch.tensor(rng.uniform(0.3, 1.0, T)) ** 3
    q = mesh.vertices + stretch * 0.1 * rng.uniform(-1, 1, mesh.vertices.shape)
    assert float(nh.det3(nh.deformation_gradient(torch.tensor(q), tets, dm_inv)).min()) > min_det
    return dict(q=q, tets=tets, dm_inv=dm_inv, vol=vol, mu=mu, lam=lam, a3=a3, N=len(q))


def hessian_pattern(b) -> Pattern:
    return Pattern(b["tets"].numpy(), np.arange(3 * b["N"]))


def kernel_args(b):
    return (b["tets"].numpy(), np.ascontiguousarray(b["dm_inv"].numpy()), (b["vol"] * b["a3"]).numpy(),
            b["mu"].numpy(), b["lam"].numpy())
