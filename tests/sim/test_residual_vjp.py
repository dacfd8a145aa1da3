"""The compiled VJP of the step's smooth residual (``smooth_residual_vjp``, what the adjoint gives
every input) against torch's autograd through the differentiable reference ``smooth_residual``."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from simhelpers import grid_box

from rbadv.sim.adjoint.backward import RESIDUAL_INPUTS, smooth_residual, smooth_residual_vjp
from rbadv.sim.integrator import BDFStep
from rbadv.sim.model import BodySpec, SimOptions, build_model
from rbadv.sim.simulator import Material, Simulator


@pytest.mark.parametrize("order,damped,barrier,only", [(2, True, True, None), (1, True, False, None),
                                                      (2, False, False, None), (2, True, False, "E")])
def test_compiled_vjp_matches_autograd(order, damped, barrier, only):
    """Every input at once, and one alone (only E, of a damped material: what the README's
    example asks)."""
    m = grid_box(cells=(2, 1, 1))
    opts = dict(inversion_barrier=0.2, inversion_barrier_stiffness=3e5) if barrier else {}
    model = build_model([BodySpec("b", m)], options=SimOptions(h=1e-3, **opts))
    rng = np.random.default_rng(order + 2 * damped)
    T, N = model.num_tets, model.num_vertices
    u = lambda lo, hi: torch.tensor(rng.uniform(lo, hi, T))  # noqa: E731
    mat = Material(u(1e5, 1e7), u(0.2, 0.45), u(500.0, 3000.0), u(0.3, 1.0), u(0.0, 50.0) if damped else None)
    sim = Simulator(model, mat)
    X = model.rest
    qs = [X + 0.005 * rng.standard_normal(X.shape) for _ in range(3)]
    vs = [rng.standard_normal(X.shape) for _ in range(2)]
    bdf = BDFStep(2, 1e-3, 0.8) if order == 2 else BDFStep(1, 1e-3)
    q1, q_n, q_p = qs
    v_n, v_p = vs
    if order == 1:
        q_p = v_p = None
    y = rng.standard_normal(X.shape)
    tensors = [None if x is None else torch.tensor(x).requires_grad_(True) for x in (q_n, v_n, q_p, v_p)]
    mats = [None if x is None else x.clone().requires_grad_(True) for x in mat.tensors()]
    r = smooth_residual(model, bdf, sim.g, torch.tensor(q1), *tensors, *mats)
    leaves = [x for x in tensors + mats if x is not None]
    ref = torch.autograd.grad(r, leaves, grad_outputs=torch.tensor(y), allow_unused=True)
    names = [n for n, x in zip(RESIDUAL_INPUTS, tensors + mats) if x is not None and (only is None or n == only)]
    ref = [g for n, x, g in zip([n for n, x in zip(RESIDUAL_INPUTS, tensors + mats) if x is not None], leaves, ref)
           if only is None or n == only]
    got = smooth_residual_vjp(model, sim.potential, bdf, q1, q_n, v_n, q_p, v_p, tuple(mat.tensors()), y,
                              dict.fromkeys(names, True))
    for n, g_ref in zip(names, ref):
        g = got[n]
        g = g.numpy() if isinstance(g, torch.Tensor) else g
        g_ref = np.zeros_like(g) if g_ref is None else g_ref.numpy()
        assert np.abs(g - g_ref).max() <= 1e-10 * max(np.abs(g_ref).max(), 1e-300), n
    assert N > 0
