"""Kelvin-Voigt material damping (rbadv.sim.energies.damping): its kernels' chain, its rigid-motion
invariance, what a step dissipates, and its adjoint against finite differences."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from fdchain import check_chain
from scipy.spatial.transform import Rotation
from simhelpers import ball, grid_box

from rbadv.sim.adjoint.rollout import differentiable_rollout
from rbadv.sim.assembly import Pattern
from rbadv.sim.energies import damping
from rbadv.sim.energies.neo_hookean import rest_shape_inverse
from rbadv.sim.integrator import BDFStep
from rbadv.sim.model import BodySpec, Plane, SimOptions, build_model
from rbadv.sim.simulator import Material, Simulator

Z = np.array([0.0, 0.0, 1.0])
H = 1e-3
COEFFICIENTS = BDFStep(2, H, 0.8).coefficients  # variable-step BDF-2


def _tet_setup(seed=0):
    m = grid_box(cells=(2, 1, 1))
    rng = np.random.default_rng(seed)
    X = m.vertices
    dmi, vol = rest_shape_inverse(torch.tensor(X), torch.tensor(m.tets))
    qs = [X + 0.01 * rng.standard_normal(X.shape) for _ in range(3)]
    coef = rng.uniform(0.5, 2.0, m.num_tets) * vol.numpy() * 1e3
    return m, np.ascontiguousarray(dmi.numpy()), dmi, qs, coef


def test_energy_gradient_hessian_chain():
    """The pseudo-potential's gradient and exact Hessian are its derivatives (central FD, 1e-6)."""
    m, dmi, _, (q_prev, q_n, q1), coef = _tet_setup()
    B, k = damping.history(q_n, q_prev, m.tets, dmi, COEFFICIENTS, H)
    pat = Pattern(m.tets, np.arange(3 * m.num_vertices))

    def grad(q):
        g = np.zeros_like(q)
        damping.gradient(q, m.tets, dmi, coef, B, k, g)
        return g

    def hess(q):
        data = np.zeros(pat.nnz + 1)
        damping.gradient_and_hessian(q, m.tets, dmi, coef, B, k, 1.0, pat.block_pos.reshape(-1, 144),
                                     np.zeros_like(q), data, False)
        return pat.matrix(data[:pat.nnz])

    check_chain(lambda q: damping.energy(q, m.tets, dmi, coef, B, k), grad, hess, q1, 1e-6)


def test_projected_hessian_is_psd_and_exact_one_is_not():
    """Newton's blocks (E_dot's negative eigenvalues clamped) are PSD; the exact ones, at a state
    where the strain rate has both signs, are indefinite (the projection does something)."""
    m, dmi, _, (q_prev, q_n, q1), coef = _tet_setup(1)
    B, k = damping.history(q_n, q_prev, m.tets, dmi, COEFFICIENTS, H)
    pat = Pattern(m.tets, np.arange(3 * m.num_vertices))
    eig = {}
    for project in (False, True):
        data = np.zeros(pat.nnz + 1)
        damping.gradient_and_hessian(q1, m.tets, dmi, coef, B, k, 1.0, pat.block_pos.reshape(-1, 144),
                                     np.zeros_like(q1), data, project)
        A = pat.matrix(data[:pat.nnz]).toarray()
        assert np.abs(A - A.T).max() <= 1e-12 * np.abs(A).max()
        eig[project] = np.linalg.eigvalsh(A)
    scale = np.abs(eig[False]).max()
    assert eig[True].min() > -1e-12 * scale
    assert eig[False].min() < -1e-3 * scale


def test_torch_reference_matches_the_kernel():
    m, dmi, dmi_t, (q_prev, q_n, q1), coef = _tet_setup(2)
    B, k = damping.history(q_n, q_prev, m.tets, dmi, COEFFICIENTS, H)
    g = np.zeros_like(q1)
    damping.gradient(q1, m.tets, dmi, coef, B, k, g)
    t = torch.tensor
    gt = damping.gradient_torch(t(q1), t(q_n), t(q_prev), COEFFICIENTS, H, t(m.tets), dmi_t, t(coef),
                                m.num_vertices)
    assert np.abs(g - gt.numpy()).max() <= 1e-12 * np.abs(g).max()


def test_rigid_motion_dissipates_nothing():
    """Three poses of one rigid motion (rotations and a translation of a deformed shape): the
    strain rate, the force and the dissipation vanish to round-off; a deformation does not."""
    m, dmi, _, (shape, _, _), coef = _tet_setup(3)
    poses = [shape @ Rotation.from_rotvec(r).as_matrix().T + c for r, c in
             (([0.3, 0.2, 0.1], 0.0), ([0.5, -0.2, 0.4], 0.1), ([0.9, -0.1, 0.2], -0.3))]
    B, k = damping.history(poses[1], poses[0], m.tets, dmi, COEFFICIENTS, H)
    g = np.zeros_like(shape)
    damping.gradient(poses[2], m.tets, dmi, coef, B, k, g)
    assert damping.power(poses[2], m.tets, dmi, coef, B, k) < 1e-20
    assert np.abs(g).max() < 1e-9
    assert damping.power(1.01 * poses[2], m.tets, dmi, coef, B, k) > 1.0


def _spin_energies(viscosity):
    m = grid_box(size=(0.1, 0.06, 0.04), cells=(3, 2, 2))
    model = build_model([BodySpec("b", m, angular_velocity=np.array([0.0, 3.0, 20.0]))],
                        options=SimOptions(h=0.01, gravity=None, newton_tol=1e-9))
    sim = Simulator(model, Material.uniform(m.num_tets, 6.5e10, 0.3, 2500.0, viscosity=viscosity))
    tr = sim.rollout(100)
    return np.array([sim.kinetic_energy(v) for v in tr.velocities]), tr.diagnostics["dissipated_J"]


def test_free_spinning_body_keeps_its_kinetic_energy():
    """A box spinning at 20 rad/s (and 3 rad/s about a second axis) for 1 s, with a viscosity of
    1e6 Pa s (a relaxation time eta / E of 15 us, restitution ~0.5 for a 1 m/s drop): the damping
    changes its kinetic energy by < 1e-6 relative to the same run undamped (BDF-2 at h = 10 ms
    itself takes part of the energy, damped or not: the integrator's loss, not the material's;
    docs/measurements/tests.md) and dissipates < 1e-6 of it."""
    ke0, dis0 = _spin_energies(0.0)
    ke1, dis1 = _spin_energies(1e6)
    assert np.all(dis0 == 0.0)
    assert dis1.sum() < 1e-6 * ke1[0]
    assert np.abs(ke1 - ke0).max() < 1e-6 * ke0[0]


def _drop(viscosity, steps=14, E=1e8):
    m = ball(0.05, subdivisions=1, center=(0, 0, 0.06))
    model = build_model([BodySpec("b", m, velocity=np.array([0.0, 0.0, -1.0]))], planes=[Plane(Z, np.zeros(3))],
                        options=SimOptions(h=0.01, newton_tol=1e-8))
    sim = Simulator(model, Material.uniform(m.num_tets, E, 0.3, 1000.0, viscosity=viscosity))
    tr = sim.rollout(steps)
    return sim, tr


def test_damped_drop_dissipates_and_never_gains_energy():
    """A 5 cm ball dropped at 1 m/s on a plane, eta = 5e3 Pa s (E = 1e8 Pa: eta / E = 50 us): the
    rebound speed is lower than undamped, the damping reports what it dissipated, and at the
    samples outside the barrier's reach (its energy is not mechanical) mechanical energy plus
    dissipated energy never rises by more than 1e-3 of the largest kinetic energy."""
    out = {}
    for eta in (0.0, 5e3):
        sim, tr = _drop(eta)
        M = tr.vertex_masses
        vz = (M[:, None] * tr.velocities).sum(1)[:, 2] / M.sum()
        ke = np.array([sim.kinetic_energy(v) for v in tr.velocities])
        e0 = sim.mechanical_energy(tr.positions[0], tr.velocities[0])
        total = np.concatenate([[e0], tr.diagnostics["energy_J"] + np.cumsum(tr.diagnostics["dissipated_J"])])
        free = tr.positions[:, :, 2].min(1) > sim.opts.dhat
        assert free.sum() > 8 and not free.all()  # it bounced, and was sampled before and after
        t = total[free]
        assert (t - t[0]).max() <= 1e-3 * ke.max(), t - t[0]
        assert np.diff(t).max() <= 1e-3 * ke.max(), np.diff(t)
        out[eta] = (vz.max(), tr.diagnostics["dissipated_J"].sum())
    assert out[0.0][1] == 0.0
    assert out[5e3][1] > 1e-3 * 0.5 * 1000 * (4 / 3 * np.pi * 0.05**3)  # dissipated > 0.1 % of the impact's KE
    assert out[5e3][0] < 0.95 * out[0.0][0]


def _loss_setup():
    m = ball(0.05, subdivisions=1, center=(0, 0, 0.053))
    model = build_model([BodySpec("b", m, velocity=np.array([0.6, 0, -1.0]), angular_velocity=np.array([0, 5.0, 0]))],
                        planes=[Plane(Z, np.zeros(3))],
                        options=SimOptions(kappa=2.25e7, friction=0.5, newton_tol=1e-12, h=0.01))
    rng = np.random.default_rng(0)
    N = model.num_vertices
    Wq, Wv = torch.tensor(rng.standard_normal((N, 3))), torch.tensor(rng.standard_normal((N, 3)))

    def loss(mat, schedule=None, record=None):
        qs, vs = differentiable_rollout(model, Material(*mat), 5, record=record, schedule=schedule)
        return 20.0 * (Wq * qs[-1]).sum() + 0.1 * (Wv * vs[-1]).sum()

    return m.num_tets, loss


_FIELDS = ("E", "nu", "rho", "alpha", "viscosity")


@pytest.fixture(scope="module")
def damped_impact():
    """A ball thrown spinning onto a plane with friction 0.5 and eta = 2e4 Pa s (E = 1e8: eta / E =
    0.2 ms): adaptive internal steps resolve the impact; the adjoint gradient of a random loss."""
    T, loss = _loss_setup()
    f = lambda x: torch.full((T,), float(x), dtype=torch.float64)  # noqa: E731
    base = [f(1e8), f(0.3), f(1000.0), f(0.9), f(2e4)]
    leaves = [x.clone().requires_grad_(True) for x in base]
    rec = {}
    loss(leaves, record=rec).backward()
    return T, loss, base, [x.grad for x in leaves], rec["schedule"]


@pytest.mark.parametrize("field", _FIELDS)
def test_adjoint_through_a_damped_impact_matches_finite_differences(damped_impact, field):
    """Each field's gradient along a random relative direction against a central FD of the
    rollout with the adjoint's step schedule replayed, to 1e-4 relative."""
    T, loss, base, grads, schedule = damped_impact
    assert sum(len(s) for s in schedule) > 10  # the impact was resolved in internal steps
    i = _FIELDS.index(field)
    d = torch.tensor(np.random.default_rng(i).standard_normal(T)) * base[i] * (0.5 if field == "alpha" else 1.0)
    eps = {"nu": 3e-4}.get(field, 1e-4)  # E at 1e-3: 1.5e-4 of truncation error (soft body)

    def at(s):
        mat = [x.clone() for x in base]
        mat[i] = mat[i] + s * d
        with torch.no_grad():
            return float(loss(mat, schedule=schedule))

    fd = (at(eps) - at(-eps)) / (2 * eps)
    adj = float((grads[i] * d).sum())
    assert abs(fd) > 1e-6
    assert abs(adj - fd) < 1e-4 * abs(fd), (field, adj, fd)


def test_viscosity_gradient_at_zero_damping():
    """An undamped material given as zeros still gets the viscosity's gradient (where an attack
    on damping starts): against a one-sided FD into eta > 0."""
    T, loss = _loss_setup()
    f = lambda x: torch.full((T,), float(x), dtype=torch.float64)  # noqa: E731
    base = [f(1e8), f(0.3), f(1000.0), f(0.9), f(0.0)]
    leaves = [x.clone().requires_grad_(True) for x in base]
    rec = {}
    L0 = loss(leaves, record=rec)
    L0.backward()
    d = torch.tensor(np.random.default_rng(7).uniform(0.5, 1.5, T)) * 1e4
    eps = 1e-4
    with torch.no_grad():
        L1 = float(loss(base[:4] + [eps * d], schedule=rec["schedule"]))
        L2 = float(loss(base[:4] + [2 * eps * d], schedule=rec["schedule"]))
    fd = (4 * L1 - 3 * float(L0) - L2) / (2 * eps)  # second-order one-sided
    adj = float((leaves[4].grad * d).sum())
    assert abs(fd) > 1e-6
    assert abs(adj - fd) < 1e-4 * abs(fd), (adj, fd)


def test_negative_viscosity_is_refused():
    m = ball(0.05, subdivisions=1)
    model = build_model([BodySpec("b", m)], options=SimOptions(gravity=None))
    mat = Material.uniform(m.num_tets, 1e8, 0.3, 1000.0, viscosity=1.0)
    mat.viscosity[3] = -1.0
    with pytest.raises(ValueError, match=r"material\.viscosity: 1 values outside the allowed range \[0, inf\) Pa s"):
        Simulator(model, mat)
