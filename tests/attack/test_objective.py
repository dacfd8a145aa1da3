"""The attack's objective terms (rbadv.attack.objective) against central finite differences.

Every check is a directional derivative along a seeded random direction: the analytic side is
torch autograd through the code under test, the other side a central difference of the same
code's forward value (float64, no autograd). The terms are polynomials of low degree in q and v
(divergence, target cost and velocity cost are quadratic: a central difference of a quadratic
has no truncation error) and smooth rational functions of the masses and of the velocities
(direction): their step keeps the truncation error (~h^2) below 1e-8 relative (measured at most
5e-9, against the 1e-7 asserted). Each check also
asserts that the finite difference is far above its round-off noise (so it cannot pass on two
vanishing numbers) and that a deliberately wrong derivative (the analytic one times 1.01, or the
one evaluated at a perturbed input) would be rejected by the same tolerance.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from rbadv.attack.objective import (
    OBJECTIVE_KINDS,
    Objective,
    direction_change,
    divergence,
    target_cost,
    velocity_cost,
)

TOL = 1e-7
"""relative error allowed between the autograd and the finite-difference directional derivative"""
H_QUAD = 1e-2
"""step of the quadratic terms (q, v of divergence, target and velocity cost): no truncation error"""
H_SMOOTH = 3e-5
"""step of the rational ones (masses, direction): truncation ~ h^2 = 1e-9 relative"""
EPS = np.finfo(np.float64).eps
S, N, START, STOP = 4, 11, 2, 9
"""S steps (S + 1 samples), N vertices of which START:STOP are the tracked body"""
HORIZON = 0.3  # tau [s]


def _central(f, x: torch.Tensor, d: torch.Tensor, h: float) -> tuple[float, float]:
    """(central difference of the scalar f at x along d with step h, its round-off noise bound)."""
    with torch.no_grad():
        fp, fm = float(f(x + h * d)), float(f(x - h * d))
    return (fp - fm) / (2.0 * h), 16.0 * EPS * max(abs(fp), abs(fm), 1e-300) / h


def _analytic(f, x: torch.Tensor, d: torch.Tensor) -> float:
    """The directional derivative grad f(x) . d from torch autograd."""
    xt = x.detach().clone().requires_grad_(True)
    y = f(xt)
    if not y.requires_grad:  # f does not read x at all
        return 0.0
    (g,) = torch.autograd.grad(y, xt, allow_unused=True)
    return 0.0 if g is None else float((g * d).sum())


def _check(f, x: torch.Tensor, d: torch.Tensor, h: float, tol: float = TOL) -> tuple[float, float]:
    """Assert autograd's grad f(x) . d equals the central difference to ``tol`` (relative), that the
    difference is resolved (noise below tol / 10 of it) and that the analytic value times 1.01
    would fail; returns (analytic, fd)."""
    fd, noise = _central(f, x, d, h)
    an = _analytic(f, x, d)
    assert abs(fd) > 0 and noise < 0.1 * tol * abs(fd), f"FD {fd:.3g} not resolved above its noise {noise:.3g}"
    err = abs(an - fd) / abs(fd)
    assert err < tol, f"autograd {an:.17g} vs FD {fd:.17g}: relative error {err:.3g} (allowed {tol:g})"
    assert abs(1.01 * an - fd) / abs(fd) > 100 * tol  # a 1 % wrong derivative is rejected
    return an, fd


def _data(seed: int = 0):
    """Random trajectories (S+1, N, 3), a reference for the tracked body, weights and masses."""
    rng = np.random.default_rng(seed)
    t = lambda a: torch.from_numpy(np.asarray(a, np.float64))  # noqa: E731
    qs = t(rng.normal(0.0, 0.1, (S + 1, N, 3)) + [0.0, 0.0, 0.5])
    vs = t(rng.normal(0.0, 1.0, (S + 1, N, 3)) + [1.0, 0.5, 2.0])
    n = STOP - START
    q_ref = qs[:, START:STOP] + t(rng.normal(0.0, 0.02, (S + 1, n, 3)))
    v_ref = vs[:, START:STOP] + t(rng.normal(0.0, 0.3, (S + 1, n, 3)))
    masses = t(rng.uniform(0.5, 2.0, N))
    m_ref = t(rng.uniform(0.5, 2.0, n))
    return dict(qs=qs, vs=vs, q_ref=q_ref, v_ref=v_ref, masses=masses, weights=m_ref / m_ref.sum(), rng=rng)


def _dir(rng, shape, scale=1.0) -> torch.Tensor:
    """A random direction (normal entries of standard deviation ``scale``)."""
    return torch.from_numpy(rng.normal(0.0, scale, shape))


@pytest.mark.parametrize("orientation_weight", [1.0, 0.3, 0.0])
def test_divergence_gradient_matches_fd(orientation_weight):
    """divergence(): d D along random directions of the positions (all samples), of the final
    velocities alone and of the final positions alone equals the central difference; with
    orientation_weight 1 D is the mass-weighted mean squared vertex distance plus tau^2 times the
    final one (parallel axis theorem: an independent value check of the com split)."""
    D = _data(0)
    q, v = D["qs"][:, START:STOP], D["vs"][:, START:STOP]
    w, rng = D["weights"], D["rng"]
    fq = lambda x: divergence(x, v, D["q_ref"], D["v_ref"], w, HORIZON, orientation_weight)  # noqa: E731
    fv = lambda x: divergence(q, x, D["q_ref"], D["v_ref"], w, HORIZON, orientation_weight)  # noqa: E731
    _check(fq, q, _dir(rng, q.shape, 0.1), H_QUAD)
    last = torch.zeros(q.shape, dtype=torch.float64)
    last[-1] = _dir(rng, q.shape[1:])
    _check(fv, v, last, H_QUAD)  # the final velocities
    _check(fq, q, 0.1 * last, H_QUAD)  # the final positions
    # only q[1:] and v[-1] enter: autograd and FD agree that the rest has no effect
    earlier = torch.zeros(q.shape, dtype=torch.float64)
    earlier[:-1] = _dir(rng, (S,) + q.shape[1:])
    assert _analytic(fv, v, earlier) == 0.0 and _central(fv, v, earlier, H_QUAD)[0] == 0.0
    first = torch.zeros(q.shape, dtype=torch.float64)
    first[0] = _dir(rng, q.shape[1:])
    assert _analytic(fq, q, first) == 0.0 and _central(fq, q, first, H_QUAD)[0] == 0.0
    if orientation_weight == 1.0:
        dq, dv = q[1:] - D["q_ref"][1:], v[-1] - D["v_ref"][-1]
        plain = torch.einsum("n,snk->s", w, dq * dq).mean() + HORIZON**2 * torch.einsum("n,nk->", w, dv * dv)
        assert float(fq(q)) == pytest.approx(float(plain), rel=1e-13)


def test_target_cost_gradient_matches_fd():
    """target_cost(): d (x_c(S) - target)^2 along a random direction of all positions and of the
    final x coordinates alone equals the central difference; only the final x enters (the
    derivative along the other coordinates is zero on both sides)."""
    D = _data(1)
    q, w, rng = D["qs"][:, START:STOP], D["weights"], D["rng"]
    f = lambda x: target_cost(x, w, 0.37)  # noqa: E731
    _check(f, q, _dir(rng, q.shape, 0.1), H_QUAD)
    dx = torch.zeros(q.shape, dtype=torch.float64)
    dx[-1, :, 0] = _dir(rng, q.shape[1])
    an, _ = _check(f, q, dx, H_QUAD)
    xc = float(w @ q[-1, :, 0])
    assert an == pytest.approx(2.0 * (xc - 0.37) * float(w @ dx[-1, :, 0]), rel=1e-13)  # closed form
    dyz = torch.zeros(q.shape, dtype=torch.float64)
    dyz[-1, :, 1:] = _dir(rng, (q.shape[1], 2))
    assert _analytic(f, q, dyz) == 0.0 and _central(f, q, dyz, H_QUAD)[0] == 0.0


def test_direction_change_gradient_matches_fd():
    """direction_change(): 1 - cos theta is differentiated correctly w.r.t. the final velocities,
    the run's own weights (as masses: weights = m / sum m) and the reference velocities."""
    D = _data(2)
    v, w, rng = D["vs"][:, START:STOP], D["weights"], D["rng"]
    m = D["masses"][START:STOP]
    f = lambda x: direction_change(x, w, D["v_ref"], w)  # noqa: E731
    last = torch.zeros(v.shape, dtype=torch.float64)
    last[-1] = _dir(rng, v.shape[1:])
    _check(f, v, last, H_SMOOTH)
    fm = lambda x: direction_change(v, x / x.sum(), D["v_ref"], w)  # noqa: E731
    _check(fm, m, m * _dir(rng, m.shape), H_SMOOTH)
    fr = lambda x: direction_change(v, w, x, w)  # noqa: E731
    _check(fr, D["v_ref"], last, H_SMOOTH)


def test_velocity_cost_gradient_matches_fd():
    """velocity_cost(): tau^2 |v_c(S) - v_target|^2 is differentiated correctly w.r.t. the final
    velocities and the masses the centre of mass is weighed by."""
    D = _data(3)
    v, rng = D["vs"][:, START:STOP], D["rng"]
    m = D["masses"][START:STOP]
    target = torch.tensor([0.2, -0.1, 3.0], dtype=torch.float64)
    f = lambda x: velocity_cost(x, m / m.sum(), target, HORIZON)  # noqa: E731
    _check(f, v, _dir(rng, v.shape), H_QUAD)
    fm = lambda x: velocity_cost(v, x / x.sum(), target, HORIZON)  # noqa: E731
    _check(fm, m, m * _dir(rng, m.shape), H_SMOOTH)


def _objective(kind: str, D) -> Objective:
    return Objective(kind, START, STOP, D["q_ref"], D["v_ref"], D["weights"], HORIZON, orientation_weight=0.7,
                     target=0.37, target_velocity=(0.2, -0.1, 3.0))


READS = {"divergence": "qv", "direction": "vm", "target_x": "q", "target_velocity": "vm"}
"""which of the positions (q), velocities (v) and run's masses (m) each kind's objective reads"""


@pytest.mark.parametrize("kind", OBJECTIVE_KINDS)
def test_objective_value_gradient_matches_fd(kind):
    """Objective.value(): the reward's derivative w.r.t. all vertices' positions, velocities and
    the run's own lumped masses equals the central difference, for the inputs the kind reads
    (divergence: q, v; direction: v, m; target_x: q; target_velocity: v, m). Where an input does
    not enter (another kind's input, the untracked vertices, the untracked vertices' masses)
    autograd and FD agree that it has no effect."""
    D = _data(4)
    obj, rng = _objective(kind, D), D["rng"]
    qs, vs, m = D["qs"], D["vs"], D["masses"]
    fs = dict(q=(lambda x: obj.value(x, vs, m), qs, _dir(rng, qs.shape, 0.1), H_QUAD),
              v=(lambda x: obj.value(qs, x, m), vs, _dir(rng, vs.shape), H_SMOOTH if kind == "direction" else H_QUAD),
              m=(lambda x: obj.value(qs, vs, x), m, m * _dir(rng, m.shape), H_SMOOTH))
    for name, (f, x, d, h) in fs.items():
        if name in READS[kind]:
            _check(f, x, d, h)
        else:
            assert _analytic(f, x, d) == 0.0 and _central(f, x, d, h)[0] == 0.0, name
        outside = d.clone()
        if outside.ndim == 3:
            outside[:, START:STOP] = 0.0  # the untracked vertices' positions, velocities
        else:
            outside[START:STOP] = 0.0  # and masses do not enter
        assert _analytic(f, x, outside) == 0.0 and _central(f, x, outside, h)[0] == 0.0, name


@pytest.mark.parametrize("kind", OBJECTIVE_KINDS)
def test_objective_scores_gradients_match_fd(kind):
    """Objective.scores(): each of (objective, divergence, target cost) is differentiated
    correctly along one random direction of (qs, vs, masses) together; the objective is the
    divergence, 1 - cos theta or minus the target cost, as documented, and value() is its first."""
    D = _data(5)
    obj, rng = _objective(kind, D), D["rng"]
    qs, vs, m = D["qs"], D["vs"], D["masses"]
    n_q, n_v = qs.numel(), vs.numel()
    x = torch.cat([qs.reshape(-1), vs.reshape(-1), m])
    d = torch.cat([_dir(rng, n_q, 0.1), _dir(rng, n_v), m * _dir(rng, N)])

    def unpack(y):
        return y[:n_q].reshape(qs.shape), y[n_q:n_q + n_v].reshape(vs.shape), y[n_q + n_v:]

    o, div, tc = obj.scores(qs, vs, m)
    assert float(obj.value(qs, vs, m)) == float(o)
    if kind == "divergence":
        assert float(o) == float(div) and tc is None
    elif kind == "direction":
        assert tc is None and 0.0 < float(o) < 2.0
    else:
        assert float(o) == -float(tc)
    for i in range(3 if tc is not None else 2):
        _check(lambda y, i=i: obj.scores(*unpack(y))[i], x, d, H_SMOOTH)


def test_a_gradient_at_a_perturbed_input_is_rejected():
    """The tolerance is tight enough that the gradient taken at a slightly perturbed trajectory
    (1 % of the positions' and velocities' spread) fails the finite-difference comparison at the
    true one, for every objective kind: the checks above would catch a derivative evaluated at the
    wrong point (e.g. a stale or shifted input)."""
    D = _data(6)
    rng = D["rng"]
    qs, vs, m = D["qs"], D["vs"], D["masses"]
    for kind in OBJECTIVE_KINDS:
        obj = _objective(kind, D)
        if "v" in READS[kind]:
            f, x, scale = (lambda y: obj.value(qs, y, m)), vs, 1.0  # noqa: E731
        else:
            f, x, scale = (lambda y: obj.value(y, vs, m)), qs, 0.1  # noqa: E731
        d = _dir(rng, x.shape, scale)
        fd, _ = _central(f, x, d, H_SMOOTH)
        assert abs(_analytic(f, x, d) - fd) / abs(fd) < TOL, kind
        wrong = _analytic(f, x + _dir(rng, x.shape, 0.01 * scale), d)
        assert abs(wrong - fd) / abs(fd) > 100 * TOL, kind


def test_direction_gradient_is_bounded_near_rest():
    """The direction objective's gradient w.r.t. the final velocities is -(b^ - (a^.b^) a^) / |a|
    (a, b the run's and the reference's com velocities) while |a| >= DIRECTION_SMOOTHING |b|: it
    grows like 1/|a| there; below, the smoothed speed keeps it under 2 / (DIRECTION_SMOOTHING |b|)
    times the weights' size, and it is still the FD derivative (inside the blend and at its edge)."""
    from rbadv.attack.objective import DIRECTION_SMOOTHING

    D = _data(7)
    v, w, rng = D["vs"][:, START:STOP].clone(), D["weights"], D["rng"]
    f = lambda x: direction_change(x, w, D["v_ref"], w)  # noqa: E731
    a0 = float(torch.linalg.vector_norm(torch.einsum("n,nk->k", w, v[-1])))
    nb = float(torch.linalg.vector_norm(torch.einsum("n,nk->k", w, D["v_ref"][-1])))
    edge = DIRECTION_SMOOTHING * nb / a0  # the scale at which |a| = DIRECTION_SMOOTHING |b|

    def grad_norm(s):
        x = v.clone()
        x[-1] = s * v[-1]
        x.requires_grad_(True)
        (g,) = torch.autograd.grad(f(x), x)
        return float(torch.linalg.vector_norm(g)), x.detach()

    g1, _ = grad_norm(1.0)
    g_exact, _ = grad_norm(2 * edge)
    assert g_exact * 2 * edge == pytest.approx(g1, rel=1e-9)  # 1/|a| above the blend
    bound = 2.0 / (DIRECTION_SMOOTHING * nb) * float(torch.linalg.vector_norm(w))
    for s in (0.5 * edge, 1e-3 * edge, 1e-9, 0.0):
        gs, _ = grad_norm(s)
        assert np.isfinite(gs) and gs <= bound, (s, gs, bound)
    for s in (0.5 * edge, 0.99 * edge):
        _, x = grad_norm(s)
        last = torch.zeros(v.shape, dtype=torch.float64)
        last[-1] = _dir(rng, v.shape[1:], s * a0)  # a step relative to the (small) speed
        _check(f, x, last, 1e-3 * H_SMOOTH, tol=1e-5)  # h d stays inside the blend


def test_direction_is_refused_for_a_reference_at_rest():
    """A reference whose tracked body ends (nearly) at rest has no direction to change: the
    objective refuses it with one line naming the threshold."""
    from rbadv.attack.objective import DIRECTION_MIN_SPEED

    D = _data(9)
    obj = _objective("direction", D)
    v_ref = obj.v_ref.clone()
    v_ref[-1] *= 0.5 * DIRECTION_MIN_SPEED / float(torch.linalg.vector_norm(torch.einsum("n,nk->k", obj.weights,
                                                                                           v_ref[-1])))
    with pytest.raises(ValueError, match="direction: the reference's final speed") as e:
        Objective("direction", obj.start, obj.stop, obj.q_ref, v_ref, obj.weights, obj.horizon)
    assert "\n" not in str(e.value) and f"{DIRECTION_MIN_SPEED:g} m/s" in str(e.value)


def test_direction_objective_is_finite_at_zero_final_velocity():
    """A run whose tracked body ends at rest (v_c(S) = 0) has no direction: the direction
    objective and its gradient should stay finite (e.g. a floor on |v_c|). Currently they are NaN
    (0/0); AttackProblem.evaluate turns a non-finite reward into a SimulationError."""
    D = _data(8)
    obj = _objective("direction", D)
    vs = D["vs"].clone()
    vs[-1] = 0.0
    vs.requires_grad_(True)
    val = obj.value(D["qs"], vs, D["masses"])
    (g,) = torch.autograd.grad(val, vs)
    assert torch.isfinite(val) and torch.isfinite(g).all()
    assert float(val) == pytest.approx(1.0, abs=1e-15)
