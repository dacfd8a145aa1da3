"""Moments of mass against independent references, the exact projection, penalty, modes, CLI report."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from rbadv.cli import moments as cmd
from rbadv.field.material_field import MaterialBounds, MaterialField
from rbadv.mesh.tetmesh import TetMesh, surface_faces
from rbadv.mesh.tetgen import tetrahedralize
from rbadv.moments.matrix import (
    body_size,
    centre_of_mass,
    inertia_about_com,
    inertia_about_origin,
    moment_matrix,
    moment_penalty,
    moment_scales,
    moments,
    principal_axes,
)
from rbadv.moments.projection import mass_bounds, project_material_field, project_moments, split_mass

RHO = 2500.0  # reference density [kg/m^3]


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.fixture(scope="module")
def ball() -> TetMesh:
    """icosphere r = 0.121 m, 2,725 tets, moved off the origin and turned (so m1, m2 off-diagonals are non-zero)."""
    s = trimesh.creation.icosphere(3, radius=0.121)
    return tetrahedralize(s.vertices, s.faces).transformed(_rotation(0), [0.03, -0.02, 0.5])


@pytest.fixture(scope="module")
def torus() -> TetMesh:
    """a non-convex body (torus R = 0.1 m, r = 0.04 m), off the origin and turned."""
    s = trimesh.creation.torus(0.1, 0.04, major_sections=24, minor_sections=12)
    return tetrahedralize(s.vertices, s.faces).transformed(_rotation(1), [0.2, 0.1, -0.3])


def _mass_field(mesh: TetMesh, rho=RHO) -> np.ndarray:
    return np.broadcast_to(np.asarray(rho, float), (mesh.num_tets,)) * mesh.volumes


def _trimesh_of(vertices, faces) -> trimesh.Trimesh:
    """A trimesh of a closed surface, its faces turned outward (positive enclosed volume) whatever
    winding the input has: the references below are about volumes, not about winding."""
    tm = trimesh.Trimesh(vertices, faces, process=False)
    if tm.volume < 0:
        tm.invert()
    return tm


# --- moments against references ---------------------------------------------------------------
@pytest.mark.parametrize("name", ["ball", "torus"])
def test_uniform_density_matches_trimesh(name, request):
    """Uniform density: mass, volume, centre of mass and inertia about it equal trimesh's surface
    integrals on the tet mesh's own boundary (to 1e-12)."""
    mesh = request.getfixturevalue(name)
    m = moments(mesh.vertices, mesh.tets, _mass_field(mesh))
    tm = _trimesh_of(mesh.vertices, mesh.faces)
    tm.density = RHO
    props = tm.mass_properties
    assert m[0] == pytest.approx(props.mass, rel=1e-12)
    assert mesh.volumes.sum() == pytest.approx(props.volume, rel=1e-12)
    L = body_size(mesh.vertices)
    np.testing.assert_allclose(centre_of_mass(m), props.center_mass, rtol=0, atol=1e-12 * L)
    I = inertia_about_com(m)
    np.testing.assert_allclose(I, props.inertia, rtol=0, atol=1e-11 * np.abs(props.inertia).max())


def _mujoco_inertia(vertices, faces, density, mode="exact"):
    """(mass, com, inertia about com (3, 3)) MuJoCo computes for a mesh geom of ``density``."""
    import mujoco

    v = " ".join(f"{x:.17g}" for x in np.asarray(vertices).ravel())
    f = " ".join(str(int(i)) for i in np.asarray(faces).ravel())
    xml = f"""<mujoco><asset><mesh name="m" vertex="{v}" face="{f}" inertia="{mode}"/></asset>
      <worldbody><body><freejoint/><geom type="mesh" mesh="m" density="{density}"/></body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, model.body_iquat[1])
    R = R.reshape(3, 3)
    I = R @ np.diag(model.body_inertia[1]) @ R.T
    return float(model.body_mass[1]), model.body_ipos[1].copy(), I


def test_uniform_density_matches_mujoco_exact_mesh_inertia(torus):
    """MuJoCo's exact mesh inertia of the same closed (non-convex) surface gives the same mass, centre
    of mass and full inertia about it (MuJoCo keeps mesh vertices in float32: tolerance 1e-6); its
    convex-hull inertia does not, so the comparison can tell them apart."""
    m = moments(torus.vertices, torus.tets, _mass_field(torus))
    faces = _trimesh_of(torus.vertices, torus.faces).faces
    mass, com, I = _mujoco_inertia(torus.vertices, faces, RHO)
    L = body_size(torus.vertices)
    assert mass == pytest.approx(m[0], rel=1e-6)
    np.testing.assert_allclose(com, centre_of_mass(m), rtol=0, atol=1e-6 * L)
    I_ours = inertia_about_com(m)
    scale = np.abs(I_ours).max()
    np.testing.assert_allclose(I, I_ours, rtol=0, atol=1e-6 * scale)
    hull_mass, _, hull_I = _mujoco_inertia(torus.vertices, faces, RHO, mode="convex")
    assert abs(hull_mass - m[0]) > 0.1 * m[0]


def test_two_density_box_analytic():
    """A box [-a,a]x[-b,b]x[-c,c] of density rho1 above z = 0 and rho2 below (two tetrahedralised halves,
    split exactly at the plane): m0, m1 and m2 equal the closed-form integrals."""
    a, b, c, r1, r2 = 0.03, 0.02, 0.05, 7000.0, 1000.0
    halves = []
    for z0 in (c / 2, -c / 2):
        s = trimesh.creation.box((2 * a, 2 * b, c)).subdivide()
        s.apply_translation([0, 0, z0])
        halves.append(tetrahedralize(s.vertices, s.faces))
    verts = np.concatenate([halves[0].vertices, halves[1].vertices])
    tets = np.concatenate([halves[0].tets, halves[1].tets + halves[0].num_vertices])
    rho = np.concatenate([np.full(halves[0].num_tets, r1), np.full(halves[1].num_tets, r2)])
    w = rho * np.concatenate([halves[0].volumes, halves[1].volumes])
    m = moments(verts, tets, w)
    Vh = 4 * a * b * c
    M = (r1 + r2) * Vh
    expected = np.array([M, 0, 0, (r1 - r2) * Vh * c / 2, M * a**2 / 3, M * b**2 / 3, M * c**2 / 3, 0, 0, 0])
    err = np.abs(m - expected) / moment_scales(M, body_size(verts))
    assert err.max() <= 1e-13, (m, expected)
    # centre of mass and inertia about it in closed form
    cz = (r1 - r2) * c / (2 * (r1 + r2))
    np.testing.assert_allclose(centre_of_mass(m), [0, 0, cz], atol=1e-15)
    I = inertia_about_com(m)
    np.testing.assert_allclose(np.diag(I), [M * (b**2 + c**2) / 3 - M * cz**2, M * (a**2 + c**2) / 3 - M * cz**2,
                                            M * (a**2 + b**2) / 3], rtol=1e-13)


def test_two_density_ball_split_by_tet_centroid(ball):
    """Ball with rho1 in tets whose centroid lies above its centre, rho2 below: equal to the sum of
    trimesh's surface integrals over each part's own boundary, and close to the analytic two-density
    ball (com shift 3r/8 (rho1-rho2)/(rho1+rho2)) up to the mesh's faceting."""
    R = np.linalg.inv(_rotation(0))  # work in the ball's own frame
    centre = np.array([0.03, -0.02, 0.5])
    local = (ball.vertices - centre) @ R.T
    tets = ball.tets
    top = local[tets].mean(axis=1)[:, 2] > 0
    r1, r2 = 9000.0, 1500.0
    w = np.where(top, r1, r2) * ball.volumes
    m = moments(local, tets, w)
    mass, first, second = 0.0, np.zeros(3), np.zeros((3, 3))
    for sel, rho in ((top, r1), (~top, r2)):
        part = _trimesh_of(local, surface_faces(tets[sel]))
        part.density = rho
        p = part.mass_properties
        mass += p.mass
        first += p.mass * p.center_mass
        second += np.trace(p.inertia) / 2 * np.eye(3) - p.inertia + p.mass * np.outer(p.center_mass, p.center_mass)
    assert m[0] == pytest.approx(mass, rel=1e-12)
    np.testing.assert_allclose(m[1:4], first, atol=1e-12 * m[0] * 0.121)
    S = np.trace(inertia_about_origin(m)) / 2 * np.eye(3) - inertia_about_origin(m)
    np.testing.assert_allclose(S, second, atol=1e-12 * m[0] * 0.121**2)
    # the analytic half-ball answer, to the inscribed mesh's accuracy (~1 %)
    r = 0.121
    c_analytic = 3 * r / 8 * (r1 - r2) / (r1 + r2)
    assert centre_of_mass(m)[2] == pytest.approx(c_analytic, rel=0.02)
    ball_mass = (r1 + r2) / 2 * 4 / 3 * np.pi * r**3
    assert m[0] == pytest.approx(ball_mass, rel=0.03)
    I_origin = 2 / 5 * ball_mass * r**2  # each half contributes 2/5 m_half r^2 about the centre
    np.testing.assert_allclose(np.diag(inertia_about_origin(m)), I_origin, rtol=0.05)


def test_paper_cube_inertia():
    """The paper's 5 cm cube of 0.3124 kg: I_xx about the origin-centred cube = m 2a²/12 = 1.301e-4 kg m²."""
    a, mass = 0.05, 0.3124
    s = trimesh.creation.box((a, a, a)).subdivide().subdivide()
    mesh = tetrahedralize(s.vertices, s.faces)
    w = mass / mesh.volumes.sum() * mesh.volumes
    I = inertia_about_origin(moments(mesh.vertices, mesh.tets, w))
    np.testing.assert_allclose(np.diag(I), mass * 2 * a**2 / 12, rtol=1e-12)
    np.testing.assert_allclose(I - np.diag(np.diag(I)), 0, atol=1e-12 * mass * a**2)
    assert I[0, 0] == pytest.approx(1.301e-4, abs=1e-7)


def test_principal_axes_are_a_rotation(ball):
    """principal_axes: ascending eigenvalues, det R = +1, R diag Rᵀ reproduces the tensor."""
    rng = np.random.default_rng(4)
    m = moments(ball.vertices, ball.tets, ball.volumes * rng.uniform(800, 11300, ball.num_tets))
    I = inertia_about_com(m)
    vals, R = principal_axes(I)
    assert np.all(np.diff(vals) >= 0)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R @ np.diag(vals) @ R.T, I, atol=1e-14 * np.abs(I).max())


def test_moment_matrix_is_linear_and_shape_checked(ball):
    """m = A w for any w (the matrix is the moments' linear map); wrong shapes raise."""
    A = moment_matrix(ball.vertices, ball.tets)
    assert A.shape == (10, ball.num_tets)
    w1, w2 = ball.volumes * 1000, ball.volumes * np.linspace(1, 2, ball.num_tets)
    np.testing.assert_allclose(moments(ball.vertices, ball.tets, w1 + 2 * w2), A @ w1 + 2 * (A @ w2), rtol=1e-14)
    with pytest.raises(ValueError, match=r"w: expected shape"):
        moments(ball.vertices, ball.tets, w1[:-1])


# --- the exact projection ---------------------------------------------------------------------
def _reference_moments(mesh):
    return moment_matrix(mesh.vertices, mesh.tets) @ _mass_field(mesh)


@pytest.mark.parametrize("optimise_alpha", [True, False])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_fields_project_exactly(ball, optimise_alpha, seed):
    """A random field inside the bounds, projected onto the reference's moments: every moment within
    1e-12 of its scale, the bounds hold exactly, E and nu are unchanged."""
    b = MaterialBounds(optimise_alpha=optimise_alpha)
    f = MaterialField.random(ball.num_tets, b, seed)
    m_ref = _reference_moments(ball)
    out, proj = project_material_field(f, ball.vertices, ball.tets, b, m_ref)
    out.validate(b)
    A = moment_matrix(ball.vertices, ball.tets)
    scales = moment_scales(m_ref[0], body_size(ball.vertices))
    err = np.abs(A @ out.per_tet_mass(ball.volumes) - m_ref) / scales
    assert err.max() <= 1e-12 and proj.max_relative_error == pytest.approx(err.max(), abs=1e-14)
    before = np.abs(A @ f.per_tet_mass(ball.volumes) - m_ref) / scales
    assert before.max() > 0.1  # the random field was far off
    assert np.array_equal(out.E, f.E) and np.array_equal(out.nu, f.nu)
    if not optimise_alpha:
        assert (out.alpha == 1).all()


def test_projection_is_optimal_kkt(ball):
    """The projected w satisfies the KKT conditions of min ½‖w-w0‖² s.t. A w = m, lo <= w <= hi: there is
    a λ with w - w0 = Aᵀλ on free tets, w0 + Aᵀλ <= lo where w = lo and >= hi where w = hi."""
    b = MaterialBounds(optimise_alpha=False)
    V = ball.volumes
    A = moment_matrix(ball.vertices, ball.tets)
    lo, hi = mass_bounds(V, b)
    w0 = MaterialField.random(ball.num_tets, b, 7).per_tet_mass(V)
    proj = project_moments(w0, A, _reference_moments(ball), lo, hi)
    w = proj.w
    free = (w > lo) & (w < hi)
    assert free.sum() > 100
    lam, *_ = np.linalg.lstsq(A[:, free].T, (w - w0)[free], rcond=None)
    z = w0 + A.T @ lam
    scale = np.abs(w0).max()
    np.testing.assert_allclose(z[free], w[free], atol=1e-9 * scale)
    assert (z[w == lo] <= lo[w == lo] + 1e-9 * scale).all()
    assert (z[w == hi] >= hi[w == hi] - 1e-9 * scale).all()
    assert (w >= lo).all() and (w <= hi).all()


def test_projection_is_idempotent(ball):
    """Projecting an already projected field changes nothing (bit for bit) and takes no iteration."""
    b = MaterialBounds()
    m_ref = _reference_moments(ball)
    once, _ = project_material_field(MaterialField.random(ball.num_tets, b, 5), ball.vertices, ball.tets, b, m_ref)
    twice, proj = project_material_field(once, ball.vertices, ball.tets, b, m_ref)
    assert proj.iterations == 0
    for k in ("E", "nu", "rho", "alpha"):
        assert np.array_equal(getattr(once, k), getattr(twice, k))


def test_projection_reaches_an_extreme_target(ball):
    """A target at the edge of the feasible set (half the ball at rho_max, half at rho_min) is still met to 1e-12."""
    b = MaterialBounds(optimise_alpha=False)
    V = ball.volumes
    A = moment_matrix(ball.vertices, ball.tets)
    top = (A[1:4].T - A[1:4] @ V / V.sum()) @ np.array([0.3, -0.5, 0.8]) > 0
    m_ref = A @ (np.where(top, 11299.0, 801.0) * V)
    out, proj = project_material_field(MaterialField.random(ball.num_tets, b, 1), ball.vertices, ball.tets, b, m_ref)
    assert proj.max_relative_error <= 1e-12


def test_infeasible_targets_raise_with_reason(ball):
    """Too heavy a target says the mass is outside [sum w_lo, sum w_hi]; a centre of mass no field can reach
    says the dual diverged and no feasible field exists."""
    b = MaterialBounds(optimise_alpha=False)
    V = ball.volumes
    A = moment_matrix(ball.vertices, ball.tets)
    lo, hi = mass_bounds(V, b)
    w0 = MaterialField.random(ball.num_tets, b, 0).per_tet_mass(V)
    with pytest.raises(ValueError, match=r"target mass m0 = .* outside \[sum w_lo, sum w_hi\]"):
        project_moments(w0, A, A @ (1.01 * hi), lo, hi)
    m_bad = A @ (RHO * V)
    m_bad[3] += 0.3 * m_bad[0] * 0.121  # centre of mass pushed 0.3 r further than any field allows
    with pytest.raises(ValueError, match="no feasible field: the dual diverged"):
        project_moments(w0, A, m_bad, lo, hi)
    with pytest.raises(ValueError, match="w_lo/w_hi"):
        project_moments(w0, A, m_bad, hi, lo)
    with pytest.raises(ValueError, match=r"w0: 1 masses outside \[w_lo, w_hi\] \(first: tet 5"):
        project_moments(np.where(np.arange(ball.num_tets) == 5, 2 * hi, w0), A, m_bad, lo, hi)


def test_non_convergence_is_told_apart_from_infeasibility(ball):
    """When the iteration budget runs out on a feasible target, the error says so (an LP finds a
    feasible field) instead of calling the target infeasible."""
    b = MaterialBounds(optimise_alpha=False)
    V = ball.volumes
    A = moment_matrix(ball.vertices, ball.tets)
    lo, hi = mass_bounds(V, b)
    w0 = MaterialField.random(ball.num_tets, b, 0).per_tet_mass(V)
    with pytest.raises(ValueError, match="did not converge although a feasible field exists"):
        project_moments(w0, A, _reference_moments(ball), lo, hi, max_iter=1)


@pytest.mark.parametrize("start", ["lo", "hi", "alternate"])
def test_projection_from_fields_on_their_bounds(ball, start):
    """Starting fields that sit on their bounds (every tet at rho_min, at rho_max, or alternating)
    still project to the reference's moments to 1e-12."""
    b = MaterialBounds(optimise_alpha=False)
    V = ball.volumes
    A = moment_matrix(ball.vertices, ball.tets)
    lo, hi = mass_bounds(V, b)
    w0 = {"lo": lo, "hi": hi, "alternate": np.where(np.arange(ball.num_tets) % 2 == 0, lo, hi)}[start]
    proj = project_moments(w0, A, _reference_moments(ball), lo, hi)
    assert proj.max_relative_error <= 1e-12
    assert (proj.w >= lo).all() and (proj.w <= hi).all()


@settings(max_examples=8, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    rho_a=st.floats(900.0, 11000.0),
    rho_b=st.floats(900.0, 11000.0),
    optimise_alpha=st.booleans(),
)
def test_projection_property(ball, seed, rho_a, rho_b, optimise_alpha):
    """For a two-density reference (split by a random plane through the centre) and any random start,
    the projection meets all ten moments to 1e-12 and keeps the bounds."""
    rng = np.random.default_rng(seed)
    b = MaterialBounds(optimise_alpha=optimise_alpha)
    A = moment_matrix(ball.vertices, ball.tets)
    V = ball.volumes
    n = rng.normal(size=3)
    side = (A[1:4].T - A[1:4] @ V / V.sum()) @ n > 0
    m_ref = A @ (np.where(side, rho_a, rho_b) * V)
    out, proj = project_material_field(MaterialField.random(ball.num_tets, b, rng), ball.vertices, ball.tets, b, m_ref)
    out.validate(b)
    assert proj.max_relative_error <= 1e-12


def test_split_mass_rule():
    """split_mass keeps alpha where rho alone can absorb the mass, else puts rho on its bound and moves alpha."""
    b = MaterialBounds()
    V = np.full(3, 1e-6)
    f = MaterialField(np.full(3, 1e10), np.full(3, 0.3), np.full(3, 2000.0), np.array([0.5, 0.5, 0.5]))
    w = np.array([3000.0 * 0.5, 11300.0 * 0.8, 800.0 * 0.01]) * V
    out = split_mass(w, f, V, b)
    np.testing.assert_allclose(out.alpha, [0.5, 0.8, 0.01], rtol=1e-14)
    np.testing.assert_allclose(out.rho, [3000.0, 11300.0, 800.0], rtol=1e-14)
    np.testing.assert_allclose(out.per_tet_mass(V), w, rtol=1e-15)
    with pytest.raises(ValueError, match="mass of tet 0"):
        split_mass(np.array([20000.0, 1, 1]) * V, f, V, b)


# --- penalty and modes ------------------------------------------------------------------------
def test_moment_penalty_value_and_gradient(ball):
    """The penalty is 0 at the reference, c Σ (r_i/s_i)² elsewhere, with gradient 2c Aᵀ(r/s²)."""
    A = moment_matrix(ball.vertices, ball.tets)
    m_ref = _reference_moments(ball)
    s = moment_scales(m_ref[0], body_size(ball.vertices))
    w_ref = torch.tensor(_mass_field(ball))
    assert float(moment_penalty(w_ref, A, m_ref, s, 3.0)) == pytest.approx(0.0, abs=1e-26)
    w = (w_ref * torch.linspace(0.5, 1.5, ball.num_tets, dtype=torch.float64)).requires_grad_(True)
    p = moment_penalty(w, A, m_ref, s, 3.0)
    p.backward()
    r = (A @ w.detach().numpy() - m_ref) / s
    assert float(p.detach()) == pytest.approx(3.0 * (r @ r), rel=1e-12)
    np.testing.assert_allclose(w.grad.numpy(), 6.0 * A.T @ (r / s), rtol=1e-10)


def test_moments_cli_json(capsys, tmp_path):
    """`rbadv moments SCENE --random 0 --json` prints only JSON with ten numbers per side."""
    from rbadv.cli.main import main

    assert main(["moments", "cubes", "--random", "0", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert len(rep["reference"]) == len(rep["adversarial"]) == 10 and rep["max_relative_error"] <= 1e-12


def _parse(argv):
    import argparse

    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    return p.parse_args(argv)


def test_moments_command_on_a_built_body(ball, capsys, tmp_path):
    """The command's own path with a body built here: `--random 4 --json` prints only JSON whose
    adversarial row matches the reference to 1e-12; `--material PATH` reads a saved field and shows
    its (unprojected) error; the text table has Table 1's columns."""
    b = MaterialBounds()
    ref = MaterialField.uniform(ball.num_tets, 1e10, 0.3, RHO)
    load = lambda name: (ball, ref, b)  # noqa: E731
    assert cmd.run(_parse(["ball", "--random", "4", "--json"]), load_body=load) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["columns"] == list(cmd.COLUMNS) and rep["max_relative_error"] <= 1e-12
    path = tmp_path / "f.npz"
    MaterialField.random(ball.num_tets, b, 9).save(path, b)
    assert cmd.run(_parse(["ball", "--material", str(path), "--json"]), load_body=load) == 0
    assert json.loads(capsys.readouterr().out)["max_relative_error"] > 0.1
    assert cmd.run(_parse(["ball", "--random", "4"]), load_body=load) == 0
    text = capsys.readouterr().out
    assert "I xx" in text and "adversarial" in text and "max relative error" in text
    bad = tmp_path / "short.npz"
    MaterialField.random(10, b, 9).save(bad, b)
    with pytest.raises(ValueError, match="expected shape"):  # rbadv.cli.main prints it on one line, exit code 2
        cmd.run(_parse(["ball", "--material", str(bad)]), load_body=load)
