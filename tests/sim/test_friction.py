"""Lagged smoothed Coulomb friction (rbadv.sim.contact, IPC's friction potential through
ipctk): the finite-difference chain energy -> gradient -> Hessian over the step's
displacements U = h v, in the static (|U_t| < eps_v h) and the sliding regime, and the
simulator's map q -> U whose gain (``BDFStep.velocity_gain``) scales the term."""
from __future__ import annotations

import numpy as np
import pytest

from rbadv.sim.integrator import BDFStep

from fdchain import check_chain, fd_jacobian
from contact_cases import KAPPA, contact_box, contact_system

MU = 0.4
"""Coulomb coefficient"""
H = 0.01
"""step [s]"""
EPS_V = 1e-3
"""smoothing speed [m/s]: the potential mollifies at |U_t| = EPS_V H = 1e-5 m"""


def _friction(obstacle: str, seed: int):
    """The contact system, the lagged friction (potential, tangential collisions) built at the
    body's hovering position, and the body's vertex count."""
    mesh, q_lag = contact_box(seed)
    c = contact_system(mesh, obstacle)
    V_lag = c.collision_vertices(q_lag)
    col = c.collisions(c.candidates(V_lag), V_lag)
    tcol = c.friction_collisions(col, V_lag, c.barrier(KAPPA), MU)
    assert len(tcol) > 0
    return c, c.ipctk.FrictionPotential(EPS_V * H), tcol, q_lag


def _terms(c, fp, tcol):
    """(energy, gradient, Hessian) of the friction potential over body displacements U (N, 3)
    (obstacles do not move: zero displacement)."""
    def col_u(U):
        return c.collision_vertices(U, None if c.K == 0 else np.zeros((c.K, 3)))

    def energy(U):
        return float(fp(tcol, c.mesh, col_u(U)))

    def gradient(U):
        return c.to_full_grad(fp.gradient(tcol, c.mesh, col_u(U)))

    def hessian(U):
        return c.to_full_hess(fp.hessian(tcol, c.mesh, col_u(U), c.ipctk.PSDProjectionMethod.NONE))

    return energy, gradient, hessian


@pytest.mark.parametrize("obstacle", ["plane", "mesh"])
@pytest.mark.parametrize("regime, speed", [("static", 2e-4), ("sliding", 5e-3)])
def test_friction_energy_gradient_hessian_chain(obstacle, regime, speed):
    """A sliding and spinning body: tangential displacements of 2e-6 m (inside the mollifier)
    or 5e-5 m (sliding) per step."""
    c, fp, tcol, q_lag = _friction(obstacle, 0)
    rng = np.random.default_rng(1)
    centre = q_lag.mean(0)
    v = np.array([speed, 0.4 * speed, 0.0]) + np.cross([0.0, 0.0, 20.0 * speed], q_lag - centre)
    v += 0.05 * speed * rng.standard_normal(v.shape)
    U = H * v
    ut = np.linalg.norm(U[q_lag[:, 2] < 1e-3, :2], axis=1)
    assert (ut < EPS_V * H).all() if regime == "static" else (ut > EPS_V * H).all()
    energy, gradient, hessian = _terms(c, fp, tcol)
    assert energy(U) > 0
    check_chain(energy, gradient, hessian, U, 1e-4 * EPS_V * H)


@pytest.mark.parametrize("order", [1, 2])
def test_displacement_gain_is_the_velocity_gain(order):
    """The step's friction term is fp(U(q)) / velocity_gain with U = h v(q): its gradient in q is
    fp's gradient in U and its Hessian velocity_gain times fp's (``IncrementalPotential.grad_hess``)."""
    bdf = BDFStep(order, H, omega=0.7)
    rng = np.random.default_rng(2)
    q_n, q_prev = rng.standard_normal((2, 5, 3))
    q = q_n + 1e-3 * rng.standard_normal((5, 3))
    J = fd_jacobian(lambda x: bdf.velocity(x, q_n, q_prev) * bdf.h, q, 1e-6)
    assert np.abs(J - bdf.velocity_gain * np.eye(15)).max() < 1e-8
