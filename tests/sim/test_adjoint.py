"""Adjoint gradients (rbadv.sim.adjoint.rollout) against central finite differences of the forward.

Small meshes (80-200 tets), a few steps, tight Newton tolerances (the finite differences
must resolve parameter effects far below the default convergence threshold). The loss is a
fixed random linear function of the final positions and velocities. Fields are perturbed
along random relative directions (dE = E * n, ...) with relative steps 1e-3 (E: its effect
on a stiff body is tiny, so the noise of a smaller step would dominate), 3e-4 (nu: larger
steps cost truncation error) or 1e-4. The contact scenes step adaptively; the finite
differences replay the base run's internal step sizes (``schedule``), so both sides see the
same discretisation. Barrier stiffnesses are physical [J/m^4].
"""
from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
import trimesh

from rbadv.mesh.tetmesh import TetMesh, orient_tets

from rbadv.mesh.tetgen import tetrahedralize
from rbadv.sim.adjoint.rollout import (
    AdjointSimulator,
    _StepBackward,
    differentiable_rollout,
    differentiable_step,
    smooth_residual,
)
from rbadv.sim.model import BodySpec, Handle, MeshObstacle, Plane, SimOptions, build_model
from rbadv.sim.simulator import Material, Simulator

Z = np.array([0.0, 0.0, 1.0])
FIELDS = ("E", "nu", "rho", "alpha", "v0")
EPS = {"E": 1e-3, "nu": 3e-4, "rho": 1e-4, "alpha": 1e-4, "v0": 1e-4, "q0": 1e-4}
TOL = 1e-4
BARRIER_JHAT = 0.995
"""the barrier scene's inversion-barrier threshold (active below this det F)"""
KAPPA = 2.25e7
"""[J/m^4] the fixed barrier stiffness of the contact scenes (1e3 in incremental-potential units at h = 0.01 s)"""


_KUHN = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]])


def grid_box(size, cells, origin=(0.0, 0.0, 0.0)) -> TetMesh:
    """Structured tet mesh of the box [origin, origin + size] [m], 6 tets per cell."""
    xs = [np.linspace(0, s, n + 1) + o for s, n, o in zip(size, cells, origin)]
    V = np.stack([a.ravel() for a in np.meshgrid(*xs, indexing="ij")], 1)
    idx = np.arange(len(V)).reshape(*(n + 1 for n in cells))
    tets = []
    for i, j, k in np.ndindex(*cells):
        c = np.array([idx[i + a, j + b, k + d] for a in (0, 1) for b in (0, 1) for d in (0, 1)])
        tets.append(c[[0, 4, 2, 6, 1, 5, 3, 7]][_KUHN])
    return TetMesh(V, orient_tets(V, np.concatenate(tets)))


def ball(radius, subdivisions=1, center=(0.0, 0.0, 0.0)) -> TetMesh:
    """TetGen ball (80 tets at subdivisions=1) of ``radius`` [m] centred at ``center``."""
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return tetrahedralize(s.vertices, s.faces).transformed(translation=np.asarray(center, float))


def _fields(T, E=1e8, nu=0.3, rho=1000.0, alpha=0.9):
    f = lambda x: torch.full((T,), float(x), dtype=torch.float64)  # noqa: E731
    return [f(E), f(nu), f(rho), f(alpha)]


def _scene(name):
    """(model, [E, nu, rho, alpha], steps, scale of the random initial velocity field [m/s])."""
    tight = dict(h=0.01, newton_tol=3e-11 if name == "extreme" else 1e-12)  # [m/s]; 1e-12 is below the
    # round-off floor of the E = 6.5e11 body (~3e-12 m/s)
    if name == "free":
        m = ball(0.05, subdivisions=1)
        model = build_model([BodySpec("b", m, velocity=np.array([0.3, 0, 1.0]))], options=SimOptions(**tight))
        return model, _fields(m.num_tets, E=1e7), 6, 0.3
    if name in ("plane", "plane_adaptive", "extreme"):
        m = ball(0.05, subdivisions=1, center=(0, 0, 0.052))
        kappa = "adaptive" if name == "plane_adaptive" else KAPPA
        model = build_model([BodySpec("b", m, velocity=np.array([0.3, 0, -1.0]))], planes=[Plane(Z, np.zeros(3))],
                            options=SimOptions(kappa=kappa, **tight))
        if name != "extreme":
            return model, _fields(m.num_tets), 6, 0.1
        E, nu, rho, al = _fields(m.num_tets, E=2.5e9)
        c = torch.tensor(m.vertices[m.tets].mean(1))
        E[c[:, 0] > 0] = 6.5e11
        nu[c[:, 1] > 0] = 0.4
        al[c[:, 2] - 0.052 > 0.01] = 1e-3
        return model, [E, nu, rho, al], 6, 0.1
    if name == "impact":  # contact begins inside output step 1: resolved in adaptive internal steps
        m = ball(0.05, subdivisions=1, center=(0, 0, 0.053))
        model = build_model([BodySpec("b", m, velocity=np.array([0.3, 0, -1.0]))], planes=[Plane(Z, np.zeros(3))],
                            options=SimOptions(kappa=KAPPA, **tight))
        return model, _fields(m.num_tets), 4, 0.1
    if name in ("barrier", "barrier_stiff"):  # the plane scene, softer, its impact compressing tets below det F =
        # 0.995: the inversion barrier is on (a scene that squashes deeper is too rough for central differences);
        # barrier_stiff: with one barrier modulus of 1e8 Pa instead of each tet's alpha^3 mu (~3e6 Pa)
        m = ball(0.05, subdivisions=1, center=(0, 0, 0.052))
        k = 1e8 if name == "barrier_stiff" else 0.0
        model = build_model([BodySpec("b", m, velocity=np.array([0.3, 0, -1.0]))], planes=[Plane(Z, np.zeros(3))],
                            options=SimOptions(kappa=KAPPA, inversion_barrier=BARRIER_JHAT,
                                               inversion_barrier_stiffness=k, **tight))
        return model, _fields(m.num_tets, E=1e7), 6, 0.1
    if name == "mesh":  # a pyramid of triangles: vertex-triangle and edge-edge pairs
        g = np.array([[-0.2, -0.2, 0], [0.2, -0.2, 0], [0.2, 0.2, 0], [-0.2, 0.2, 0], [0.01, 0.005, 0.02]])
        f = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
        m = ball(0.05, subdivisions=1, center=(0, 0, 0.0715))
        model = build_model([BodySpec("b", m, velocity=np.array([0.0, 0, -0.3]))], meshes=[MeshObstacle(g, f)],
                            options=SimOptions(kappa=KAPPA, **tight))
        return model, _fields(m.num_tets), 6, 0.1
    if name == "friction":
        m = grid_box(size=(0.06, 0.06, 0.02), cells=(3, 3, 1), origin=(0, 0, 0.0012))
        model = build_model([BodySpec("b", m, velocity=np.array([0.5, 0.1, -0.1]))], planes=[Plane(Z, np.zeros(3))],
                            options=SimOptions(kappa=KAPPA, friction=0.5, **tight))
        return model, _fields(m.num_tets, E=1e7), 6, 0.1
    if name == "handle":
        m = grid_box(size=(0.2, 0.02, 0.02), cells=(6, 1, 1))
        ids = np.flatnonzero(m.vertices[:, 0] < 1e-9)

        def motion(t, X, om=3.0):
            c, s = np.cos(om * t), np.sin(om * t)
            return X @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T

        model = build_model([BodySpec("b", m)], handles=[Handle("b", ids, motion)], options=SimOptions(**tight))
        return model, _fields(m.num_tets, E=1e7), 6, 0.1
    if name == "two":
        a = ball(0.05, subdivisions=1, center=(-0.0508, 0.01, 0))
        b = ball(0.05, subdivisions=1, center=(0.0508, -0.01, 0))
        model = build_model([BodySpec("a", a, velocity=np.array([0.3, 0, 0])),
                             BodySpec("b", b, velocity=np.array([-0.3, 0, 0]))],
                            options=SimOptions(kappa=KAPPA, gravity=None, **tight))
        return model, _fields(model.num_tets), 5, 0.1
    raise KeyError(name)


class _Check:
    """A scene, a random loss and its adjoint gradient, with FD along random directions."""

    def __init__(self, name, friction_lag="differentiate", seed=0, checkpoint=False, factor_reuse_cg=None,
                 step_end_factorization=None):
        self.model, self.m0, self.steps, vscale = _scene(name)
        if factor_reuse_cg is not None:
            self.model.options.factor_reuse_cg = factor_reuse_cg
        if step_end_factorization is not None:
            self.model.options.step_end_factorization = step_end_factorization
        self.lag, self.checkpoint = friction_lag, checkpoint
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        N = self.model.num_vertices
        self.q0 = torch.from_numpy(self.model.rest.copy())
        self.v0 = torch.tensor(self.model.initial_velocity + vscale * self.rng.standard_normal((N, 3)))
        self.Wq = torch.tensor(self.rng.standard_normal((N, 3)))
        self.Wv = torch.tensor(self.rng.standard_normal((N, 3)))
        self.base = [x.clone() for x in self.m0] + [self.v0, self.q0]
        leaves = [x.clone().requires_grad_(True) for x in self.base]
        self.record = {}
        self.schedule = None
        L = self.loss(*leaves, record=self.record)
        L.backward()
        self.grads = [x.grad for x in leaves]
        self.schedule = self.record["schedule"]

    def loss(self, E, nu, rho, alpha, v0, q0, record=None):
        qs, vs = differentiable_rollout(self.model, Material(E, nu, rho, alpha), self.steps, q0=q0, v0=v0,
                                        friction_lag=self.lag, checkpoint=self.checkpoint, record=record,
                                        schedule=self.schedule)
        return 20.0 * (self.Wq * qs[-1]).sum() + 0.1 * (self.Wv * vs[-1]).sum()

    def direction(self, field):
        i = ("E", "nu", "rho", "alpha", "v0", "q0").index(field)
        n = torch.tensor(np.random.default_rng([self.seed, 1 + i]).standard_normal(self.base[i].shape))
        if field in ("v0", "q0"):
            return i, n * (1.0 if field == "v0" else 1e-3)  # [m/s], [m]
        return i, n * self.base[i] * (0.5 if field == "alpha" else 1.0)

    def compare(self, fields, eps=None):
        """(adjoint, FD) directional derivatives along one random direction of all ``fields``."""
        dirs = [self.direction(f) for f in fields]
        eps = eps or min(EPS[f] for f in fields)
        adj = sum(float((self.grads[i] * d).sum()) for i, d in dirs)

        def at(s):
            args = list(self.base)
            for i, d in dirs:
                args[i] = args[i] + s * d
            with torch.no_grad():
                return float(self.loss(*args))

        fd = (at(eps) - at(-eps)) / (2 * eps)
        return adj, fd


def _rel(adj, fd):
    return abs(adj - fd) / abs(fd)


_CACHE = {}


def _check(name, **kw):
    key = (name, tuple(sorted(kw.items())))
    if key not in _CACHE:
        _CACHE[key] = _Check(name, **kw)
    return _CACHE[key]


@pytest.mark.parametrize("scene", ["free", "plane", "extreme", "mesh", "friction", "handle", "impact", "barrier"])
@pytest.mark.parametrize("field", FIELDS)
def test_adjoint_matches_finite_differences(scene, field):
    """Each field's (and the initial velocity's) gradient along a random direction agrees
    with a central FD of the whole rollout to 1e-4 relative: free flight, plane contact,
    E = 6.5e11 / nu = 0.4 / alpha = 1e-3 regions on a plane, a triangle-mesh obstacle,
    friction (mu = 0.5, sliding), a Dirichlet handle, an impact step redone in sub-steps, the
    inversion barrier active in an impact."""
    c = _check(scene)
    eps, tol = EPS[field], TOL
    if scene == "extreme":
        # its light, soft regions bounce on the barrier in microsecond internal steps: v0 needs a
        # small FD step, and the forward's convergence is round-off-limited there (positions of
        # 0.1 m resolve 1e-15 m), hence the looser tol (docs/measurements/tests.md)
        eps = 1e-6 if field == "v0" else eps
        tol = 3e-4
    adj, fd = c.compare([field], eps=eps)
    assert np.isfinite(adj) and abs(fd) > 0
    assert _rel(adj, fd) < tol, (scene, field, adj, fd)


@pytest.mark.parametrize("field", ["E", "alpha", "v0"])
def test_adjoint_with_a_fixed_barrier_modulus(field):
    """The inversion barrier at one modulus for every tet (its energy then carries no alpha^3):
    the adjoint gradient agrees with central differences, as with each tet's own modulus."""
    c = _check("barrier_stiff")
    adj, fd = c.compare([field], eps=EPS[field])
    assert np.isfinite(adj) and abs(fd) > 0
    assert _rel(adj, fd) < TOL, (field, adj, fd)
    assert abs(adj - _check("barrier").compare([field], eps=EPS[field])[0]) > 1e-6 * abs(adj)  # the modulus matters


def test_scenes_exercise_what_they_claim():
    """The contact scenes have active pairs, the handle has pinned DOFs, and the forward's
    projected Hessian is not exact somewhere (so the exact-Hessian CG is really tested)."""
    for name in ("plane", "mesh", "friction"):
        st = _check(name).record["backward"]
        assert max(s["contact_pairs"] for s in st) > 0, name
        assert max(s["projected_rel_residual"] for s in st) > 1e-5, name  # exact: ~1e-12
    assert "contact:meshes" in _check("mesh").model.active_terms
    assert "friction" in _check("friction").model.active_terms
    assert (_check("handle").model.free_index < 0).any()
    c = _check("extreme")
    assert c.m0[0].max() == 6.5e11 and c.m0[1].max() == 0.4 and c.m0[3].min() == 1e-3
    # the impact scene's contact was resolved in adaptive internal steps, every one of them taped
    rec = _check("impact").record
    hs = [h for interval in rec["schedule"] for h in interval]
    assert len(rec["schedule"]) == 4 and len(hs) > 4 * 2 and min(hs) < 0.1 * _check("impact").model.options.h
    assert len(rec["forward"]) == len(rec["backward"]) == len(hs)
    assert max(s["contact_pairs"] for s in rec["backward"]) > 0
    # the barrier scene's impact compresses tets below the barrier's threshold, and the barrier moves the result
    model, m0, steps, _ = _scene("barrier")
    on = Simulator(model, Material(*m0)).rollout(steps)
    assert on.diagnostics["min_det_F"].min() < BARRIER_JHAT
    model.options.inversion_barrier = 0.0
    off = Simulator(model, Material(*m0)).rollout(steps)
    assert np.abs(on.positions[-1] - off.positions[-1]).max() > 1e-7


def test_two_bodies_in_contact():
    """Two balls colliding off-centre (body-body pairs): a joint random direction of all
    four fields and the initial velocity agrees with FD to 1e-4."""
    c = _check("two")
    assert "contact:body-body" in c.model.active_terms
    assert max(s["contact_pairs"] for s in c.record["backward"]) > 0
    adj, fd = c.compare(["E", "nu", "rho", "alpha", "v0"], eps=1e-5)  # the collision is nonlinear in v0: 1e-4 costs 7e-4 of truncation
    assert _rel(adj, fd) < TOL, (adj, fd)


def test_initial_position_gradient():
    """The initial positions are a differentiable input too (plane contact scene)."""
    adj, fd = _check("plane").compare(["q0"])
    assert _rel(adj, fd) < TOL, (adj, fd)


def test_frozen_friction_lag_costs_accuracy():
    """Holding the lagged normal forces and tangent bases constant ("frozen") is far off
    FD on a sliding block (worse than 1e-2 relative), while differentiating them
    ("differentiate", the default) agrees to 1e-4 (measured errors: docs/measurements/tests.md)."""
    full = _check("friction")
    frozen = _check("friction", friction_lag="frozen")
    worst = 0.0
    for field in ("rho", "v0"):
        adj_full, fd = full.compare([field])
        adj_frozen, fd2 = frozen.compare([field])
        assert _rel(adj_full, fd) < TOL
        worst = max(worst, _rel(adj_frozen, fd2))
    assert worst > 1e-2


def test_adaptive_kappa_held_constant_costs_little():
    """With the adaptive barrier stiffness (kappa depends on the masses, not differentiated)
    the rho and alpha gradients stay within 1e-3 of FD (measured: docs/measurements/tests.md);
    E's is unaffected."""
    c = _check("plane_adaptive")
    for field, tol in (("rho", 1e-3), ("alpha", 1e-3), ("E", TOL)):
        adj, fd = c.compare([field])
        assert _rel(adj, fd) < tol, (field, adj, fd)


def test_checkpoint_mode_gives_the_same_gradient():
    """Checkpointing (keep states only; in backward factorise the exact Hessian, or reuse a
    later step's factor as CG preconditioner while CG converges within 15 iterations)
    reproduces the default mode's gradients to 1e-6 relative, with contact and friction (the two
    modes' CG solves differ within CG_RTOL = 1e-10 per step, over ~100 adaptive internal steps;
    measured: docs/measurements/tests.md)."""
    for name in ("friction", "mesh"):
        a = _check(name)
        b = _Check(name, checkpoint=True)
        ga = torch.cat([g.reshape(-1) for g in a.grads])
        gb = torch.cat([g.reshape(-1) for g in b.grads])
        assert float((ga - gb).norm() / ga.norm()) < 1e-6
        st = b.record["backward"]
        assert st[0]["preconditioner"] == "refactorised"  # the last step: nothing to reuse yet
        for s in st:  # an exact factor makes CG converge at once; a reused one within its budget
            assert s["preconditioner"] in ("refactorised", "reused")
            assert s["cg_iterations"] <= (2 if s["preconditioner"] == "refactorised" else 15)


def test_factor_reuse_gives_the_same_gradient():
    """SimOptions.factor_reuse_cg (on by default, so every FD test here runs with it): Newton's
    solves by CG on the last factorisation, which is also the tapes' adjoint preconditioner.
    The gradients equal those of factorising every Newton iteration to 1e-6 relative, on
    a plane impact and on a sliding block with friction, and the forward factorised less often."""
    for name in ("impact", "friction"):
        a = _Check(name, factor_reuse_cg=0)
        b = _check(name)
        assert b.model.options.factor_reuse_cg > 0
        ga = torch.cat([g.reshape(-1) for g in a.grads])
        gb = torch.cat([g.reshape(-1) for g in b.grads])
        assert float((ga - gb).norm() / ga.norm()) < 1e-6, name
        nf = lambda c: sum(d["factorizations"] for d in c.record["forward"])  # noqa: E731
        assert 0 < nf(b) < nf(a), (name, nf(a), nf(b))


def test_step_end_factorization_gives_the_same_gradient():
    """SimOptions.step_end_factorization (off by default): factorising every step's converged
    matrix makes each tape's adjoint preconditioner exact where the PSD projection changed nothing
(CG in one to three iterations); without
    it the tapes share the last factorisation (one snapshot per factorisation, not per step) and
    the adjoint's CG runs longer on the assembled exact Hessian. The gradients agree to 1e-6
    relative on a plane impact and a sliding block with friction, and the default factorises
    less often."""
    for name in ("impact", "friction"):
        a = _Check(name, step_end_factorization=True)
        b = _check(name)
        assert not b.model.options.step_end_factorization
        ga = torch.cat([g.reshape(-1) for g in a.grads])
        gb = torch.cat([g.reshape(-1) for g in b.grads])
        assert float((ga - gb).norm() / ga.norm()) < 1e-6, name
        nf = lambda c: sum(d["factorizations"] for d in c.record["forward"])  # noqa: E731
        assert 0 < nf(b) < nf(a), (name, nf(a), nf(b))
        cg = lambda c: [s["cg_iterations"] for s in c.record["backward"]]  # noqa: E731
        assert np.median(cg(a)) < np.median(cg(b)), (name, cg(a), cg(b))


def test_steps_without_a_factorisation_share_one_factor_snapshot():
    """A taped step that factorised nothing keeps the snapshot of the factor it solved with (one
    copy per factorisation): on a free flight with factor reuse, far fewer distinct
    preconditioners than tapes, and each distinct one was a factorisation."""
    model, m0, _, _ = _scene("free")
    sim = AdjointSimulator(model, Material(*m0))
    st = sim.initial_state()
    tapes = []
    for _ in range(6):
        st, diag, tape = sim.taped_step(st)
        tapes.append((tape, diag["factorizations"]))
    distinct = {id(t.precond) for t, _ in tapes}
    assert all(t.precond is not None for t, _ in tapes)
    assert len(distinct) <= sim.solver.count == sum(n for _, n in tapes) < len(tapes), (len(distinct), sim.solver.count)


def test_bdf1_rollout():
    """BDF-1 (implicit Euler) rollouts differentiate too (joint random direction, plane)."""
    m = ball(0.05, subdivisions=1, center=(0, 0, 0.052))
    model = build_model([BodySpec("b", m, velocity=np.array([0.3, 0, -1.0]))], planes=[Plane(Z, np.zeros(3))],
                        options=SimOptions(h=0.01, newton_tol=1e-10, kappa=KAPPA, bdf_order=1))
    rng = np.random.default_rng(3)
    W = torch.tensor(rng.standard_normal((model.num_vertices, 3)))
    base = _fields(m.num_tets)
    dirs = [torch.tensor(rng.standard_normal(m.num_tets)) * x for x in base]

    rec = {}

    def loss(fields, schedule=None):
        qs, vs = differentiable_rollout(model, Material(*fields), 4, record=rec if schedule is None else None,
                                        schedule=schedule)
        return (W * qs[-1]).sum() * 20 + (W * vs[-1]).sum() * 0.1

    leaves = [x.clone().requires_grad_(True) for x in base]
    loss(leaves).backward()
    loss = functools.partial(loss, schedule=rec["schedule"])  # FD on the same internal steps
    adj = sum(float((x.grad * d).sum()) for x, d in zip(leaves, dirs))
    eps = 1e-4
    with torch.no_grad():
        fd = (float(loss([x + eps * d for x, d in zip(base, dirs)])) -
              float(loss([x - eps * d for x, d in zip(base, dirs)]))) / (2 * eps)
    assert _rel(adj, fd) < TOL, (adj, fd)


def _contact_state(friction=0.5):
    """A 6-tet block resting on a plane after two steps (BDF-2 history, active contact)."""
    m = grid_box(size=(0.04, 0.04, 0.02), cells=(1, 1, 1), origin=(0, 0, 0.0012))
    model = build_model([BodySpec("blk", m, velocity=np.array([0.3, 0.1, -0.12]))], planes=[Plane(Z, np.zeros(3))],
                        options=SimOptions(h=0.01, newton_tol=1e-12, kappa=KAPPA, friction=friction))
    mat = Material.uniform(m.num_tets, 1e7, 0.3, 1000.0, 0.9)
    sim = AdjointSimulator(model, mat)
    st = sim.initial_state()
    for _ in range(2):
        st, _ = sim.step(st)
    return sim, mat, st


GRADCHECK_MATERIAL_STEP = dict(E=1e-3, nu=5e-4, rho=1e-4, alpha=1e-4)
"""test_gradcheck_one_step: the relative perturbation of each material field per gradcheck step"""


def test_gradcheck_one_step():
    """torch.autograd.gradcheck (fast mode: random projections, three seeds) of one BDF-2
    step in frictional contact, every input: q_n, v_n, q_{n-1}, v_{n-1} (eps 1e-7 m) and, in a
    second call, the four material fields (relative perturbations).

    The material columns are small (projected on q_{n+1} / v_{n+1}: E 2e-8 / 3e-6, nu 1e-10 / 3e-7,
    rho 3e-6 / 7e-4, alpha 1e-6 / 2e-4 per unit relative change), so their call uses atol 1e-14, far
    below them, and rtol 5e-3, ten times what it needs: each field moves by GRADCHECK_MATERIAL_STEP
    (relative) per gradcheck step eps = 1e-4, where the FD has converged (measured: the three seeds
    pass at rtol 5e-4, not at 2e-4; the worst column is nu's tiny q one, round-off against
    truncation). Measured too: the adjoint's E, nu, rho or alpha gradient scaled by 1.01 fails it
    (so does 1.1), where one call over all inputs at eps 1e-7, atol 1e-4 passes with 1.1."""
    sim, mat, st = _contact_state()
    c = sim.model.contact
    V = c.collision_vertices(st.q)
    assert not c.collisions(c.candidates(V), V).empty()
    T = sim.model.num_tets
    names = ("E", "nu", "rho", "alpha")
    base = [getattr(mat, k) for k in names]
    scale = [GRADCHECK_MATERIAL_STEP[k] / 1e-4 for k in names]  # relative change per unit of z

    def f(zE, znu, zrho, zal, q_n, v_n, q_p, v_p):
        m = Material(*(b * (1.0 + k * z) for b, k, z in zip(base, scale, (zE, znu, zrho, zal))))
        s = AdjointSimulator(sim.model, Material(*(x.detach() for x in (m.E, m.nu, m.rho, m.alpha))))
        return differentiable_step(s, st, q_n, v_n, q_p, v_p, m)

    z = [torch.zeros(T, dtype=torch.float64, requires_grad=True) for _ in range(4)]
    hist = [torch.tensor(x, requires_grad=True) for x in (st.q, st.v, st.q_prev, st.v_prev)]
    z0 = [x.detach() for x in z]
    hist0 = [x.detach() for x in hist]
    # eps = 1e-7 m: the barrier's curvature scale is the gap (~2e-4 m here), and a larger eps
    # costs truncation error in the q_n column (docs/measurements/tests.md)
    for seed in range(3):
        torch.manual_seed(seed)
        assert torch.autograd.gradcheck(f, (*z0, *hist), eps=1e-7, atol=1e-4, rtol=1e-4, fast_mode=True)
        torch.manual_seed(seed)
        assert torch.autograd.gradcheck(f, (*z, *hist0), eps=1e-4, atol=1e-14, rtol=5e-3, fast_mode=True)


def _pressed_step():
    """The 6-tet block of ``_contact_state`` after two fixed steps of h (not the plan's adaptive
    ones, after which it has lifted off): the taped third step (BDF-2) ends with four barrier pairs
    inside dhat (4.7e-4 m) and friction lagged at its start. Returns (sim, material, start state,
    end state, tape)."""
    m = grid_box(size=(0.04, 0.04, 0.02), cells=(1, 1, 1), origin=(0, 0, 0.0012))
    model = build_model([BodySpec("blk", m, velocity=np.array([0.3, 0.1, -0.12]))], planes=[Plane(Z, np.zeros(3))],
                        options=SimOptions(h=0.01, newton_tol=1e-12, kappa=KAPPA, friction=0.5))
    mat = Material.uniform(m.num_tets, 1e7, 0.3, 1000.0, 0.9)
    sim = AdjointSimulator(model, mat)
    st = sim.initial_state()
    for _ in range(2):
        st, _, _ = sim.taped_step(st)
    new, _, tape = sim.taped_step(st)
    return sim, mat, st, new, tape


def test_residual_and_exact_hessian_are_consistent():
    """At a step ending in contact (barrier pairs active, friction lagged): the torch residual
    equals the simulator's smooth gradient; the assembled exact Hessian minus its contact part
    equals the torch smooth Hessian (VJP) to 1e-10; and, independently of the adjoint's assembly,
    its contact part (ipctk's unprojected barrier and friction Hessians) equals a central FD
    (eps 1e-8 m) of the forward's barrier + friction gradient, and the whole matrix a central FD
    of the forward's full gradient (``IncrementalPotential.gradient``).

    Measured (max norms, a random direction x): |H x| 13.8, its contact part 0.0175 (FD of the
    barrier gradient 0.0175, of the friction gradient 0.0073), FD errors 7e-12 (contact) and 3e-9
    (whole), so the tolerances (1e-7 of the contact FD, 1e-8 of the whole) catch a contact Hessian
    scaled by 1.01 or a friction Hessian without its velocity gain a0 = 1.5, which the comparison
    with the contact part added to both sides cannot."""
    sim, mat, st, new, tape = _pressed_step()
    mdl, c = sim.model, sim.model.contact
    bdf = tape.bdf
    assert bdf.order == 2 and bdf.h == mdl.options.h
    assert not tape.col.empty() and tape.fric is not None  # barrier pairs at the solution, friction
    t = lambda x: torch.from_numpy(x)  # noqa: E731
    r = smooth_residual(mdl, bdf, sim.g, t(new.q), t(st.q), t(st.v), t(st.q_prev), t(st.v_prev), mat.E, mat.nu,
                        mat.rho, mat.alpha)
    q_tilde = bdf.predictor(st.q, st.v, st.q_prev, st.v_prev)
    ref = sim.potential.smooth_gradient(new.q, q_tilde, st.q, bdf.weight)
    scale = np.abs(sim.potential.M @ (new.q - q_tilde)).max()  # the terms' size (their sum is ~0 at the solution)
    assert np.abs(r.numpy() - ref).max() <= 1e-10 * scale
    pieces = _StepBackward(sim, tape, "differentiate")
    assert pieces.Hc is not None and bool(pieces.free.all())
    A = pieces.exact_matrix()
    rng = np.random.default_rng(0)
    x = rng.standard_normal(A.shape[0])
    q1 = t(new.q).requires_grad_(True)
    r = smooth_residual(mdl, bdf, sim.g, q1, t(st.q), t(st.v), t(st.q_prev), t(st.v_prev), mat.E, mat.nu, mat.rho,
                        mat.alpha)
    (Hx,) = torch.autograd.grad(r, q1, grad_outputs=t(x.reshape(-1, 3)))
    Ax, Hcx = A @ x, pieces.Hc @ x
    assert np.abs(Hx.numpy().reshape(-1) - (Ax - Hcx)).max() <= 1e-10 * np.abs(Ax).max()

    # independent of the adjoint's assembly: central FD of the forward's gradients (same pairs)
    ctx = dict(q_tilde=q_tilde, q_n=st.q, q_prev=st.q_prev, bdf=bdf, damp=None, pot=tape.pot, fric=tape.fric,
               obstacle=tape.obstacle)
    fp, tcol = tape.fric

    def full(q):  # the step's whole gradient, as Newton sees it
        return sim.potential.gradient(q, ctx, tape.col, c.collision_vertices(q, tape.obstacle))

    def contact(q):  # barrier + friction
        return (c.barrier_grad(tape.pot, tape.col, c.collision_vertices(q, tape.obstacle))
                + c.to_full_grad(fp.gradient(tcol, c.mesh, sim.potential.friction_U(q, ctx))))

    eps, X = 1e-8, x.reshape(-1, 3)
    fd = lambda g: ((g(new.q + eps * X) - g(new.q - eps * X)) / (2 * eps)).reshape(-1)  # noqa: E731
    fd_c, fd_all = fd(contact), fd(full)
    assert np.abs(fd_c).max() > 1e-3 * np.abs(fd_all).max()  # a contact part to check
    assert np.abs(Hcx - fd_c).max() <= 1e-7 * np.abs(fd_c).max(), (np.abs(Hcx - fd_c).max(), np.abs(fd_c).max())
    assert np.abs(Ax - fd_all).max() <= 1e-8 * np.abs(fd_all).max(), (np.abs(Ax - fd_all).max(), np.abs(fd_all).max())


class TestBadInput:
    def test_friction_lag(self):
        """An unknown friction_lag mode is a ValueError naming the allowed ones."""
        model, m0, _, _ = _scene("free")
        with pytest.raises(ValueError, match="friction_lag"):
            differentiable_rollout(model, Material(*m0), 1, friction_lag="lagged")

    def test_initial_velocity_shape_and_nan(self):
        """v0 of the wrong shape or with a NaN is a ValueError naming v0."""
        model, m0, _, _ = _scene("free")
        with pytest.raises(ValueError, match="v0"):
            differentiable_rollout(model, Material(*m0), 1, v0=torch.zeros(3, dtype=torch.float64))
        v = torch.zeros(model.num_vertices, 3, dtype=torch.float64)
        v[0, 0] = float("nan")
        with pytest.raises(ValueError, match="v0"):
            differentiable_rollout(model, Material(*m0), 1, v0=v)

    def test_material(self):
        """Out-of-range or non-float64 material tensors are ValueErrors naming the field."""
        model, m0, _, _ = _scene("free")
        bad = [x.clone() for x in m0]
        bad[3][0] = 1.5
        with pytest.raises(ValueError, match="alpha"):
            differentiable_rollout(model, Material(*bad), 1)
        with pytest.raises(ValueError, match="material.E"):
            differentiable_rollout(model, Material(m0[0].float(), *m0[1:]), 1)


def test_cg_and_gmres_solve_with_an_inexact_preconditioner():
    """The adjoint's CG (and its GMRES fallback) solve H x = b with a preconditioner that is
    only close to H, and return the fused extra products summed with the CG weights."""
    from rbadv.sim.adjoint.rollout import _gmres, _pcg

    rng = np.random.default_rng(1)
    n = 40
    Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
    H = Q @ np.diag(np.logspace(0, 6, n)) @ Q.T
    P = H + 1e-2 * np.diag(np.diag(H))  # a "projected" matrix: close, not equal
    Pinv = np.linalg.inv(P)
    b = rng.standard_normal(n)
    W = torch.tensor(rng.standard_normal((3, n)))

    def matvec(p):
        return H @ p, [W @ torch.from_numpy(p)]

    x, extra, iters, first = _pcg(b, lambda r: Pinv @ r, matvec)
    exact = np.linalg.solve(H, b)
    assert np.abs(x - exact).max() <= 1e-8 * np.abs(exact).max()
    assert iters > 1 and first > 1e-6
    assert torch.allclose(extra[0], W @ torch.from_numpy(x), rtol=1e-10, atol=1e-14)
    xg, extra_g, _, _ = _gmres(b, lambda r: Pinv @ r, matvec, "test")
    assert np.abs(xg - exact).max() <= 1e-7 * np.abs(exact).max()
    assert torch.allclose(extra_g[0], W @ torch.from_numpy(xg), rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("jhat, kb", [(0.0, 0.0), (0.9, 0.0), (0.9, 1e6)])
def test_compiled_strain_gradient_matches_the_torch_reference(jhat, kb):
    """CompiledStrainGradient (the backward's strain part: compiled kernel, parameter VJP by
    nh_kernels.gradient_parameter_vjp) gives neo_hookean.gradient's value and its VJPs in mu,
    lam and alpha (through alpha^3 and the fixed barrier modulus kb / alpha^3) to 1e-13, on a
    deformed sphere with tets below the inversion barrier's jhat."""
    from rbadv.sim.adjoint.backward import CompiledStrainGradient
    from rbadv.sim.drop import drop_simulator
    from rbadv.sim.energies import neo_hookean as nh

    sim = drop_simulator(target_tets=500, options=SimOptions(h=0.01, inversion_barrier=jhat,
                                                             inversion_barrier_stiffness=kb))
    mdl = sim.model
    T = mdl.num_tets
    rng = np.random.default_rng(1)
    q = torch.tensor(mdl.rest + 0.02 * np.abs(mdl.rest).max() * rng.standard_normal(mdl.rest.shape))
    J = nh.det3(nh.deformation_gradient(q, mdl.tets_t, mdl.dm_inv))
    assert float(J.min()) > 0 and (jhat == 0 or int((J < jhat).sum()) > 0)  # the barrier acts
    mu = torch.tensor(1e6 * (1 + rng.random(T)), requires_grad=True)
    lam = torch.tensor(2e6 * (1 + rng.random(T)), requires_grad=True)
    alpha = torch.tensor(0.3 + 0.7 * rng.random(T), requires_grad=True)
    y = torch.tensor(rng.standard_normal(mdl.rest.shape))

    def value_and_vjp(compiled):
        st, bm = alpha**3, (None if kb == 0 else kb / alpha**3)
        if compiled:
            g = CompiledStrainGradient.apply(q, mdl, mu, lam, st, bm)
        else:
            g = nh.gradient(q, mdl.tets_t, mdl.dm_inv, mdl.volumes, mu, lam, st, mdl.num_vertices, jhat, bm)
        return g, torch.autograd.grad((g * y).sum(), [mu, lam, alpha])

    g1, d1 = value_and_vjp(True)
    g0, d0 = value_and_vjp(False)
    g1, g0 = g1.detach(), g0.detach()
    assert float((g1 - g0).abs().max() / g0.abs().max()) < 1e-13
    for a, b in zip(d1, d0):
        assert float((a - b).norm() / b.norm()) < 1e-13
