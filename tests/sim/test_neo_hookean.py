"""Stable Neo-Hookean (rbadv.sim.energies.neo_hookean) and its compiled kernels
(rbadv.sim.energies.nh_kernels): the finite-difference chain energy -> gradient -> Hessian of
each, and the kernels against the torch energy they stand in for."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from rbadv.sim.energies import neo_hookean as nh
from rbadv.sim.energies import nh_kernels
from rbadv.sim.material import stable_neo_hookean_params

from fdchain import check_chain, relative_error
from simhelpers import grid_box
from nh_cases import H_FD, hessian_pattern, kernel_args, stretched_box


def _torch_energy(b):
    return lambda q: float(nh.energy(torch.tensor(q), b["tets"], b["dm_inv"], b["vol"], b["mu"], b["lam"], b["a3"]))


def _torch_gradient(b):
    return lambda q: nh.gradient(torch.tensor(q), b["tets"], b["dm_inv"], b["vol"], b["mu"], b["lam"], b["a3"],
                                 b["N"]).numpy()


def _torch_hessian(b, project_psd: bool = False):
    pat = hessian_pattern(b)

    def hess(q):
        blocks = nh.hessian_blocks(torch.tensor(q), b["tets"], b["dm_inv"], b["vol"], b["mu"], b["lam"], b["a3"],
                                   project_psd=project_psd)
        return pat.matrix(pat.scatter_blocks(blocks.numpy()))

    return hess


def _kernel_grad_hess(b, q, weight: float = 1.0, project: bool = False):
    pat = hessian_pattern(b)
    grad = np.zeros((b["N"], 3))
    data = np.zeros(pat.nnz + 1)
    nh_kernels.gradient_and_hessian(np.ascontiguousarray(q), *kernel_args(b), weight,
                                    pat.block_pos.reshape(-1, 144), grad, data, project)
    return grad, pat.matrix(data[:pat.nnz])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_torch_energy_gradient_hessian_chain(seed):
    """energy -> gradient -> exact Hessian (``project_psd=False``) of the torch energy."""
    b = stretched_box(seed)
    check_chain(_torch_energy(b), _torch_gradient(b), _torch_hessian(b), b["q"], H_FD)


def test_torch_gradient_is_autograd_of_the_energy():
    b = stretched_box(3)
    q = torch.tensor(b["q"], requires_grad=True)
    nh.energy(q, b["tets"], b["dm_inv"], b["vol"], b["mu"], b["lam"], b["a3"]).backward()
    assert relative_error(_torch_gradient(b)(b["q"]), q.grad.numpy()) < 1e-12


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernel_energy_gradient_hessian_chain(seed):
    """The same chain through the compiled kernels (what the forward simulator runs)."""
    b = stretched_box(seed)
    args = kernel_args(b)

    def energy(q):
        return nh_kernels.energy(np.ascontiguousarray(q), *args)

    def gradient(q):
        out = np.zeros((b["N"], 3))
        nh_kernels.gradient(np.ascontiguousarray(q), *args, out)
        return out

    check_chain(energy, gradient, lambda q: _kernel_grad_hess(b, q)[1], b["q"], H_FD)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kernels_match_the_torch_energy(seed):
    """Energy, gradient, exact and PSD-projected Hessian, min det F: kernels = torch to round-off;
    ``gradient_and_hessian`` scales its Hessian by ``weight`` (its gradient is unweighted)."""
    b = stretched_box(seed)
    q = b["q"]
    args = kernel_args(b)
    e_t = _torch_energy(b)(q)
    assert abs(nh_kernels.energy(q, *args) - e_t) <= 1e-12 * abs(e_t)
    g_t = _torch_gradient(b)(q)
    g_k = np.zeros_like(q)
    nh_kernels.gradient(q, *args, g_k)
    assert relative_error(g_k, g_t) < 1e-12
    for project in (False, True):
        w = 0.37
        g_kh, H_k = _kernel_grad_hess(b, q, w, project)
        assert relative_error(g_kh, g_t) < 1e-12
        assert relative_error(H_k.toarray(), w * _torch_hessian(b, project)(q).toarray()) < 1e-10
    dets = nh.det3(nh.deformation_gradient(torch.tensor(q), b["tets"], b["dm_inv"]))
    assert abs(nh_kernels.min_det(q, args[0], args[1]) - float(dets.min())) < 1e-12


def test_projected_hessian_is_psd_and_exact_where_the_exact_one_is():
    """Deformed far enough that some tets' exact Hessians are indefinite, the projection clamps
    just the negative eigenvalues: PSD, and equal to the exact Hessian on the tets that are PSD."""
    b = stretched_box(4, stretch=0.15, min_det=0.02)
    q = torch.tensor(b["q"])
    exact = nh.hessian_blocks(q, b["tets"], b["dm_inv"], b["vol"], b["mu"], b["lam"], b["a3"], project_psd=False)
    proj = nh.hessian_blocks(q, b["tets"], b["dm_inv"], b["vol"], b["mu"], b["lam"], b["a3"], project_psd=True)
    ev_exact = torch.linalg.eigvalsh(exact)
    ev_proj = torch.linalg.eigvalsh(proj)
    scale = ev_exact.abs().max(1).values
    assert (ev_proj.min(1).values >= -1e-10 * scale).all()
    psd = ev_exact.min(1).values >= -1e-10 * scale  # (rigid motions: zero eigenvalues)
    assert psd.any() and not psd.all()
    for t in torch.nonzero(psd).ravel():
        assert relative_error(proj[t].numpy(), exact[t].numpy()) < 1e-9


@pytest.mark.parametrize("project,jhat", [(True, 0.0), (False, 0.0), (True, 0.5)])
def test_parallel_kernel_equals_the_serial_one_bit_for_bit(project, jhat):
    """With numba's threads > 1 a mesh of at least PARALLEL_MIN_TETS tets computes its blocks in
    parallel and scatters them in tet order: gradient, Hessian data and min det F equal the serial
    kernel's exactly (a deformed 2,688-tet box, per-tet materials, with and without projection
    and barrier)."""
    import numba

    if numba.config.NUMBA_NUM_THREADS < 2:
        pytest.skip("numba has one thread here")
    rng = np.random.default_rng(7)
    mesh = grid_box(cells=(8, 8, 7))
    tets = torch.tensor(mesh.tets)
    dm_inv, vol = nh.rest_shape_inverse(torch.tensor(mesh.vertices), tets)
    T = mesh.num_tets
    assert T >= nh_kernels.PARALLEL_MIN_TETS
    mu, lam = stable_neo_hookean_params(torch.tensor(rng.uniform(1e6, 1e8, T)), torch.tensor(rng.uniform(0.2, 0.45, T)))
    b = dict(tets=tets, dm_inv=dm_inv, vol=vol, mu=mu, lam=lam, a3=torch.tensor(rng.uniform(0.3, 1.0, T)) ** 3,
             N=len(mesh.vertices))
    q = mesh.vertices + 0.15 * (mesh.vertices.max() / 8) * rng.uniform(-1, 1, mesh.vertices.shape)
    pat = hessian_pattern(b)
    out = []
    before = numba.get_num_threads()
    try:
        for threads in (1, 2):
            numba.set_num_threads(threads)
            grad, data = np.zeros((b["N"], 3)), np.zeros(pat.nnz + 1)
            md = nh_kernels.gradient_and_hessian(np.ascontiguousarray(q), *kernel_args(b), 0.7,
                                                 pat.block_pos.reshape(-1, 144), grad, data, project, jhat=jhat)
            out.append((grad, data[:pat.nnz], md))
    finally:
        numba.set_num_threads(before)
    (g1, d1, m1), (g2, d2, m2) = out
    assert 0.0 < m1 < 1.0 and np.abs(d1).max() > 0
    assert np.array_equal(g1, g2) and np.array_equal(d1, d2) and m1 == m2
