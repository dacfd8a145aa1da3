"""The contact-window rigid step (rbadv.sim.forward.rigid_window.rigid_step) against what it promises.

While nothing is near, ``rigid_step`` advances each body without a Newton solve: its centre of
mass by the integrator's own free-flight recursion (BDF-1 from a state without history, BDF-2
after), its shape by a torque-free rotation with the current inertia (midpoint angular velocity),
dropping internal vibration; it refuses (returns None) when the swept path comes within
``contact_window_safety`` of a plane or another body. The tests use a small asymmetric box
(3 x 2 x 1 cells, 36 tets, inertia with three distinct principal moments) and check, through the
public entry points only (``rigid_step``, ``Simulator.initial_state``, ``Simulator.step``,
``State``), momentum, rigidity, the ballistic recursion, the FEM's centre of mass, the kinetic
energy, the dropped vibration and the refusals.

Differentiability: ``rigid_step`` is numpy-only and forward-only (``SimOptions.contact_window``:
"Forward only (not taped)"; the adjoint rollout never takes it), so there is no analytic
derivative to check against finite differences here.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from rbadv.sim.forward.rigid_window import rigid_step
from rbadv.sim.model import BodySpec, Plane, SimOptions, build_model
from rbadv.sim.simulator import Material, Simulator
from rbadv.sim.state import State

from simhelpers import grid_box

V0 = np.array([0.4, -0.3, 1.2])
"""[m/s] initial centre-of-mass velocity"""
W0 = np.array([3.0, -7.0, 5.0])
"""[rad/s] initial angular velocity (a generic axis)"""
G = np.array([0.0, 0.0, -9.8])


def _box(origin=(0.1, -0.2, 0.5)):
    return grid_box(size=(0.12, 0.07, 0.03), cells=(3, 2, 1), origin=origin)


def _sim(bodies, planes=(), **opts) -> Simulator:
    model = build_model(bodies, planes=planes, options=SimOptions(**opts))
    return Simulator(model, Material.uniform(model.num_tets, E=1e9, nu=0.3, rho=1000.0))


def _com(w, a):
    return w @ a / w.sum()


def _invariants(w, st: State):
    """(linear momentum [N s], angular momentum about the origin [N m s], kinetic energy [J])."""
    P = w @ st.v
    L = (w[:, None] * np.cross(st.q, st.v)).sum(0)
    K = 0.5 * (w * (st.v * st.v).sum(1)).sum()
    return P, L, K


def _inertia(w, q):
    r = q - _com(w, q)
    return (w * (r * r).sum(1)).sum() * np.eye(3) - (w[:, None] * r).T @ r


def _run(sim, st, h, n):
    """n rigid steps of h from st: the states after each (the first is st)."""
    out = [st]
    for k in range(n):
        r = rigid_step(sim, out[-1], h)
        assert r is not None, f"step {k}: the window was refused in free flight"
        d = r.diagnostics
        assert d["rigid_window"] and d["newton_iterations"] == 0 and d["h"] == h
        new = r.state
        assert new.rigid_window and new.t == pytest.approx(out[-1].t + h, abs=1e-15)
        assert np.array_equal(new.q_prev, out[-1].q) and new.h_prev == h  # the next step is BDF-2
        out.append(new)
    return out


def test_free_flight_conserves_momenta_and_keeps_the_body_rigid():
    """Without gravity, 20 rigid steps (h = 0.01 s, BDF-1 then BDF-2) of a spinning asymmetric
    box conserve its linear momentum (1e-12 relative) and its angular momentum about the origin
    (1e-11 relative; measured 3e-13), move its centre of mass by exactly v0 t (2e-14 m) and keep
    every pairwise vertex distance to 1e-13 (relative; measured 1e-14): the step is a rigid
    motion."""
    h = 0.01
    sim = _sim([BodySpec("b", _box(), velocity=V0, angular_velocity=W0)], gravity=None, h=h)
    w = sim.lumped.numpy()
    states = _run(sim, sim.initial_state(), h, 20)
    s0 = states[0]
    P0, L0, _ = _invariants(w, s0)
    c0, d0 = _com(w, s0.q), pdist(s0.q)
    for n, st in enumerate(states[1:], 1):
        P, L, _ = _invariants(w, st)
        assert np.linalg.norm(P - P0) < 1e-12 * np.linalg.norm(P0), n
        assert np.linalg.norm(L - L0) < 1e-11 * np.linalg.norm(L0), n
        np.testing.assert_allclose(_com(w, st.q), c0 + V0 * n * h, rtol=0, atol=2e-14)
        np.testing.assert_allclose(_com(w, st.v), V0, rtol=0, atol=1e-13)
        assert np.abs(pdist(st.q) / d0 - 1.0).max() < 1e-13, n


def test_spin_about_a_principal_axis_conserves_kinetic_energy_and_spin():
    """A spin about a principal axis of the (lumped) inertia (that of the smallest moment, a stable
    one) keeps the kinetic energy to 1e-13 (relative; measured 1e-14) and the angular velocity
    (about the centre of mass) to 1e-12 m/s over 20 steps."""
    h = 0.01
    probe = _sim([BodySpec("b", _box())], gravity=None, h=h)
    w = probe.lumped.numpy()
    _, axes = np.linalg.eigh(_inertia(w, probe.initial_state().q))
    omega = 6.0 * axes[:, 0]
    sim = _sim([BodySpec("b", _box(), velocity=V0, angular_velocity=omega)], gravity=None, h=h)
    states = _run(sim, sim.initial_state(), h, 20)
    K0 = _invariants(w, states[0])[2]
    for st in states[1:]:
        assert abs(_invariants(w, st)[2] / K0 - 1.0) < 1e-13
        r = st.q - _com(w, st.q)
        u = st.v - _com(w, st.v)
        np.testing.assert_allclose(u, np.cross(omega, r), rtol=0, atol=1e-12)


def test_generic_spin_kinetic_energy_drift_is_second_order():
    """Documents current behaviour: for a spin about a generic axis of an asymmetric body the
    kinetic energy is NOT conserved to round-off. The midpoint rotation loses energy
    monotonically (angular momentum stays exact); over 0.2 s of this spin the relative loss is
    -7.2e-6 at h = 0.01 s, -1.9e-6 at 0.005 s, -4.8e-7 at 0.0025 s: second order in h (ratio ~3.9
    per halving), i.e. the integrator's truncation error, not a round-off-level conservation."""
    drift = {}
    for h in (0.01, 0.005, 0.0025):
        sim = _sim([BodySpec("b", _box(), velocity=V0, angular_velocity=W0)], gravity=None, h=h)
        w = sim.lumped.numpy()
        states = _run(sim, sim.initial_state(), h, int(round(0.2 / h)))
        ks = np.array([_invariants(w, s)[2] for s in states])
        rel = ks / ks[0] - 1.0
        assert (np.diff(rel) < 0).all()  # a monotone loss, step by step
        drift[h] = rel[-1]
    assert -1e-5 < drift[0.01] < -1e-6
    for h in (0.01, 0.005):
        assert 3.5 < drift[h] / drift[h / 2] < 4.5, drift


@pytest.mark.parametrize("order", [1, 2])
def test_gravity_moves_the_com_by_the_integrators_ballistic_recursion(order):
    """Under gravity the centre-of-mass velocity is exactly ballistic, v0 + g t (1e-12 m/s), and
    the position is the integrator's discrete free flight (derived independently here):
    BDF-1 gives c0 + v0 t + g t^2 / 2 + g h t / 2; BDF-2 (after a BDF-1 start) gives
    c0 + v0 t + g t^2 / 2 + (3/4) g h^2 (1 - 3^-n), to 2e-14 m. The offset from the continuous
    parabola is the integrator's O(h) / O(h^2) error (0.49 mm / 0.73 mm here), far above the
    tolerance: the continuous formula itself would be rejected. The spin about the centre of mass
    is unaffected by gravity (angular momentum about it to 1e-12)."""
    h, n_steps = 0.01, 10
    sim = _sim([BodySpec("b", _box(), velocity=V0, angular_velocity=W0)], h=h, bdf_order=order)
    w = sim.lumped.numpy()
    states = _run(sim, sim.initial_state(), h, n_steps)
    c0 = _com(w, states[0].q)

    def spin(st):
        return (w[:, None] * np.cross(st.q - _com(w, st.q), st.v - _com(w, st.v))).sum(0)

    L0 = spin(states[0])
    for n, st in enumerate(states[1:], 1):
        t = n * h
        offset = G * h * t / 2 if order == 1 else 0.75 * G * h * h * (1.0 - 3.0**-n)
        parabola = c0 + V0 * t + 0.5 * G * t * t
        np.testing.assert_allclose(_com(w, st.v), V0 + G * t, rtol=0, atol=1e-12)
        np.testing.assert_allclose(_com(w, st.q), parabola + offset, rtol=0, atol=2e-14)
        assert np.abs(_com(w, st.q) - parabola).max() > 1e6 * 2e-14
        assert np.linalg.norm(spin(st) - L0) < 1e-12 * np.linalg.norm(L0)


def test_com_matches_the_fem_step_in_free_flight():
    """The promise "so it matches the FEM's exactly": five rigid steps and five FEM steps
    (Simulator.step, contact window off, Newton tolerance 1e-10) of the same spinning, falling
    stiff box give the same centre of mass (1e-14 m) and centre-of-mass velocity (1e-12 m/s)."""
    h = 0.01
    sim = _sim([BodySpec("b", _box(), velocity=V0, angular_velocity=W0)], h=h, newton_tol=1e-10)
    w = sim.lumped.numpy()
    rigid = _run(sim, sim.initial_state(), h, 5)
    fem = sim.initial_state()
    for n in range(1, 6):
        fem, diag = sim.step(fem)
        assert not diag.get("rigid_window") and diag["newton_iterations"] > 0
        np.testing.assert_allclose(_com(w, rigid[n].q), _com(w, fem.q), rtol=0, atol=1e-14)
        np.testing.assert_allclose(_com(w, rigid[n].v), _com(w, fem.v), rtol=0, atol=1e-12)


def test_internal_vibration_is_dropped_and_momenta_kept():
    """From a state whose velocity is a rigid motion plus a random vibration field, one rigid step
    leaves a purely rigid velocity field (v = v_c + omega x r to 1e-12 m/s), keeps the linear
    momentum (1e-12 relative) and the angular momentum about the origin (1e-11), and drops the
    vibration's kinetic energy: what is left is the initial state's rigid kinetic energy
    (1/2 M v_c^2 + 1/2 L_c . I^-1 L_c, to 1e-5: the rotation's own O(h^2) change, measured
    3e-7), well below
    the initial total."""
    h = 0.01
    sim = _sim([BodySpec("b", _box())], gravity=None, h=h)
    w = sim.lumped.numpy()
    q = sim.initial_state().q
    c = _com(w, q)
    rng = np.random.default_rng(5)
    v = V0 + np.cross(W0, q - c) + rng.normal(0.0, 0.3, q.shape)
    st = State(0.0, q.copy(), v)
    P0, L0, K0 = _invariants(w, st)
    vc0 = _com(w, v)
    Lc0 = (w[:, None] * np.cross(q - c, v - vc0)).sum(0)
    K_rigid0 = 0.5 * w.sum() * vc0 @ vc0 + 0.5 * Lc0 @ np.linalg.solve(_inertia(w, q), Lc0)
    new = rigid_step(sim, st, h).state
    P1, L1, K1 = _invariants(w, new)
    assert np.linalg.norm(P1 - P0) < 1e-12 * np.linalg.norm(P0)
    assert np.linalg.norm(L1 - L0) < 1e-11 * np.linalg.norm(L0)
    c1, vc1 = _com(w, new.q), _com(w, new.v)
    r1 = new.q - c1
    Lc = (w[:, None] * np.cross(r1, new.v - vc1)).sum(0)
    omega = np.linalg.solve(_inertia(w, new.q), Lc)
    np.testing.assert_allclose(new.v, vc1 + np.cross(omega, r1), rtol=0, atol=1e-12)
    assert K0 - K_rigid0 > 0.05 * K0  # the vibration carries a good part (11 %) of the energy
    assert abs(K1 / K_rigid0 - 1.0) < 1e-5, K1 / K_rigid0 - 1.0


def test_window_is_refused_near_a_plane_or_another_body():
    """rigid_step returns None when a body starts within the safety distance (2 cm) of a plane,
    when its step ends within it (falling at 1.5 m/s from 2.5 cm), or when another body is 1 cm
    away; and a step when everything keeps its distance (4 cm above the plane, bodies 10 cm
    apart)."""
    h, safety = 0.01, 0.02
    ground = [Plane(np.array([0.0, 0.0, 1.0]), np.zeros(3))]

    def above(z, vz=0.0):
        sim = _sim([BodySpec("b", _box(origin=(0.0, 0.0, z)), velocity=np.array([0.0, 0.0, vz]))],
                   planes=ground, h=h, contact_window_safety=safety)
        return rigid_step(sim, sim.initial_state(), h)

    assert above(0.04) is not None
    assert above(0.01) is None  # starts inside the safety distance
    assert above(0.025) is not None  # at rest: ends 2.4 cm above
    assert above(0.025, vz=-1.5) is None  # ends 0.9 cm above

    def pair(gap):
        a, b = _box(origin=(0.0, 0.0, 1.0)), _box(origin=(0.12 + gap, 0.0, 1.0))
        sim = _sim([BodySpec("a", a), BodySpec("b", b)], h=h, gravity=None, contact_window_safety=safety)
        return rigid_step(sim, sim.initial_state(), h)

    assert pair(0.10) is not None
    assert pair(0.01) is None
