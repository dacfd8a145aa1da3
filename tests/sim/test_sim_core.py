"""Simulator core: material law, free flight, contact, friction, Dirichlet, convergence order."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from rbadv.runtime.errors import SimulationError
from rbadv.sim.material import stable_neo_hookean_params
from rbadv.sim.energies import neo_hookean as nh
from rbadv.sim.model import BodySpec, Handle, MeshObstacle, Plane, SimOptions, build_model
from rbadv.sim.simulator import Material, Simulator

from simhelpers import ball, grid_box

Z = np.array([0.0, 0.0, 1.0])


def _sim(bodies, mat_kw=None, planes=(), meshes=(), handles=(), **opts):
    model = build_model(bodies, planes=planes, meshes=meshes, handles=handles, options=SimOptions(**opts))
    kw = dict(E=1e9, nu=0.3, rho=1000.0)
    kw.update(mat_kw or {})
    return Simulator(model, Material.uniform(model.num_tets, **kw))


def test_uniaxial_stretch_recovers_E_and_nu():
    """A homogeneous small stretch of a bar mesh, laterally stress-free, gives back E and nu (1 %)."""
    E, nu, eps = 2.0e9, 0.3, 1e-4
    m = grid_box(size=(0.2, 0.02, 0.02), cells=(10, 2, 2))
    rest = torch.tensor(m.vertices)
    tets = torch.tensor(m.tets)
    dmi, vol = nh.rest_shape_inverse(rest, tets)
    T = m.num_tets
    mu, lam = stable_neo_hookean_params(torch.full((T,), E), torch.full((T,), nu))
    one = torch.ones(T)

    def energy(delta):
        q = rest * torch.tensor([1 + eps, 1 + delta, 1 + delta])
        return float(nh.energy(q, tets, dmi, vol, mu, lam, one))

    # lateral contraction that makes lateral stress vanish: minimise energy over delta
    from scipy.optimize import minimize_scalar

    delta = minimize_scalar(energy, bounds=(-2 * eps, 0), method="bounded", options=dict(xatol=1e-14)).x
    q = rest * torch.tensor([1 + eps, 1 + delta, 1 + delta])
    f = nh.gradient(q, tets, dmi, vol, mu, lam, one, m.num_vertices).numpy()
    end = np.isclose(m.vertices[:, 0], 0.2)
    force = f[end, 0].sum()  # total axial force on the pulled face [N]
    area = 0.02 * 0.02 * (1 + delta) ** 2
    E_meas = force / area / eps
    nu_meas = -delta / eps
    assert abs(E_meas / E - 1) < 0.01, E_meas
    assert abs(nu_meas / nu - 1) < 0.01, nu_meas


@pytest.mark.parametrize("order", [1, 2])
def test_free_flight_parabola_error_shrinks_with_h(order):
    """With gravity the centre of mass follows the parabola; the error is tiny and shrinks with h."""
    errs = []
    v0 = np.array([1.0, 0.5, 2.0])
    for h in (0.02, 0.01):
        sim = _sim([BodySpec("b", grid_box(cells=(1, 1, 1)), velocity=v0)], mat_kw=dict(E=1e10), h=h,
                   bdf_order=order, newton_tol=1e-9)
        steps = int(round(0.2 / h))
        tr = sim.rollout(steps)
        c = tr.centre_of_mass(0)
        t = tr.times
        exact = c[0] + v0 * t[:, None] + 0.5 * np.array([0, 0, -9.8]) * t[:, None] ** 2
        errs.append(np.abs(c - exact).max())
    assert errs[0] < 2e-2
    assert errs[1] <= errs[0] + 1e-12
    if order == 1:
        assert errs[1] < 0.6 * errs[0]


def test_momentum_conserved_without_gravity():
    """Without gravity linear momentum is conserved to 1e-10 relative (a deforming, spinning body)."""
    m = ball(radius=0.05)
    sim = _sim([BodySpec("b", m, velocity=np.array([0.3, -0.2, 0.1]), angular_velocity=np.array([0, 0, 20.0]))],
               mat_kw=dict(E=1e7), gravity=None, newton_tol=1e-10)
    tr = sim.rollout(10)
    mass = tr.vertex_masses
    p = np.einsum("n,snk->sk", mass, tr.velocities)
    assert np.abs(p - p[0]).max() <= 1e-10 * np.linalg.norm(p[0])


def test_spinning_stiff_body_stays_rigid():
    """A stiff body spinning fast keeps its edge lengths (relative change < 1e-5) and spins on."""
    m = grid_box(size=(0.1, 0.05, 0.02), cells=(2, 1, 1))
    w = np.array([0.0, 0.0, 10.0])
    sim = _sim([BodySpec("b", m, angular_velocity=w)], mat_kw=dict(E=6.5e11, rho=2500.0), gravity=None, h=0.005)
    tr = sim.rollout(20)
    e = m.edges
    L0 = np.linalg.norm(m.vertices[e[:, 0]] - m.vertices[e[:, 1]], axis=1)
    L1 = np.linalg.norm(tr.positions[-1][e[:, 0]] - tr.positions[-1][e[:, 1]], axis=1)
    assert np.abs(L1 / L0 - 1).max() < 1e-5
    # it rotated about z by roughly w t (BDF damps a little)
    x0 = m.vertices[1] - m.vertices.mean(0)
    x1 = tr.positions[-1][1] - tr.positions[-1].mean(0)
    ang = np.arctan2(np.cross(x0[:2], x1[:2]), x0[:2] @ x1[:2])
    assert abs(ang - 10.0 * 0.1) < 0.05


def test_stiff_sphere_bounces_without_penetration():
    """E = 6.5e11 Pa sphere dropped on a plane: it bounces, every accepted iterate keeps
    all distances > 0, no NaN."""
    r = 0.05
    m = ball(radius=r, center=(0, 0, r + 0.01))
    sim = _sim([BodySpec("b", m, velocity=np.array([0, 0, -3.0]))], mat_kw=dict(E=6.5e11, rho=2500.0),
               planes=[Plane(Z, np.zeros(3))], h=0.005)
    seen = []

    def hook(q, V):
        seen.append(q[:, 2].min())
        assert sim.model.contact.all_distances_positive(V)

    sim.iterate_hook = hook
    tr = sim.rollout(30)
    assert np.isfinite(tr.positions).all()
    assert min(seen) > 0 and tr.positions[:, :, 2].min() > 0
    assert np.nanmin(tr.diagnostics["min_distance_m"]) > 0
    vz = (tr.centre_of_mass(0)[-1, 2] - tr.centre_of_mass(0)[-2, 2]) / 0.005
    assert vz > 0.5  # rebounded upward


def test_triangle_mesh_obstacle_contact():
    """A ball falls on a ground made of triangles and is stopped above it (no tunnelling)."""
    g = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    m = ball(radius=0.05, center=(0.1, 0.05, 0.06))
    sim = _sim([BodySpec("b", m, velocity=np.array([0, 0, -2.0]))], mat_kw=dict(E=1e10, rho=2500.0),
               meshes=[MeshObstacle(g, f, name="ground")], h=0.005)
    tr = sim.rollout(25)
    assert tr.positions[:, :, 2].min() > 0
    assert "contact:meshes" in sim.model.active_terms
    c = tr.centre_of_mass(0)
    assert c[:, 2].min() < 0.052  # it did reach the ground
    assert np.nanmin(tr.diagnostics["min_distance_m"]) > 0


def test_two_bodies_collide_and_separate():
    """Two balls meet head-on without gravity: no intersection, momentum conserved, they part."""
    a = ball(radius=0.05, center=(-0.06, 0, 0))
    b = ball(radius=0.05, center=(0.06, 0, 0))
    sim = _sim([BodySpec("a", a, velocity=np.array([2.0, 0, 0])), BodySpec("b", b, velocity=np.array([-2.0, 0, 0]))],
               mat_kw=dict(E=1e10, rho=2500.0), gravity=None, h=0.002, newton_tol=1e-8)
    assert "contact:body-body" in sim.model.active_terms

    def hook(q, V):
        assert sim.model.contact.all_distances_positive(V)

    sim.iterate_hook = hook
    tr = sim.rollout(30)
    ca, cb = tr.centre_of_mass(0), tr.centre_of_mass(1)
    assert np.nanmin(tr.diagnostics["min_distance_m"]) < sim.opts.dhat  # they touched (between samples)
    va = (ca[-1, 0] - ca[-2, 0]) / 0.002
    assert va < 0  # a bounced back
    p = np.einsum("n,snk->sk", tr.vertex_masses, tr.velocities)
    assert np.abs(p[-1] - p[0]).max() < 1e-8 * np.abs(tr.vertex_masses).sum() * 2.0


@pytest.mark.parametrize("theta_deg,mu,slides", [(20.0, 0.5, False), (30.0, 0.2, True)])
def test_friction_incline(theta_deg, mu, slides):
    """Block on an incline (gravity tilted by theta): sticks when tan(theta) < mu, else slides
    with a = g (sin theta - mu cos theta) within 5 %. BDF-1: it damps the bounces of the
    0.5 mm landing, which resolved BDF-2 steps keep (an undamped elastic block never rests)."""
    th = np.radians(theta_deg)
    g = 9.8 * np.array([np.sin(th), 0.0, -np.cos(th)])
    m = grid_box(size=(0.04, 0.04, 0.02), cells=(2, 2, 1), origin=(0, 0, 0.0015))
    h = 0.005
    sim = _sim([BodySpec("blk", m)], mat_kw=dict(E=1e9, rho=1000.0), planes=[Plane(Z, np.zeros(3))], h=h,
               gravity=tuple(g), friction=mu, eps_v=1e-4, newton_tol=1e-7, bdf_order=1)
    steps = 60
    tr = sim.rollout(steps)
    x = tr.centre_of_mass(0)[:, 0]
    t = tr.times
    k = steps // 3  # the block first falls 0.5 mm (drifting along x) onto the plane
    if not slides:
        # smoothed static friction creeps at ~eps_v while the lagged normal force settles
        # (docs/measurements/tests.md); sliding here would cover ~0.8 m/s^2 * t^2 / 2 = 1.6 cm
        assert abs(x[-1] - x[k]) < 2e-4 * (t[-1] - t[k])
    else:
        # fit x = x0 + a t^2 / 2 after the block has settled on the plane
        a = np.polyfit(t[k:], x[k:], 2)[0] * 2
        a_exact = 9.8 * (np.sin(th) - mu * np.cos(th))
        assert abs(a / a_exact - 1) < 0.05, (a, a_exact)


def test_dirichlet_vertices_follow_prescribed_rotation():
    """Pinned vertices follow a prescribed rotation about z exactly; the rest follows elastically."""
    m = grid_box(size=(0.2, 0.02, 0.02), cells=(4, 1, 1))
    ids = np.flatnonzero(m.vertices[:, 0] < 1e-9)
    omega = 3.0

    def motion(t, X):
        c, s = np.cos(omega * t), np.sin(omega * t)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        return X @ R.T

    sim = _sim([BodySpec("bar", m)], mat_kw=dict(E=1e9), gravity=None, handles=[Handle("bar", ids, motion)], h=0.01)
    assert "dirichlet" in sim.model.active_terms
    tr = sim.rollout(10)
    for k in range(tr.num_samples):
        assert np.abs(tr.positions[k, ids] - motion(tr.times[k], m.vertices[ids])).max() < 1e-14
    tip = tr.positions[-1, np.argmax(m.vertices[:, 0])]
    assert np.arctan2(tip[1], tip[0]) > 0.5 * omega * 0.1  # the free end was dragged round


_REF = {}


def _convergence_reference(run):
    if "ref" not in _REF:
        _REF["ref"] = run(512, 2)
    return _REF["ref"]


@pytest.mark.parametrize("order,expected", [(1, 2.0), (2, 4.0)])
def test_convergence_order(order, expected):
    """Halving h divides the error by about 2 (BDF-1) or 4 (BDF-2) on a smooth elastic oscillation."""
    m = grid_box(size=(0.1, 0.1, 0.1), cells=(1, 1, 1))
    v = np.zeros_like(m.vertices)
    v[:, 0] = 5.0 * (m.vertices[:, 0] - 0.05)  # stretch mode
    T_end = 0.05

    def run(n, ord_):
        model = build_model([BodySpec("b", m)], options=SimOptions(h=T_end / n, bdf_order=ord_, gravity=None,
                                                                     newton_tol=1e-11))
        model.initial_velocity[:] = v
        sim = Simulator(model, Material.uniform(model.num_tets, 2e3, 0.3, 1000.0))  # period ~ 0.1 s
        return sim.rollout(n).positions[-1]

    ref = _convergence_reference(run)
    e1 = np.abs(run(32, order) - ref).max()
    e2 = np.abs(run(64, order) - ref).max()
    assert 0.75 * expected < e1 / e2 < 1.3 * expected, e1 / e2


class TestBadInput:
    """Each bad input gets a ValueError naming the field and the allowed range."""

    def _model(self, **kw):
        return build_model([BodySpec("b", grid_box(cells=(1, 1, 1), origin=(0, 0, 0.1)))], **kw)

    @pytest.mark.parametrize("field,value,words", [
        ("E", 0.0, "E"), ("E", -1.0, "E"), ("nu", 0.5, "nu"), ("nu", -1.0, "nu"), ("rho", 0.0, "rho"),
        ("alpha", 0.0, "alpha"), ("alpha", 1.5, "alpha"), ("E", float("nan"), "NaN")])
    def test_material(self, field, value, words):
        model = self._model()
        mat = Material.uniform(model.num_tets, 1e9, 0.3, 1000.0)
        getattr(mat, field)[0] = value
        with pytest.raises(ValueError, match=words):
            Simulator(model, mat)

    def test_inverted_tet(self):
        m = grid_box(cells=(1, 1, 1))
        m.tets[0, [2, 3]] = m.tets[0, [3, 2]]
        with pytest.raises(ValueError, match="inverted"):
            build_model([BodySpec("b", m)])

    def test_start_closer_than_dhat(self):
        m = grid_box(cells=(1, 1, 1), origin=(0, 0, 0.0005))
        with pytest.raises(ValueError, match="dhat"):
            build_model([BodySpec("b", m)], planes=[Plane(Z, np.zeros(3))])

    def test_bodies_intersecting(self):
        a = grid_box(cells=(1, 1, 1))
        b = grid_box(cells=(1, 1, 1), origin=(0.05, 0.05, 0.05))
        with pytest.raises(ValueError, match="intersect|apart"):
            build_model([BodySpec("a", a), BodySpec("b", b)])

    def test_nan_vertex(self):
        m = grid_box(cells=(1, 1, 1))
        m.vertices[0, 0] = np.nan
        with pytest.raises(ValueError, match="NaN"):
            build_model([BodySpec("b", m)])

    def test_nan_velocity(self):
        with pytest.raises(ValueError, match="velocity"):
            build_model([BodySpec("b", grid_box(cells=(1, 1, 1)), velocity=np.array([np.nan, 0, 0]))])

    @pytest.mark.parametrize("key,value", [("h", 0.0), ("bdf_order", 3), ("dhat", -1.0), ("kappa", -5.0),
                                           ("friction", -0.1), ("newton_tol", 0.0), ("linear_solver", "magic")])
    def test_options(self, key, value):
        with pytest.raises(ValueError, match=key):
            self._model(options=SimOptions(**{key: value}))


def test_newton_failure_raises_with_trajectory():
    """A Newton budget too small raises SimulationError carrying the steps done so far."""
    m = ball(radius=0.05, center=(0, 0, 0.06))
    sim = _sim([BodySpec("b", m, velocity=np.array([0, 0, -3.0]))], planes=[Plane(Z, np.zeros(3))], h=0.005,
               max_newton_iterations=1)
    with pytest.raises(SimulationError) as ei:
        sim.rollout(40)
    assert ei.value.trajectory is not None and ei.value.trajectory.num_samples >= 1
    assert "newton_iterations" in ei.value.diagnostics


@pytest.mark.parametrize("backend", ["cholespy", "scipy", "cholmod"])
def test_linear_backends_agree(backend):
    """Every installed sparse solver backend gives the same step."""
    from rbadv.sim.linear import available_backends

    if backend not in available_backends():
        pytest.skip(f"{backend} not installed")
    m = ball(radius=0.05, center=(0, 0, 0.052))
    out = []
    for be in ("scipy", backend):
        sim = _sim([BodySpec("b", m, velocity=np.array([0, 0, -1.0]))], planes=[Plane(Z, np.zeros(3))], h=0.005,
                   linear_solver=be, newton_tol=1e-10)
        out.append(sim.rollout(3).positions[-1])
    assert np.abs(out[0] - out[1]).max() < 1e-10


def test_factor_reuse_gives_the_factorised_answer_with_fewer_factorisations():
    """SimOptions.factor_reuse_cg: a bounce with the last factorisation as a CG preconditioner
    ends where factorising every Newton iteration ends (to 1e-9 m; CG stops at 1e-10), with the
    same Newton iterations, and factorises less than half as often."""
    m = ball(radius=0.05, center=(0, 0, 0.06))
    out = {}
    for k in (0, 10):
        sim = _sim([BodySpec("b", m, velocity=np.array([0.3, 0, -2.0]))], planes=[Plane(Z, np.zeros(3))], h=0.005,
                   factor_reuse_cg=k)
        out[k] = sim.rollout(12)
    d0, d1 = out[0].diagnostics, out[10].diagnostics
    assert np.abs(out[0].positions - out[10].positions).max() < 1e-9
    assert d0["newton_iterations"].sum() == d1["newton_iterations"].sum()
    assert d0["factorizations"].sum() >= d0["newton_iterations"].sum()
    assert 0 < d1["factorizations"].sum() < 0.5 * d0["factorizations"].sum()
    assert d1["cg_iterations"].sum() > 0 and d0["cg_iterations"].sum() == 0
    assert out[0].diagnostics["min_distance_m"].min() < 1e-3  # it touched the plane


def test_step_end_factorization_changes_no_trajectory():
    """SimOptions.step_end_factorization: factorising each step's converged matrix (the next
    step's preconditioner) or keeping the last factorisation ends the bounce at the same positions
    (to 1e-9 m; CG stops at 1e-10) with the same Newton iterations; the default (off) factorises
    fewer times. A non-boolean value is refused, naming the field."""
    m = ball(radius=0.05, center=(0, 0, 0.06))
    out = {}
    for flag in (True, False):
        sim = _sim([BodySpec("b", m, velocity=np.array([0.3, 0, -2.0]))], planes=[Plane(Z, np.zeros(3))], h=0.005,
                   step_end_factorization=flag)
        out[flag] = sim.rollout(12)
    d1, d0 = out[True].diagnostics, out[False].diagnostics
    assert np.abs(out[True].positions - out[False].positions).max() < 1e-9
    assert d0["newton_iterations"].sum() == d1["newton_iterations"].sum()
    assert 0 < d0["factorizations"].sum() < d1["factorizations"].sum()
    assert d1["factorizations"].sum() >= len(d1["factorizations"])  # at least one per step
    with pytest.raises(ValueError, match="step_end_factorization"):
        SimOptions(step_end_factorization="yes").validate()


def test_collision_queries_at_a_step_start_are_remembered():
    """CollisionQueries.at: the pairs within dhat at q are computed once per position (a
    repeat returns the same objects), a moved q gets its own (as many pairs as a fresh broad
    phase finds), and a step's solution is remembered as the next step's start."""
    m = ball(radius=0.05, center=(0, 0, 0.052))
    sim = _sim([BodySpec("b", m, velocity=np.array([0, 0, -0.5]))], planes=[Plane(Z, np.zeros(3))], h=0.005)
    c = sim.model.contact
    st = sim.initial_state()
    for _ in range(20):  # into contact
        st, _ = sim.step(st)
        V, col = sim.collisions.at(st.q, st.obstacle)
        if len(col):
            break
    assert len(col) > 0
    V2, col2 = sim.collisions.at(st.q.copy(), st.obstacle)
    assert col2 is col and V2 is V
    q1 = st.q + np.array([0.0, 0.0, 0.02])  # lifted out of dhat
    _, col1 = sim.collisions.at(q1, st.obstacle)
    Vf = c.collision_vertices(q1, st.obstacle)
    assert len(col1) == len(c.collisions(c.candidates(Vf), Vf)) == 0
    new, _ = sim.step(st)
    assert any(np.array_equal(qk, new.q) for qk, *_ in sim.collisions._memo)


def test_lagged_solve_converges_or_declines():
    """rbadv.sim.forward.newton.lagged_solve: CG on A preconditioned by a nearby matrix's factor reaches
    the relative residual asked for; with too few iterations, or A indefinite, it returns None."""
    import scipy.sparse as sp

    from rbadv.sim.linear import make_solver
    from rbadv.sim.forward.newton import lagged_solve

    rng = np.random.default_rng(0)
    B = sp.random(300, 300, density=0.03, random_state=rng, format="csc")
    A0 = (B @ B.T + sp.identity(300)).tocsc()
    s = make_solver("auto")
    s.factorize(A0, 0)
    A = (A0 + 0.05 * sp.diags(rng.random(300))).tocsc()
    b = rng.standard_normal(300)
    x, k = lagged_solve(A, b, s.solve, 50)
    assert 1 < k <= 50 and np.linalg.norm(A @ x - b) < 1e-8 * np.linalg.norm(b)
    assert lagged_solve(A, b, s.solve, 1) == (None, 1)
    x, k = lagged_solve((A - 10.0 * sp.identity(300)).tocsc(), b, s.solve, 50)
    assert x is None and k < 50


def test_line_search_checks_the_slope_within_round_off():
    """Along e(a) = c a (a - 1/2) (the full Newton step overshoots the line minimum 4x) a
    round-off slack larger than the decrease lets a = 1/2 pass with no decrease at all; its
    slope (+|e'(0)|) shows the overshoot, so the line search goes on to a = 1/4 (the line
    minimum). Without a slope the slack trial is taken as before; no passing trial: None;
    NaN energies are skipped."""
    from rbadv.sim.forward.newton import backtracking_line_search

    c = 2.7e-9
    slope = -0.5 * c  # e'(0)
    e = lambda a: (c * a * (a - 0.5), a)  # noqa: E731
    de = lambda a, _: c * (2 * a - 0.5)  # noqa: E731
    assert backtracking_line_search(e, 0.0, slope, 4e-10) == (0.5, 0.5)
    assert backtracking_line_search(e, 0.0, slope, 4e-10, slope_at=de) == (0.25, 0.25)
    # flat to round-off: a slack trial whose slope is still negative is taken at once
    noisy = lambda a: (1e-16 - 1e-18 * a, a)  # noqa: E731
    assert backtracking_line_search(noisy, 0.0, -1e-17, 4e-10, slope_at=lambda a, _: -1e-17) == (1.0, 1.0)
    assert backtracking_line_search(lambda a: (1e-3 * a, a), 0.0, -1.0, 0.0) is None
    assert backtracking_line_search(lambda a: (np.nan if a > 0.3 else -a, a), 0.0, -1.0, 0.0) == (0.25, 0.25)


def test_gradient_matches_the_newton_gradient():
    """The line search's slope uses IncrementalPotential.gradient: the same gradient as _grad_hess
    (inertia, strain, gravity, barrier, lagged friction) at a sliding contact state."""
    m = ball(radius=0.05, center=(0, 0, 0.0515))
    sim = _sim([BodySpec("b", m, velocity=np.array([1.0, 0.0, -0.5]))], planes=[Plane(Z, np.zeros(3))], h=0.005,
               friction=0.5)
    seen = []
    orig = sim.potential.grad_hess

    def spy(q, ctx, col, V, timer):
        if ctx["fric"] is not None and col is not None and not col.empty() and not seen:
            seen.append(dict(q=q.copy(), ctx=ctx, col=col, V=V))
        return orig(q, ctx, col, V, timer)

    sim.potential.grad_hess = spy
    sim.rollout(8)
    assert seen, "no sliding contact state"
    ctx_seen = seen[0]
    g_newton, _ = orig(ctx_seen["q"], ctx_seen["ctx"], ctx_seen["col"], ctx_seen["V"], {k: 0.0 for k in
                                                                                       ("assembly", "contact")})
    g = sim.potential.gradient(ctx_seen["q"], ctx_seen["ctx"], ctx_seen["col"], ctx_seen["V"])
    np.testing.assert_array_equal(g, g_newton)


def test_kappa_update_gets_squared_distances():
    """ipctk.update_barrier_stiffness compares its distances with (1e-9 bbox)^2: the
    simulator must hand it squared distances (below dhat^2 for active pairs), and the
    doubling must then trigger once a pair comes closer than 1e-9 bbox."""
    import types

    import ipctk

    m = ball(radius=0.05, center=(0, 0, 0.052))
    sim = _sim([BodySpec("b", m, velocity=np.array([0, 0, -2.0]))], planes=[Plane(Z, np.zeros(3))], h=0.005)
    c = sim.model.contact
    seen = []

    def update(prev, d, kmax, k, diag, *a):
        seen.append((prev, d))
        return ipctk.update_barrier_stiffness(prev, d, kmax, k, diag, *a)

    c.ipctk = types.SimpleNamespace(**{n: getattr(ipctk, n) for n in dir(ipctk) if not n.startswith("__")})
    c.ipctk.update_barrier_stiffness = update
    sim.rollout(6)
    assert seen
    assert all(0 < d <= sim.opts.dhat**2 and 0 < p <= sim.opts.dhat**2 for p, d in seen), seen[:3]
    eps2 = (1e-9 * 1.0) ** 2
    assert ipctk.update_barrier_stiffness(0.9 * eps2, 0.5 * eps2, 10.0, 1.0, 1.0) == 2.0
    assert ipctk.update_barrier_stiffness(2 * eps2, eps2, 10.0, 1.0, 1.0) == 1.0


def test_contact_window_steps_conserve_a_spin():
    """Consecutive contact-window steps of a spinning body keep its angular momentum and
    rotational kinetic energy (a BDF-2 re-extrapolation of the rigid velocity grew |L| by
    0.7 % a step and blew a bunny up to 1e16 m/s)."""
    from rbadv.sim.drop import drop_simulator

    sim = drop_simulator(target_tets=300, height=3.0, speed=0.0, options=SimOptions(h=0.01, contact_window=True))
    st = sim.initial_state()
    m = sim.lumped.numpy()
    c = m @ st.q / m.sum()
    st.v = st.v + np.cross([3.0, -2.0, 5.0], st.q - c)

    def spin(s):
        cc = m @ s.q / m.sum()
        u = s.v - m @ s.v / m.sum()
        return (m[:, None] * np.cross(s.q - cc, u)).sum(0), 0.5 * (m * (u * u).sum(1)).sum()

    L0, k0 = spin(st)
    for _ in range(30):
        st, d = sim.step(st)
        assert d.get("rigid_window")
    L1, k1 = spin(st)
    assert np.linalg.norm(L1 - L0) < 1e-9 * np.linalg.norm(L0) and abs(k1 - k0) < 1e-9 * k0
