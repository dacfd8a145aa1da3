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


def _spring_error(n: int, pattern=(1.0, 2.0, 0.7), order: int = 2) -> float:
    """Global error at T = 1 s of variable-step BDF on a linear spring q'' = -w^2 q (one period),
    each step solved as the simulator does (the minimiser of 1/2 m (q - q~)^2 + weight 1/2 k q^2),
    with the steps of ``pattern`` (relative sizes) repeated n times: omega = h / h_prev cycles
    through 2, 0.35 and 1/0.7. The history (t = -h_prev) is exact. Returns
    max(|q - q(T)|, |v - v(T)| / w)."""
    w = 2.0 * np.pi
    m, k = 1.0, w * w
    exact = lambda t: (np.cos(w * t) + 0.3 * np.sin(w * t), w * (-np.sin(w * t) + 0.3 * np.cos(w * t)))  # noqa: E731
    H = 1.0 / (n * sum(pattern))
    hs = [p * H for p in pattern] * n
    h_prev, t = hs[-1], 0.0
    (q, v), (q_prev, v_prev) = exact(0.0), exact(-h_prev)
    for h in hs:
        step = BDFStep(order, h, h / h_prev)
        q_new = m * step.predictor(q, v, q_prev, v_prev) / (m + step.weight * k)
        v_new = step.velocity(q_new, q, q_prev)
        q_prev, v_prev, q, v, h_prev = q, v, q_new, v_new, h
        t += h
    assert t == pytest.approx(1.0, rel=1e-12)
    qe, ve = exact(t)
    return max(abs(q - qe), abs(v - ve) / w)


def test_variable_step_bdf2_is_second_order():
    """Variable-step BDF-2 (omega = h / h_prev in {2, 0.35, 1.43}, every step) on a linear spring:
    halving every step (the same ratios, twice as many steps) divides the global error by ~4 (order
    2), twice in a row: 3.95, 3.98 measured. BDF-1 gives 1.89, 1.95; broken variants: omega taken as 1
    (the fixed-step coefficients) 2.19, 2.10; the fixed-step weight 4 h^2 / 9 on every step 0.98, 1.00;
    q~ without the v_{n-1} term 1.01, 1.00 (the last two pass the exactness tests above)."""
    errs = [_spring_error(n) for n in (32, 64, 128)]
    ratios = [a / b for a, b in zip(errs, errs[1:])]
    assert all(3.7 < r < 4.3 for r in ratios), (errs, ratios)
    assert errs[-1] < 1e-3, errs
    bdf1 = [_spring_error(n, order=1) for n in (32, 64)]
    assert bdf1[0] / bdf1[1] < 2.5 and bdf1[1] > 20 * errs[1], bdf1  # the reference: a first-order method
