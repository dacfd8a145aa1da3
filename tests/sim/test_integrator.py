"""rbadv.sim.integrator: variable-step BDF coefficients, weights and predictors."""
import numpy as np
import pytest

from rbadv.sim.integrator import MAX_RATIO, BDFStep


@pytest.mark.parametrize("omega", [0.25, 0.5, 1.0, 1.7, MAX_RATIO])
def test_bdf2_velocity_is_exact_for_quadratic_motion(omega):
    """Variable-step BDF-2 differentiates q(t) = c0 + c1 t + c2 t^2 exactly at t_{n+1}."""
    h = 1e-2
    step = BDFStep(2, h, omega)
    c = np.array([0.3, -1.2, 4.5])
    q = lambda t: c[0] + c[1] * t + c[2] * t * t  # noqa: E731
    t1, t0 = 1.0, 1.0 - h
    tm = t0 - h / omega
    v = step.velocity(q(t1), q(t0), q(tm))
    assert v == pytest.approx(c[1] + 2 * c[2] * t1, rel=1e-10)


@pytest.mark.parametrize("omega", [0.5, 1.0, 2.0])
def test_bdf2_predictor_gives_the_state_with_zero_force(omega):
    """Without forces the step's minimiser is q~: BDF-2's velocity at q~ matches the velocity
    formula applied to the velocities (a free body keeps a linear motion exactly)."""
    h = 1e-2
    step = BDFStep(2, h, omega)
    v0 = np.array([1.0, -2.0, 0.5])
    qn = np.array([0.1, 0.2, 0.3])
    q_prev = qn - v0 * h / omega
    qt = step.predictor(qn, v0, q_prev, v0)
    np.testing.assert_allclose(qt, qn + h * v0, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(step.velocity(qt, qn, q_prev), v0, rtol=1e-12)


def test_fixed_step_values_and_bdf1():
    s2, s1 = BDFStep(2, 0.01), BDFStep(1, 0.01)
    assert s2.coefficients == pytest.approx((1.5, 2.0, 0.5))
    assert s2.weight == pytest.approx(4 * 0.01**2 / 9)
    assert s1.coefficients == (1.0, 1.0, 0.0) and s1.weight == pytest.approx(1e-4)
    assert s1.velocity_gain == 1.0 and s2.velocity_gain == pytest.approx(1.5)
    q, v = np.array([1.0]), np.array([2.0])
    assert s1.predictor(q, v, None, None) == pytest.approx(1.02)
