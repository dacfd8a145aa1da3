"""The incremental potential (``rbadv.sim.forward.potential.IncrementalPotential``) used alone,
without a Simulator or Newton: energy -> gradient -> Hessian by finite differences, damping on."""
from __future__ import annotations

import numpy as np

from rbadv.sim.forward.collisions import CollisionQueries
from rbadv.sim.forward.potential import IncrementalPotential
from rbadv.sim.integrator import BDFStep
from rbadv.sim.material import Material
from rbadv.sim.model import BodySpec, SimOptions, build_model

from simhelpers import grid_box


def _potential(viscosity=0.0):
    box = grid_box(size=(0.1, 0.1, 0.1), cells=(2, 2, 2))
    model = build_model([BodySpec("box", box)], options=SimOptions(h=0.01, gravity=(0.0, 0.0, -9.81)))
    mat = Material.uniform(model.num_tets, E=1e6, nu=0.3, rho=1000.0, viscosity=viscosity)
    pot = IncrementalPotential(model, mat, CollisionQueries(model.contact))
    rng = np.random.default_rng(1)
    q_n = model.rest + rng.normal(0, 2e-3, model.rest.shape)
    q_prev = model.rest + rng.normal(0, 2e-3, model.rest.shape)
    bdf = BDFStep(2, 0.01, 1.0)
    v_n = (q_n - q_prev) / 0.01
    q_tilde = bdf.predictor(q_n, v_n, q_prev, np.zeros_like(v_n))
    ctx = dict(q_tilde=q_tilde, q_n=q_n, q_prev=q_prev, bdf=bdf, pot=None, fric=None, obstacle=None,
               damp=pot.damping_history(bdf, q_n, q_prev))
    q = q_n + rng.normal(0, 2e-3, q_n.shape)
    return pot, ctx, q, rng


def test_gradient_is_the_energy_derivative():
    """Central differences of ``energy`` along random directions match ``gradient`` and
    ``grad_hess``'s gradient, undamped and damped (the damped difference is not small: the
    damping term is checked, not hidden)."""
    for eta in (0.0, 50.0):
        pot, ctx, q, rng = _potential(eta)
        assert (ctx["damp"] is None) == (eta == 0.0)
        g = pot.gradient(q, ctx, None, None)
        g2, _ = pot.grad_hess(q, ctx, None, None, {k: 0.0 for k in ("assembly", "contact")})
        np.testing.assert_allclose(g, g2, rtol=1e-12, atol=1e-15 * np.abs(g).max())
        for _ in range(3):
            d = rng.normal(size=q.shape)
            eps = 1e-6
            fd = (pot.energy(q + eps * d, ctx, None, None) - pot.energy(q - eps * d, ctx, None, None)) / (2 * eps)
            an = float((g * d).sum())
            assert abs(an) > 1e-6
            assert abs(fd - an) <= 1e-6 * abs(an), (fd, an)
        if eta:
            undamped, ctx0, *_ = _potential(0.0)
            assert np.abs(g - undamped.gradient(q, ctx0, None, None)).max() > 1e-3 * np.abs(g).max()


def test_hessian_is_the_gradient_derivative_without_projection():
    """With the PSD projection off, ``grad_hess``'s matrix times a direction equals the central
    difference of the gradient (the projection on: the same at this small, convex state)."""
    pot, ctx, q, rng = _potential(50.0)
    mdl = pot.model
    pot.project = False
    _, data = pot.grad_hess(q, ctx, None, None, {k: 0.0 for k in ("assembly", "contact")})
    H = mdl.pattern.matrix(data)
    d = rng.normal(size=q.shape)
    eps = 1e-6
    fd = (pot.gradient(q + eps * d, ctx, None, None) - pot.gradient(q - eps * d, ctx, None, None)) / (2 * eps)
    free = mdl.free_index >= 0
    an = (H @ d.reshape(-1)[free])
    np.testing.assert_allclose(an, fd.reshape(-1)[free], rtol=1e-5, atol=1e-7 * np.abs(an).max())
