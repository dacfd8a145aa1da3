"""The inversion barrier of stable Neo-Hookean (``jhat`` > 0, SimOptions.inversion_barrier): the
finite-difference chain energy -> gradient -> Hessian of the torch energy and the compiled kernels
with the barrier active on some tets, kernels = torch, the projected Hessian PSD, and the line
search's bound ``nh_kernels.inversion_free_step`` against a brute-force scan of det F, and a soft
box's impact that inverts tets without the barrier and not with it. (Its adjoint through an impact:
tests/sim/test_adjoint.py, scene "barrier".)"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from rbadv.sim.energies import neo_hookean as nh
from rbadv.sim.energies import nh_kernels

from fdchain import check_chain, relative_error
from nh_cases import H_FD, stretched_box, kernel_args, hessian_pattern

JHAT = 0.9
"""barrier threshold: the test bodies' tets have det F 0.3-1.3, so it is active on some"""


def _dets(b, q):
    return nh.det3(nh.deformation_gradient(torch.tensor(q), b["tets"], b["dm_inv"])).numpy()


def _torch(b, jhat=JHAT, bmod=None):
    def energy(q):
        return float(nh.energy(torch.tensor(q), b["tets"], b["dm_inv"], b["vol"], b["mu"], b["lam"], b["a3"], jhat,
                               bmod))

    def gradient(q):
        return nh.gradient(torch.tensor(q), b["tets"], b["dm_inv"], b["vol"], b["mu"], b["lam"], b["a3"], b["N"],
                           jhat, bmod).numpy()

    def hessian(q, project_psd=False):
        pat = hessian_pattern(b)
        blocks = nh.hessian_blocks(torch.tensor(q), b["tets"], b["dm_inv"], b["vol"], b["mu"], b["lam"], b["a3"],
                                   project_psd=project_psd, jhat=jhat, bmod=bmod)
        return pat.matrix(pat.scatter_blocks(blocks.numpy()))

    return energy, gradient, hessian


def _kernels(b, jhat=JHAT, bmod=None):
    args = kernel_args(b)
    pat = hessian_pattern(b)
    bm = None if bmod is None else bmod.numpy()

    def energy(q):
        return nh_kernels.energy(np.ascontiguousarray(q), *args, jhat, bm)

    def gradient(q):
        out = np.zeros((b["N"], 3))
        nh_kernels.gradient(np.ascontiguousarray(q), *args, out, jhat, bm)
        return out

    def grad_hess(q, weight=1.0, project=False):
        grad = np.zeros((b["N"], 3))
        data = np.zeros(pat.nnz + 1)
        nh_kernels.gradient_and_hessian(np.ascontiguousarray(q), *args, weight, pat.block_pos.reshape(-1, 144), grad,
                                        data, project, jhat, bm)
        return grad, pat.matrix(data[:pat.nnz])

    return energy, gradient, grad_hess


def _compressed(seed):
    b = stretched_box(seed, stretch=0.15, min_det=0.1)
    J = _dets(b, b["q"])
    assert (J < JHAT).any() and (J > JHAT).any()  # the barrier is on for some tets, off for others
    return b


def _bmod(b, own: bool):
    """None (each tet's own mu) or per-tet moduli 10-1000x mu (SimOptions.inversion_barrier_stiffness / alpha^3)."""
    return None if own else b["mu"] * torch.tensor(np.random.default_rng(9).uniform(10, 1000, len(b["mu"])))


@pytest.mark.parametrize("own", [True, False])
@pytest.mark.parametrize("seed", [4, 5])
def test_barrier_energy_gradient_hessian_chain(seed, own):
    b = _compressed(seed)
    e, g, H = _torch(b, bmod=_bmod(b, own))
    check_chain(e, g, H, b["q"], H_FD)
    ek, gk, ghk = _kernels(b, bmod=_bmod(b, own))
    check_chain(ek, gk, lambda q: ghk(q)[1], b["q"], H_FD)


@pytest.mark.parametrize("own", [True, False])
@pytest.mark.parametrize("seed", [4, 5])
def test_barrier_kernels_match_torch_and_add_energy(seed, own):
    b = _compressed(seed)
    q = b["q"]
    bmod = _bmod(b, own)
    e, g, H = _torch(b, bmod=bmod)
    ek, gk, ghk = _kernels(b, bmod=bmod)
    assert abs(ek(q) - e(q)) <= 1e-12 * abs(e(q))
    assert e(q) > _torch(b, 0.0)[0](q)  # the barrier adds energy where it is on
    assert relative_error(gk(q), g(q)) < 1e-12
    # autograd of the torch energy agrees with its gradient
    qt = torch.tensor(q, requires_grad=True)
    nh.energy(qt, b["tets"], b["dm_inv"], b["vol"], b["mu"], b["lam"], b["a3"], JHAT, bmod).backward()
    assert relative_error(g(q), qt.grad.numpy()) < 1e-12
    for project in (False, True):
        gh, Hk = ghk(q, 0.37, project)
        assert relative_error(gh, g(q)) < 1e-12
        assert relative_error(Hk.toarray(), 0.37 * H(q, project).toarray()) < 1e-10
    ev = np.linalg.eigvalsh(H(q, True).toarray())
    assert ev.min() >= -1e-10 * np.abs(ev).max()


def test_barrier_off_is_the_plain_energy_and_inverted_is_infinite():
    b = _compressed(4)
    q = b["q"]
    args = kernel_args(b)
    assert nh_kernels.energy(q, *args, 0.0) == nh_kernels.energy(q, *args)
    q_inv = q.copy()
    t0 = b["tets"][0].numpy()
    q_inv[t0[0]] = q[t0[1:]].mean(0) + 2.0 * (q[t0[1:]].mean(0) - q[t0[0]])  # vertex 0 through its opposite face
    assert _dets(b, q_inv)[0] < 0
    assert nh_kernels.energy(q_inv, *args, JHAT) == np.inf
    assert np.isfinite(nh_kernels.energy(q_inv, *args, 0.0))  # stable Neo-Hookean alone is finite there


@pytest.mark.parametrize("seed", range(6))
def test_inversion_free_step_is_the_first_zero_of_det_f(seed):
    """Against det F sampled at 20,001 points of the line: positive on every sample before the
    returned fraction, and some tet at 0 there (when it is below alpha_max)."""
    b = stretched_box(seed)
    rng = np.random.default_rng(seed)
    q = b["q"]
    dq = 0.1 * rng.normal(size=q.shape) * (seed + 1) / 3
    args = (b["tets"].numpy(), np.ascontiguousarray(b["dm_inv"].numpy()))
    a = nh_kernels.inversion_free_step(q, dq, *args, 1.0)
    assert (a == 1.0) == (seed == 0)  # the smallest direction inverts nothing; the others do
    s = np.linspace(0.0, 1.0, 20001)
    s = s[s < a]
    qs = torch.tensor(q[None] + s[:, None, None] * dq[None]).reshape(-1, 3)
    tets = (b["tets"][None] + b["N"] * torch.arange(len(s))[:, None, None]).reshape(-1, 4)
    mins = nh.det3(nh.deformation_gradient(qs, tets, b["dm_inv"].repeat(len(s), 1, 1)))
    assert (mins > 0).all()
    if a < 1.0:
        assert abs(_dets(b, q + a * dq).min()) < 1e-9
        assert _dets(b, q + min(1.0, a + 1e-6) * dq).min() < 0
    assert nh_kernels.inversion_free_step(q, 0.0 * dq, *args, 1.0) == 1.0


def test_soft_box_inverts_without_the_barrier_and_not_with_it():
    """A 6-tet box of E = 2 kPa hitting a plane at 8 m/s: plain stable Neo-Hookean inverts tets
    (its energy is finite there), the barrier keeps every tet at det F > 0 through the impact,
    at a larger det F with a stiffer barrier modulus."""
    from rbadv.sim.model import BodySpec, Plane, SimOptions, build_model
    from rbadv.sim.simulator import Material, Simulator
    from simhelpers import grid_box

    dets = {}
    for jhat, k in ((0.0, 0.0), (0.5, 0.0), (0.5, 1e5)):
        m = grid_box(size=(0.1, 0.1, 0.1), cells=(1, 1, 1), origin=(-0.05, -0.05, 0.0012))
        model = build_model([BodySpec("b", m, velocity=np.array([0.3, 0.0, -8.0]))],
                            planes=[Plane(np.array([0.0, 0.0, 1.0]), np.zeros(3))],
                            options=SimOptions(h=0.01, inversion_barrier=jhat, inversion_barrier_stiffness=k))
        T = m.num_tets
        f = lambda x: torch.full((T,), float(x), dtype=torch.float64)  # noqa: E731
        tr = Simulator(model, Material(f(2e3), f(0.3), f(1000.0), f(0.9))).rollout(1)
        dets[jhat, k] = float(tr.diagnostics["min_det_F"].min())
    # its own modulus (alpha^3 mu = 530 Pa) lets the box crush to det F ~ 1e-6; 100 kPa holds it far from 0
    assert dets[0.0, 0.0] < 0.0 < dets[0.5, 0.0] < 1e-3 < 0.05 < dets[0.5, 1e5]


def test_option_range():
    from rbadv.sim.model import SimOptions

    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match="inversion_barrier"):
            SimOptions(inversion_barrier=bad).validate()
    for bad in (-1.0, float("inf")):
        with pytest.raises(ValueError, match="inversion_barrier_stiffness"):
            SimOptions(inversion_barrier_stiffness=bad).validate()


def test_an_inverting_newton_start_is_pulled_back():
    """``InitialGuess.uninverted``: a start that inverts a tet is moved back along the segment
    from the step's start to 0.8 of the first det F = 0 (without handles)."""
    from rbadv.sim.model import BodySpec, SimOptions, build_model
    from rbadv.sim.simulator import Material, Simulator
    from simhelpers import grid_box

    m = grid_box(size=(0.1, 0.1, 0.1), cells=(1, 1, 1))
    model = build_model([BodySpec("b", m)], options=SimOptions(inversion_barrier=0.5, gravity=None))
    T = m.num_tets
    f = lambda x: torch.full((T,), float(x), dtype=torch.float64)  # noqa: E731
    sim = Simulator(model, Material(f(1e6), f(0.3), f(1000.0), f(1.0)))
    st = sim.initial_state()
    q = st.q.copy()
    top = q[:, 2] > 0.05
    q[top, 2] -= 0.15  # the top face through the bottom: every tet inverted
    assert sim.min_det_F(q) < 0
    g = sim.start.uninverted(st, q)
    a = nh_kernels.inversion_free_step(st.q, q - st.q, model.tets, sim.potential.k_dmi, 1.0)
    np.testing.assert_allclose(g, st.q + 0.8 * a * (q - st.q))
    assert 0 < sim.min_det_F(g) < 1
