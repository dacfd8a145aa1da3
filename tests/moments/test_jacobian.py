"""The moment projection's derivative (rbadv.moments.jacobian) against finite differences of the
projection itself (rbadv.moments.projection).

The chain is the attack's (``AttackProblem._evaluate_with_gradient``): action x (T, F) ->
``from_normalised_torch`` -> ``value_with_gradient`` (the numpy field's values, torch's
gradients) -> ``projected_parts`` (rho, alpha of the moment-projected field as functions of x).
Its Jacobian-vector product J d (rows by autograd: one backward pass per tet, a few hundred
here) is compared with a central difference that re-runs ``project_material_field`` at
x +- h d, for the per-tet rho, alpha and mass w = rho alpha V, in relative 2-norm. While no tet
is on a bound the projection is a smooth function of x; the step h = 1e-4 (normalised units)
keeps the truncation error near 1e-9, and the projection's solver noise (its moments are exact
to 1e-14 relative) adds ~1e-11. Each check also asserts that the finite difference is converged
(it agrees with the one of step h/4 to far below the tolerance) and that J d scaled by 1.01, or
the derivative of the unprojected field, would fail it.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from rbadv.field.material_field import MaterialBounds, MaterialField, from_normalised_torch
from rbadv.moments.jacobian import projected_parts, row_space_basis, value_with_gradient
from rbadv.moments.matrix import moment_matrix
from rbadv.moments.projection import mass_bounds, project_material_field

from simhelpers import grid_box

FIELDS = ("E", "nu", "rho", "alpha")
TOL = 1e-7
"""relative 2-norm error allowed between J d and the central difference"""
H = 1e-4
"""central-difference step in normalised units"""
H_REWARD = 1e-5
"""the step of the scalar reward (E's log scale has a larger third derivative)"""


def _bounds(optimise_alpha: bool = True) -> MaterialBounds:
    """A small box around the reference (rho 2000 kg/m^3, alpha 0.75 or 1)."""
    return MaterialBounds(E_min=1e8, E_max=1e10, nu_min=0.25, nu_max=0.35, rho_min=1000.0, rho_max=3000.0,
                          alpha_min=0.5, optimise_alpha=optimise_alpha)


class Case:
    """A 216-tet box off the origin, its moment matrix and the reference's ten moments."""

    def __init__(self, bounds: MaterialBounds):
        self.mesh = grid_box(size=(0.1, 0.08, 0.06), cells=(4, 3, 3), origin=(0.02, -0.03, 0.1))
        self.V = self.mesh.volumes
        self.T = self.mesh.num_tets
        self.A = moment_matrix(self.mesh.vertices, self.mesh.tets)
        self.bounds = bounds
        ref = MaterialField.uniform(self.T, 1e9, 0.3, 2000.0, 0.75 if bounds.optimise_alpha else 1.0)
        self.m_ref = self.A @ ref.per_tet_mass(self.V)
        self.lo, self.hi = mass_bounds(self.V, bounds)

    def project(self, x: np.ndarray):
        """(action's field, projected field, projection record) of x."""
        f0 = MaterialField.from_normalised(x, self.bounds)
        fld, proj = project_material_field(f0, self.mesh.vertices, self.mesh.tets, self.bounds, self.m_ref,
                                           A=self.A, volumes=self.V)
        return f0, fld, proj

    def values(self, x: np.ndarray) -> dict:
        """The projected per-tet quantities at x (numpy path, as the FD sees them)."""
        _, fld, _ = self.project(x)
        return dict(rho=fld.rho, alpha=fld.alpha, mass=fld.per_tet_mass(self.V), E=fld.E, nu=fld.nu)

    def chain(self, x: np.ndarray, *, project: bool = True):
        """(x as a leaf tensor, {quantity: (T,) tensor}) through the attack's chain (without the
        projection's derivative when ``project`` is False)."""
        f0, fld, proj = self.project(x)
        xt = torch.from_numpy(x.copy()).requires_grad_(True)
        ft = from_normalised_torch(xt, self.bounds)
        parts = {k: value_with_gradient(ft[k], torch.from_numpy(getattr(f0, k))) for k in FIELDS}
        if project:
            parts = projected_parts(parts, f0, fld, proj, self.A, self.V, self.bounds)
        out = dict(parts)
        out["mass"] = parts["rho"] * parts["alpha"] * torch.from_numpy(self.V)
        return xt, out

    def jvp(self, x: np.ndarray, d: np.ndarray, *, project: bool = True) -> dict:
        """J d of every quantity, row by row (one backward pass per tet)."""
        xt, out = self.chain(x, project=project)
        res = {}
        for k in ("rho", "alpha", "mass"):
            y = out[k]
            if not y.requires_grad:
                res[k] = np.zeros(self.T)
                continue
            rows = []
            for i in range(self.T):
                (g,) = torch.autograd.grad(y[i], xt, retain_graph=True, allow_unused=True)
                rows.append(0.0 if g is None else float((g.numpy() * d).sum()))
            res[k] = np.array(rows)
        return res


def _rel(a, b) -> float:
    nb = np.linalg.norm(b)
    assert nb > 0, "the reference vanishes: nothing is checked"
    return float(np.linalg.norm(a - b) / nb)


def _central(case: Case, x, d, h) -> dict:
    fp, fm = case.values(x + h * d), case.values(x - h * d)
    return {k: (fp[k] - fm[k]) / (2.0 * h) for k in fp}


@pytest.fixture(scope="module", params=[True, False], ids=["alpha", "no_alpha"])
def interior(request):
    """(case, x, d): an action well inside (-1, 1) whose projected field has every tet strictly
    inside its mass bounds and rho, alpha strictly inside theirs, and a random direction."""
    case = Case(_bounds(request.param))
    rng = np.random.default_rng(11)
    x = rng.uniform(-0.6, 0.6, (case.T, case.bounds.num_fields))
    d = rng.normal(size=x.shape)
    return case, x, d


def test_interior_field_is_interior_and_projected(interior):
    """Precondition of the checks below: the projection moves the field (by a few per cent, so
    its Jacobian is not the identity) and leaves every tet strictly inside all its bounds."""
    case, x, _ = interior
    f0, fld, proj = case.project(x)
    b = case.bounds
    w0, w = f0.per_tet_mass(case.V), proj.w
    assert proj.num_free == case.T and ((w > case.lo) & (w < case.hi)).all()
    assert (fld.rho > b.rho_min).all() and (fld.rho < b.rho_max).all()
    if b.optimise_alpha:
        assert (fld.alpha > b.alpha_min).all() and (fld.alpha < 1.0).all()
    assert 1e-2 < np.abs(w - w0).max() / w0.max() < 0.3
    assert (w != w0).all()
    np.testing.assert_allclose(case.A @ w, case.m_ref, rtol=0, atol=1e-12 * np.abs(case.m_ref).max())


def test_projected_parts_jacobian_matches_fd(interior):
    """projected_parts: J d of the projected rho, alpha and per-tet mass equals the central
    difference of project_material_field along a random direction (relative 2-norm < 1e-7); the
    FD is converged (steps h and h/4 agree to < 1e-8); J d times 1.01 and the derivative of the
    unprojected field are rejected; the mass's J d is moment-neutral (A J d = 0), like the FD's."""
    case, x, d = interior
    J = case.jvp(x, d)
    fd = _central(case, x, d, H)
    fd4 = _central(case, x, d, H / 4)
    J0 = case.jvp(x, d, project=False)
    names = ("rho", "alpha", "mass") if case.bounds.optimise_alpha else ("rho", "mass")
    for k in names:
        assert _rel(fd4[k], fd[k]) < 0.1 * TOL, f"{k}: FD not converged ({_rel(fd4[k], fd[k]):.3g})"
        err = _rel(J[k], fd[k])
        assert err < TOL, f"{k}: J d vs FD relative error {err:.3g} (allowed {TOL:g})"
        assert _rel(1.01 * J[k], fd[k]) > 100 * TOL
    for k in ("rho", "mass"):  # the projection's own derivative matters (alpha: the split keeps it)
        assert _rel(J0[k], fd[k]) > 1e-2, k
    if not case.bounds.optimise_alpha:  # alpha is 1 everywhere: no derivative on either side
        assert (J["alpha"] == 0).all() and (fd["alpha"] == 0).all()
    scale = np.abs(case.A).max(axis=1)  # row scales (kg, kg m, kg m^2 per kg of w)
    for name, jd in (("J d", J["mass"]), ("FD", fd["mass"])):
        r = np.abs(case.A @ jd) / (scale * np.abs(jd).sum())
        assert r.max() < (1e-13 if name == "J d" else 1e-8), (name, r.max())


def test_reward_gradient_through_the_projection_matches_fd(interior):
    """The attack's use: the gradient w.r.t. x of a random linear functional of all four parts
    (E, nu untouched by the projection, rho, alpha projected), dotted with a random direction,
    equals the central difference of the same functional of the projected field (step 1e-5,
    converged: the step 3e-5 agrees to 1e-8); 1.01 times it is rejected."""
    case, x, d = interior
    rng = np.random.default_rng(12)
    c = {k: rng.normal(size=case.T) for k in FIELDS}
    scale = dict(E=1e-9, nu=1.0, rho=1e-3, alpha=1.0)  # O(1) contributions per field

    def functional(vals, xp):
        return sum(scale[k] * (xp.asarray(c[k]) * vals[k]).sum() for k in FIELDS)

    xt, out = case.chain(x)
    r = functional({k: out[k] for k in FIELDS}, torch)
    (g,) = torch.autograd.grad(r, xt)
    an = float((g.numpy() * d).sum())
    fd_of = lambda h: (functional(case.values(x + h * d), np)  # noqa: E731
                       - functional(case.values(x - h * d), np)) / (2 * h)
    fd = fd_of(H_REWARD)
    assert abs(fd) > 1e-3 * sum(np.abs(c[k]).sum() for k in FIELDS) / case.T
    assert abs(fd_of(3 * H_REWARD) - fd) < 0.1 * TOL * abs(fd)  # converged
    assert abs(an - fd) < TOL * abs(fd), (an, fd)
    assert abs(1.01 * an - fd) > 100 * TOL * abs(fd)


def test_row_space_basis_spans_the_free_rows():
    """row_space_basis: an orthonormal basis of rank 10 of the free tets' moment rows (every free
    row lies in its span to round-off, including with some tets not free), and an empty basis
    without free tets; the projector I - Q Q^T annihilates the moment rows."""
    case = Case(_bounds())
    rng = np.random.default_rng(13)
    for free in (np.ones(case.T, bool), rng.random(case.T) < 0.7):
        Q = row_space_basis(case.A, free)
        assert Q.shape == (free.sum(), 10)
        np.testing.assert_allclose(Q.T @ Q, np.eye(10), rtol=0, atol=1e-13)
        Af = case.A[:, free]
        resid = Af.T - Q @ (Q.T @ Af.T)
        assert (np.linalg.norm(resid, axis=0) < 1e-12 * np.linalg.norm(Af, axis=1)).all()
        g = rng.normal(size=free.sum())
        p = g - Q @ (Q.T @ g)
        assert np.abs(Af @ p).max() < 1e-13 * np.abs(Af).max() * np.abs(g).sum()
    assert row_space_basis(case.A, np.zeros(case.T, bool)).shape == (0, 0)


def test_value_with_gradient_is_value_exactly_with_expr_gradient():
    """value_with_gradient returns ``value`` bit for bit and back-propagates the gradient of
    ``expr``: its derivative equals the central difference of expr (and not of anything else)."""
    rng = np.random.default_rng(14)
    x = torch.from_numpy(rng.uniform(0.5, 1.5, 7)).requires_grad_(True)
    expr = lambda y: y**3 + torch.sin(y)  # noqa: E731
    value = expr(x.detach()) * (1.0 + 1e-15)  # the same up to rounding, a different bit pattern
    out = value_with_gradient(expr(x), value)
    assert torch.equal(out.detach(), value)
    d = torch.from_numpy(rng.normal(size=7))
    (g,) = torch.autograd.grad((out * d).sum(), x)
    h = 1e-5
    with torch.no_grad():
        fd = (expr(x + h) - expr(x - h)) / (2 * h)
    np.testing.assert_allclose(g.numpy(), d.numpy() * fd.numpy(), rtol=1e-9)
    assert np.abs(1.01 * g.numpy() - d.numpy() * fd.numpy()).max() > 1e-4


def test_mass_bounds_are_the_documented_products():
    """mass_bounds: rho_min alpha_min V .. rho_max V with alpha optimised, rho_min V .. rho_max V
    without (exactly)."""
    V = np.array([1e-6, 2e-6, 3.5e-6])
    lo, hi = mass_bounds(V, _bounds(True))
    np.testing.assert_array_equal(lo, 1000.0 * 0.5 * V)
    np.testing.assert_array_equal(hi, 3000.0 * V)
    lo, hi = mass_bounds(V, _bounds(False))
    np.testing.assert_array_equal(lo, 1000.0 * V)
    np.testing.assert_array_equal(hi, 3000.0 * V)


# --- fields on the box bounds (known issue) -------------------------------------------------
H_ONE_SIDED = 1e-7
"""one-sided step into the box (truncation ~1e-7 relative)"""


@pytest.fixture(scope="module")
def on_bounds():
    """(case, x, d, J d, one-sided FD, mask of the tets stuck on a mass bound): an action with
    ~45 % of its rho and alpha entries at -1 or +1, and a random direction that points into
    the box wherever x is on a bound (so x + h d, h > 0, stays in it)."""
    case = Case(_bounds())
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.6, 0.6, (case.T, case.bounds.num_fields))
    for j in (2, 3):  # rho, alpha
        on = rng.random(case.T) < 0.45
        x[on, j] = rng.choice([-1.0, 1.0], on.sum())
    d = rng.normal(size=x.shape)
    d[x >= 1.0] = -np.abs(d[x >= 1.0])
    d[x <= -1.0] = np.abs(d[x <= -1.0])
    f0, _, proj = case.project(x)
    base = case.values(x)
    fd = {k: (case.values(x + H_ONE_SIDED * d)[k] - base[k]) / H_ONE_SIDED for k in base}
    fd10 = {k: (case.values(x + 10 * H_ONE_SIDED * d)[k] - base[k]) / (10 * H_ONE_SIDED) for k in base}
    w, w0 = proj.w, f0.per_tet_mass(case.V)
    stuck = (w == w0) & ((w <= case.lo) | (w >= case.hi))  # on a bound, "untouched" by the projection
    return case, x, d, case.jvp(x, d), fd, fd10, stuck, f0, proj


def test_bound_case_setup_and_fd_are_sound(on_bounds):
    """Precondition of the test below (so it checks what it says): 30-60 % of the rho,
    alpha entries are on a bound, some tets sit on a mass bound untouched by the projection
    (w == w0: the projection pushes them outward and clips them back), the one-sided FD is
    converged (steps h and 10 h agree to 1e-5) and it is reproduced to 1e-6 by the projector that
    counts only the strictly interior tets as free: the FD is right, the library's J d is not."""
    case, x, d, J, fd, fd10, stuck, f0, proj = on_bounds
    frac = np.mean(np.abs(x[:, 2:4]) >= 1.0)
    assert 0.3 <= frac <= 0.6, frac
    assert stuck.sum() >= 3
    assert (fd["mass"][stuck] == 0).all()
    for k in ("rho", "alpha", "mass"):
        assert _rel(fd10[k], fd[k]) < 1e-5, k
    w = proj.w
    interior = (w > case.lo) & (w < case.hi)
    dw0 = (MaterialField.from_normalised(x + H_ONE_SIDED * d, case.bounds).per_tet_mass(case.V)
           - f0.per_tet_mass(case.V)) / H_ONE_SIDED
    Q = row_space_basis(case.A, interior)
    jd = np.zeros(case.T)
    jd[interior] = dw0[interior] - Q @ (Q.T @ dw0[interior])
    assert _rel(jd, fd["mass"]) < 1e-6


def test_projected_parts_jacobian_with_tets_on_the_bounds(on_bounds):
    """With ~45 % of rho/alpha entries at +-1 the one-sided derivative into the box of the
    projected rho, alpha and mass equals J d (relative 2-norm < 1e-5): the tets on a mass bound
    that the projection pushes further out (w == w0) are held by their active bound, not free
    (counted free, as before issue 33's fix, the error was 0.24 in the mass)."""
    case, x, d, J, fd, fd10, stuck, f0, proj = on_bounds
    errs = {k: _rel(J[k], fd[k]) for k in ("rho", "alpha", "mass")}
    assert max(errs.values()) < 1e-5, errs
