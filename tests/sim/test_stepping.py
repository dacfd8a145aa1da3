"""The stepping plan (rbadv.sim.forward.stepping): adaptive internal steps, physical barrier
stiffness, retries, CCD-checked handles, friction from the first contact step, energy at impacts."""
from __future__ import annotations

import numpy as np
import pytest

from rbadv.runtime.errors import SimulationError
from rbadv.scene.outcome import rigid_motion
from rbadv.sim.drop import drop_simulator
from rbadv.sim.model import BodySpec, Handle, Plane, SimOptions, build_model
from rbadv.sim.simulator import Material, Simulator

from simhelpers import ball, grid_box

Z = np.array([0.0, 0.0, 1.0])


def _sim(bodies, mat_kw=None, planes=(), handles=(), **opts):
    model = build_model(bodies, planes=planes, handles=handles, options=SimOptions(**opts))
    kw = dict(E=1e9, nu=0.3, rho=1000.0)
    kw.update(mat_kw or {})
    return Simulator(model, Material.uniform(model.num_tets, **kw))


def test_adaptive_steps_resolve_the_drop_bounce():
    """A 65 GPa sphere's contact (~0.2 ms) inside a 10 ms step rebounds with whatever BDF-2
    makes of it (e < 0.6 with fixed steps); the plan resolves it in internal steps (e near the
    converged 0.99; measured: docs/measurements/tests.md), keeps the samples on the h grid, grows
    the step back to h in free flight, and the differentiable rollout takes the same steps."""
    from rbadv.sim.adjoint.rollout import differentiable_rollout

    e, diags = {}, {}
    for adaptive in (False, True):
        sim = drop_simulator(target_tets=300, options=SimOptions(h=0.01, adaptive=adaptive))
        tr = sim.rollout(5)
        assert len(tr.times) == 6 and np.allclose(np.diff(tr.times), 0.01, rtol=0, atol=1e-15)
        assert np.nanmin(tr.diagnostics["min_distance_m"]) > 0
        e[adaptive] = rigid_motion(tr, 0).lin_vel[:, 2].max() / -rigid_motion(tr, 0).lin_vel[:, 2].min()
        diags[adaptive] = tr.diagnostics
    assert e[False] < 0.6 and 0.98 < e[True] < 1.0, e
    sub = diags[True]["substeps"]
    assert sub[0] > 20 and sub[-1] == 1, sub  # the impact (t = 4 ms) resolved, then back to h
    assert diags[True]["h_min"][0] < 1e-4
    qs, _ = differentiable_rollout(sim, steps=5)
    np.testing.assert_allclose(qs[-1].detach().numpy(), tr.positions[-1], rtol=0, atol=1e-9)


def test_steps_grow_back_in_resting_contact():
    """A ball set down on the floor at 0.1 m/s with BDF-1 (dissipative: with resolved BDF-2
    steps an elastic ball keeps bouncing, as it should): the landing and the bounces are
    resolved; once it rests on the floor the internal steps are back to h."""
    m = ball(radius=0.05, center=(0, 0, 0.0512))
    sim = _sim([BodySpec("b", m, velocity=np.array([0.0, 0.0, -0.1]))], planes=[Plane(Z, np.zeros(3))], h=0.01,
               bdf_order=1)
    tr = sim.rollout(30)
    sub = tr.diagnostics["substeps"]
    assert sub[:5].max() > 3, sub  # the landing is resolved
    assert (sub[-10:] == 1).all(), sub  # resting: plain steps of h
    assert tr.diagnostics["min_distance_m"][-1] < 1e-3  # still in contact


def test_a_failed_newton_solve_is_retried_with_shorter_steps():
    """With a Newton budget of 8 some of the drop's contact steps fail (they need up to 11);
    the plan retries each with half the step until it converges, records the causes and
    completes; a budget no step can meet raises at the smallest step, naming it."""
    sim = drop_simulator(target_tets=300, options=SimOptions(h=0.01, max_newton_iterations=8))
    st, d = sim.step(sim.initial_state())
    assert d["retries"] > 0 and "newton" in d["failures"] and d["converged"]
    assert max(r for r in d["alphas"]) <= 1.0
    with pytest.raises(SimulationError, match="smallest step"):
        drop_simulator(target_tets=300, options=SimOptions(h=0.01, max_newton_iterations=1, min_step=1e-3)).rollout(2)


def test_failure_diagnostics_name_the_stalling_term():
    """A Newton failure's diagnostics name the vertex, body and dominant term where it stalls."""
    sim = drop_simulator(target_tets=300, options=SimOptions(h=0.01, adaptive=False, max_newton_iterations=2,
                                                             min_step=0.01))
    with pytest.raises(SimulationError) as info:
        sim.rollout(1)
    d = info.value.diagnostics
    assert d["cause"] == "newton" and d["stall_body"] == "sphere"
    assert 0 <= d["stall_vertex"] < sim.model.num_vertices
    assert set(d["stall_terms"]) == {"inertia", "strain_gravity", "barrier", "friction"}
    assert d["stall_terms"][d["stall_dominant"]] == max(d["stall_terms"].values()) > 0


def test_barrier_stiffness_is_physical_across_steps_and_orders():
    """While a pair is active the physical kappa is carried through every internal step, BDF
    order and step size (the incremental potential uses weight * kappa): between consecutive
    steps with pairs it only ever doubles (IPC's update while distances shrink below 1e-9 bbox),
    never rescales with the step; a fixed kappa is the scene's value in every step."""
    low = ball(radius=0.05, center=(0, 0, 0.0512))
    high = ball(radius=0.05, center=(0, 0, 0.0512 + 0.1 + 0.03))
    sim = _sim([BodySpec("low", low), BodySpec("high", high, velocity=np.array([0, 0, -1.0]))],
               planes=[Plane(Z, np.zeros(3))], h=0.005)
    st = sim.initial_state()
    seen = []
    for _ in range(12):
        iv = sim.plan.advance(st)
        for r in iv.steps:
            seen.append((r.diagnostics["kappa"], r.diagnostics["h"], r.diagnostics["bdf_order"],
                         r.diagnostics["min_distance_m"] < sim.opts.dhat))
        st = iv.state
    hs = {h for _, h, _, _ in seen}
    assert len(hs) > 3 and {o for _, _, o, _ in seen} == {1, 2}
    # consecutive internal steps that both have pairs within dhat keep kappa exactly
    pairs = [(a[0], b[0]) for a, b in zip(seen, seen[1:]) if a[3] and b[3]]
    ratios = [np.log2(y / x) for x, y in pairs]
    assert len(pairs) > 10 and all(r >= 0 and abs(r - round(r)) < 1e-12 for r in ratios), ratios
    assert sum(r == 0 for r in ratios) > 0.8 * len(ratios)
    fixed = _sim([BodySpec("b", low, velocity=np.array([0, 0, -1.0]))], planes=[Plane(Z, np.zeros(3))], h=0.005,
                 kappa=3e9)
    iv = fixed.plan.advance(fixed.initial_state())
    assert all(r.diagnostics["kappa"] == 3e9 for r in iv.steps)


@pytest.mark.parametrize("h", [1e-2, 5e-3, 1e-3])
def test_a_stiff_body_never_leaves_a_plane_faster_than_it_hit_it(h):
    """Friction 0, no damping: the normal restitution e = |v_out| / |v_in| of the centre of mass
    stays <= 1 + 1e-3 for E from 1e9 to 1e13 Pa at scene steps of 1e-2, 5e-3 and 1e-3 s."""
    m = ball(radius=0.05, center=(0, 0, 0.0515))
    for E in (1e9, 1e11, 1e13):
        sim = _sim([BodySpec("b", m, velocity=np.array([0.2, 0.0, -1.0]))], mat_kw=dict(E=E, rho=2500.0),
                   planes=[Plane(Z, np.zeros(3))], h=h, gravity=None)
        steps = int(round(0.02 / h))
        tr = sim.rollout(steps)
        v = rigid_motion(tr, 0).lin_vel[:, 2]
        assert v[-1] > 0, (E, h, v)  # it left the plane
        assert v[-1] / -v[0] <= 1 + 1e-3, (E, h, v[-1] / -v[0])
        assert tr.diagnostics["energy_J"][-1] <= sim.mechanical_energy(tr.positions[0], tr.velocities[0]) * (1 + 2e-3)


def test_friction_acts_in_the_step_contact_begins():
    """A block landing while sliding: the internal step in which contact begins lags the friction
    at its frictionless solution and solves again, so the sliding slows in that very step."""
    m = grid_box(size=(0.04, 0.04, 0.02), cells=(2, 2, 1), origin=(0, 0, 0.0015))
    sim = _sim([BodySpec("blk", m, velocity=np.array([1.0, 0.0, -0.5]))], mat_kw=dict(E=1e8),
               planes=[Plane(Z, np.zeros(3))], h=0.01, friction=0.5)
    iv = sim.plan.advance(sim.initial_state())
    first = next(r for r in iv.steps if r.diagnostics["min_distance_m"] < sim.opts.dhat)
    assert first.diagnostics.get("friction_lag") == "solution"
    i = iv.steps.index(first)
    before = iv.steps[i - 1].state if i else sim.initial_state()
    mass = sim.lumped.numpy()
    vx = lambda s: float(mass @ s.v[:, 0] / mass.sum())  # noqa: E731
    assert vx(first.state) < vx(before) - 1e-6


def test_handle_motion_is_checked_by_ccd():
    """A handle whose prescribed motion drives the body into a plane: the plan shortens the
    steps while CCD allows the handle's motion and raises (cause handle_motion) once no step
    can, never moving a handle vertex through the plane."""
    m = grid_box(size=(0.1, 0.02, 0.02), cells=(4, 1, 1), origin=(0, 0, 0.005))
    ids = np.flatnonzero(m.vertices[:, 0] < 1e-9)

    def motion(t, X):
        return X - np.array([0.0, 0.0, 1.0]) * t  # down at 1 m/s: reaches the plane at 5 ms

    sim = _sim([BodySpec("b", m)], planes=[Plane(Z, np.zeros(3))], handles=[Handle("b", ids, motion)], h=0.01,
               gravity=None, min_step=1e-5)
    with pytest.raises(SimulationError) as info:
        sim.rollout(1)
    assert "handle" in str(info.value) and info.value.diagnostics.get("cause") == "handle_motion"
    assert info.value.trajectory is not None


def test_variable_internal_steps_are_second_order():
    """The simulator's variable-step BDF-2 (``Simulator.bdf_for``: omega = h / h_prev) converges at
    second order on a smooth problem: a soft 6-tet cube vibrating in free flight (no gravity, no
    contact), each output step replayed as three internal steps of relative sizes 1, 2, 0.7 (omega
    2, 0.35, 1.43). Halving the output step (same ratios) divides the change of the final positions
    by ~4 (3.80, 3.95 measured); with BDF-1 by ~2 (1.77). Measured on broken variants: omega = h_prev / h
    in ``bdf_for`` 2.58, 2.31; the fixed-step weight 4 h^2 / 9 on every step 2.92, 2.66."""
    T = 0.012
    m = grid_box(size=(0.1, 0.1, 0.1), cells=(1, 1, 1), origin=(-0.05, -0.05, -0.05))
    v0 = 5.0 * (m.vertices - m.vertices.mean(0)) + 0.2 * np.random.default_rng(0).standard_normal(m.vertices.shape)
    pattern = np.array([1.0, 2.0, 0.7]) / 3.7

    def final_q(n: int, order: int = 2) -> np.ndarray:
        sim = _sim([BodySpec("b", m)], mat_kw=dict(E=1e5), h=T / n, gravity=None, newton_tol=1e-11,
                   bdf_order=order)
        sim.model.initial_velocity[:] = v0
        tr = sim.rollout(n, schedule=[list(pattern * (T / n))] * n)
        assert tr.times[-1] == pytest.approx(T, rel=1e-12)
        return tr.positions[-1]

    qs = [final_q(n) for n in (16, 32, 64, 128)]
    d = [float(np.abs(a - b).max()) for a, b in zip(qs, qs[1:])]
    ratios = [a / b for a, b in zip(d, d[1:])]
    assert all(3.5 < r < 4.5 for r in ratios), (d, ratios)
    q1 = [final_q(n, order=1) for n in (16, 32, 64)]
    d1 = [float(np.abs(a - b).max()) for a, b in zip(q1, q1[1:])]
    assert d1[0] / d1[1] < 2.5, d1  # the comparison: a first-order method fails the bound above


def test_a_handled_body_counts_in_the_error_only_while_it_touches_something():
    """A bar swung about one end by a handle from rest, so that it rings, far from the plane: the handle's reaction to the ringing is an external wrench, which the step
    control used to read as contact (the bat after the hit, docs/speed-accuracy.md#rejected-steps).
    Untouched, the bar counts for nothing and the output steps run as whole internal steps; the
    bar near the plane counts again."""
    from rbadv.sim.forward.stepping import StepPlan

    m = grid_box(size=(0.3, 0.02, 0.02), cells=(6, 1, 1), origin=(0.0, -0.01, 0.5))
    ids = np.flatnonzero(m.vertices[:, 0] < 1e-9)
    w = 5.0  # rad/s about z through the origin

    def motion(t, X):
        c, s = np.cos(w * t), np.sin(w * t)
        return X @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])

    sim = _sim([BodySpec("b", m)], planes=[Plane(Z, np.zeros(3))], handles=[Handle("b", ids, motion)],
               h=0.005, gravity=None)
    plan = StepPlan(sim)
    assert plan.handled == {0}
    tr = sim.rollout(6)
    assert int(tr.diagnostics["rejected"].sum()) == 0 and int(tr.diagnostics["substeps"].sum()) == 6
    st = sim.initial_state()
    assert plan._untouched_handled(st, st) == {0}
    import copy

    near = copy.copy(st)
    near.q = st.q - np.array([0.0, 0.0, 0.4995])  # the bar's underside 0.5 mm over the plane: within dhat
    assert plan._untouched_handled(st, near) == set() and plan._untouched_handled(near, near) == set()
