"""Differentiating the step controller (``step_control="differentiate"``): one step's derivative in
its size and its predecessor's against finite differences, and a rollout's gradient against the
adaptive forward's own secant (the function the optimiser sees), where holding the schedule is
measurably off."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from simhelpers import ball, grid_box

from rbadv.runtime.errors import SimulationError
from rbadv.sim.adjoint.rollout import _apply, _Runner, differentiable_rollout
from rbadv.sim.adjoint.step_control import _carrying
from rbadv.sim.model import BodySpec, Handle, Plane, SimOptions, build_model
from rbadv.sim.simulator import Material, Simulator

Z = np.array([0.0, 0.0, 1.0])


def _sliding_box():
    """A damped box sliding on a plane inside the barrier's reach, with friction and contact
    damping, after two steps (so the next is a BDF-2 step with contact at its start)."""
    m = grid_box(cells=(2, 1, 1)).transformed(translation=[0.0, 0.0, 1.2e-3])
    model = build_model([BodySpec("b", m, velocity=np.array([1.0, 0.3, -0.4]))], planes=[Plane(Z, np.zeros(3))],
                        options=SimOptions(h=1e-3, kappa=2.25e7, friction=0.5, contact_damping=1e-4, newton_tol=1e-12,
                                           adaptive=False))
    mat = Material.uniform(m.num_tets, 1e7, 0.35, 1000.0, 1.0, viscosity=50.0)
    sim = Simulator(model, mat)
    st = sim.initial_state()
    for _ in range(2):
        st = sim.solve_step(st, 1e-3).state
    return model, mat, sim, st


def test_one_steps_size_derivatives_match_finite_differences():
    model, mat, sim, st = _sliding_box()
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal(st.q.shape), rng.standard_normal(st.q.shape)
    h0 = 8e-4

    def loss(s):
        return float((a * s.q).sum() + 1e-3 * (b * s.v).sum())

    r = sim.solve_step(st, h0, record=True)
    assert r.tape.fric is not None and not r.tape.col.empty() and r.tape.bdf.order == 2
    h_t = torch.tensor(h0, dtype=torch.float64, requires_grad=True)
    hp_t = torch.tensor(st.h_prev, dtype=torch.float64, requires_grad=True)
    t = lambda x: torch.from_numpy(x.copy())  # noqa: E731
    matt = (mat.E, mat.nu, mat.rho, mat.alpha, mat.viscosity)
    q1, v1 = _apply(_Runner(sim, False, "differentiate"), r.tape, t(st.q), t(st.v), t(st.q_prev), t(st.v_prev),
                    matt, (h_t, hp_t))
    ((torch.from_numpy(a) * q1).sum() + 1e-3 * (torch.from_numpy(b) * v1).sum()).backward()

    d = 1e-4 * h0
    fd_h = (loss(sim.solve_step(st, h0 + d).state) - loss(sim.solve_step(st, h0 - d).state)) / (2 * d)
    sp, sm = st.copy(), st.copy()
    sp.h_prev, sm.h_prev = st.h_prev + 1e-4 * st.h_prev, st.h_prev - 1e-4 * st.h_prev
    fd_hp = (loss(sim.solve_step(sp, h0).state) - loss(sim.solve_step(sm, h0).state)) / (2e-4 * st.h_prev)
    assert abs(fd_h) > 0.1 and abs(fd_hp) > 1e-2  # both matter at this state
    assert float(h_t.grad) == pytest.approx(fd_h, rel=1e-5)
    assert float(hp_t.grad) == pytest.approx(fd_hp, rel=1e-4)


def _drop():
    mesh = ball(radius=0.1, subdivisions=1).transformed(translation=[0.0, 0.0, 0.1 + 0.02])
    model = build_model([BodySpec("ball", mesh, velocity=np.array([0.0, 0.0, -5.0]))], planes=[Plane(Z, np.zeros(3))],
                        options=SimOptions(h=0.01, newton_tol=1e-9))
    rng = np.random.default_rng(1)
    T = mesh.num_tets
    base = Material.uniform(T, 6.5e10, 0.3, 2500.0, 1.0)
    d = [torch.tensor(rng.standard_normal(T)) * getattr(base, k) for k in ("E", "nu", "rho")]
    w = torch.tensor(rng.standard_normal((model.num_vertices, 3)))
    return model, base, d, w


@pytest.fixture(scope="module")
def drop_slopes():
    model, base, d, w = _drop()
    steps = 6

    def loss(qs, vs):
        return (w * qs[-1]).sum() + 0.01 * (w * vs[-1]).sum()

    out = {}
    for mode in ("frozen", "differentiate"):
        leaves = [getattr(base, k).clone().requires_grad_(True) for k in ("E", "nu", "rho")]
        rec = {}
        qs, vs = differentiable_rollout(model, Material(*leaves, base.alpha), steps, record=rec, step_control=mode)
        loss(qs, vs).backward()
        out[mode] = float(sum((x.grad * di).sum() for x, di in zip(leaves, d)))
        out["f0"] = float(loss(qs, vs).detach())
        out["steps"] = sum(len(s) for s in rec["schedule"])

    def at(eps):
        m = Material(*(getattr(base, k) + eps * di for k, di in zip(("E", "nu", "rho"), d)), base.alpha)
        tr = Simulator(model, m).rollout(steps)
        return float(loss(torch.from_numpy(tr.positions), torch.from_numpy(tr.velocities)))

    out["secant"] = (at(1e-4) - out["f0"]) / 1e-4
    return out


def test_the_controllers_gradient_is_the_adaptive_objectives(drop_slopes):
    """With the controller differentiated the adjoint is the adaptive forward's slope; held
    fixed, it is the replayed schedule's, measurably another."""
    s = drop_slopes
    assert s["steps"] > 6  # the impact was resolved with internal steps
    err_diff = abs(s["differentiate"] - s["secant"]) / abs(s["secant"])
    err_frozen = abs(s["frozen"] - s["secant"]) / abs(s["secant"])
    assert err_diff < 0.01  # measured 0.002 (frozen: 0.10)
    assert err_frozen > 5 * err_diff


def test_differentiate_is_refused_where_the_step_end_moves_a_prescribed_motion():
    m = grid_box()
    model = build_model([BodySpec("b", m)], handles=[Handle("b", np.array([0]), lambda t, X: X)],
                        planes=[Plane(Z, np.array([0.0, 0.0, -1.0]))], options=SimOptions(h=0.01))
    mat = Material.uniform(m.num_tets, 1e6, 0.3, 1000.0, 1.0)
    with pytest.raises(ValueError, match="dirichlet"):
        differentiable_rollout(model, mat, 1, step_control="differentiate")
    with pytest.raises(ValueError, match="step_control"):
        differentiable_rollout(model, mat, 1, step_control="adaptive")


def test_a_wrong_trace_is_caught():
    """A traced value that is not the forward's raises instead of giving a wrong gradient."""
    _carrying(torch.tensor(1.0 + 1e-9, dtype=torch.float64), 1.0, "x")
    with pytest.raises(SimulationError, match="traced"):
        _carrying(torch.tensor(1.01, dtype=torch.float64), 1.0, "x")
