"""Newton's start (``rbadv.sim.forward.initial_guess.InitialGuess``) used alone, without a
Simulator: the rigid fit, the CCD-checked approach limit and the inversion pull-back."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from rbadv.sim.forward.initial_guess import InitialGuess, StepTooLarge
from rbadv.sim.integrator import BDFStep
from rbadv.sim.model import BodySpec, Plane, SimOptions, build_model
from rbadv.sim.state import State

from simhelpers import grid_box

Z = np.array([0.0, 0.0, 1.0])


def _start(planes=(), lift=0.2):
    box = grid_box(size=(0.1, 0.1, 0.1), cells=(2, 2, 2)).transformed(translation=np.array([0.0, 0.0, lift]))
    model = build_model([BodySpec("box", box)], planes=list(planes), options=SimOptions(h=0.01))
    lumped = np.random.default_rng(0).uniform(0.5, 2.0, model.num_vertices)  # uneven weights
    dmi = np.ascontiguousarray(model.dm_inv.numpy())
    return model, InitialGuess(model, lumped, dmi)


def test_rigid_fit_recovers_a_rigid_motion_exactly():
    """A predictor that is the body moved rigidly (rotation + translation) is its own rigid fit,
    to round-off, whatever the vertex weights; a deformed predictor is not (the fit keeps the
    body's shape): the check can fail."""
    model, start = _start()
    q_n = model.rest.copy()
    R = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix()
    c = q_n.mean(0)
    q_rigid = (q_n - c) @ R.T + c + np.array([0.01, -0.02, 0.03])
    fit = start.rigid_fit(q_n, q_rigid, handles=[])
    np.testing.assert_allclose(fit, q_rigid, atol=1e-13)
    q_def = q_rigid.copy()
    q_def[:, 0] *= 1.05  # a stretch: not a rigid motion
    fit2 = start.rigid_fit(q_n, q_def, handles=[])
    assert np.abs(fit2 - q_def).max() > 1e-4
    d = lambda q: np.linalg.norm(q[:, None] - q[None], axis=-1)  # noqa: E731
    np.testing.assert_allclose(d(fit2), d(q_n), atol=1e-12)  # the rest shape kept


def test_guess_without_contact_is_the_rigid_fit():
    """Without contact (no obstacle) the start is the rigid fit of the BDF predictor."""
    model, start = _start()
    st = State(0.0, model.rest.copy(), np.tile([0.3, 0.0, -1.0], (model.num_vertices, 1)))
    bdf = BDFStep(1, 0.01)
    q_tilde = bdf.predictor(st.q, st.v, None, None)
    q0 = start.guess(st, q_tilde, 0.01, None, None)
    np.testing.assert_allclose(q0, start.rigid_fit(st.q, q_tilde, []), atol=0)
    np.testing.assert_allclose(q0, q_tilde, atol=1e-14)  # a uniform velocity is a rigid motion


def test_approach_limit_asks_for_a_shorter_step():
    """A box 2 mm above a plane falling at 1 m/s for 10 ms would reach it at 2/10 of the step: the
    start raises StepTooLarge with half the safe fraction (~0.1); at 0.1 m/s it does not."""
    model, start = _start(planes=[Plane(Z, np.zeros(3))], lift=0.002)
    for speed, raises in ((1.0, True), (0.1, False)):
        st = State(0.0, model.rest.copy(), np.tile([0.0, 0.0, -speed], (model.num_vertices, 1)))
        q_tilde = BDFStep(1, 0.01).predictor(st.q, st.v, None, None)
        if raises:
            with pytest.raises(StepTooLarge) as e:
                start.guess(st, q_tilde, 0.01, None, approach=set())
            assert e.value.cause == "approach" and 0.05 < e.value.fraction < 0.15, e.value.fraction
        else:
            start.guess(st, q_tilde, 0.01, None, approach=set())


def test_uninverted_pulls_an_inverting_start_back_inside():
    """A start that inverts tets is moved back along the segment to 0.8 of the first det F = 0:
    every tet of the result has det F > 0."""
    from rbadv.sim.energies import nh_kernels

    model, start = _start()
    st = State(0.0, model.rest.copy(), np.zeros((model.num_vertices, 3)))
    q = st.q.copy()
    top = q[:, 2] > 0.25 - 1e-9
    q[top, 2] -= 0.15  # the top face through the bottom one
    assert nh_kernels.min_det(q, model.tets, start.k_dmi) < 0
    g = start.uninverted(st, q)
    assert 0 < nh_kernels.min_det(g, model.tets, start.k_dmi) < 1
