"""Mesh generators: paper counts, validity, geometry, determinism, cache, errors."""
from __future__ import annotations

import numpy as np
import pytest

from rbadv.mesh.tetmesh import TetMesh, orient_tets, validate_mesh
from rbadv.mesh.generators import (
    DEFAULT_BOUND, QualityBound, bat, bat_handle_vertices, box, bunny, check_quality,
    from_surface_file, generate, sphere, star, tet_quality,
)
from rbadv.mesh.generators.implicit import marching_tetrahedra
from rbadv.mesh.tetgen import surface_volume, tetrahedralize_bounded
from rbadv.mesh.generators.surfaces import box_surface, geodesic_sphere, revolve_profile, star_prism

PAPER = {  # name -> (paper verts, paper tets)
    "sphere": (1820, 9056),
    "box": (2167, 10164),
    "star": (440, 1506),
    "bunny": (699, 2274),
    "bat": (2214, 9098),
}


@pytest.fixture(scope="module")
def paper_meshes() -> dict[str, TetMesh]:
    """Each paper mesh generated once at its default parameters (no cache)."""
    return {name: generate(name, use_cache=False) for name in list(PAPER) + ["baseball"]}


def moments(mesh: TetMesh):
    """Volume [m^3], centroid (3,) [m] and second moment about the origin (3, 3) [m^5] of a
    unit-density mesh (DESIGN section 6)."""
    w = mesh.volumes
    x = mesh.vertices[mesh.tets]
    s = x.sum(1)
    m2 = np.einsum("t,tij->ij", w, np.einsum("tai,taj->tij", x, x) + np.einsum("ti,tj->tij", s, s)) / 20
    m0 = w.sum()
    return m0, (w[:, None] * s).sum(0) / 4 / m0, m2


def inertia_about_centroid(mesh: TetMesh) -> np.ndarray:
    """Unit-density inertia tensor (3, 3) about the centroid."""
    m0, c, m2 = moments(mesh)
    cov = m2 - m0 * np.outer(c, c)
    return np.trace(cov) * np.eye(3) - cov


@pytest.mark.parametrize("name", list(PAPER))
def test_paper_counts_validity_and_quality(paper_meshes, name):
    """Every paper mesh hits its tet count within ±15 %, validates and meets the quality bound."""
    mesh = paper_meshes[name]
    verts, tets = PAPER[name]
    assert abs(mesh.num_tets - tets) <= 0.15 * tets
    validate_mesh(mesh)
    q = tet_quality(mesh)
    assert q.min() >= DEFAULT_BOUND.min_quality
    assert (q < DEFAULT_BOUND.sliver_threshold).mean() <= DEFAULT_BOUND.max_poor_fraction
    assert mesh.vertices.dtype == np.float64 and mesh.tets.dtype == np.int64


def test_sphere_is_inscribed(paper_meshes):
    """The ball's volume lies slightly below 4/3 pi r^3 and no vertex lies outside r."""
    mesh = paper_meshes["sphere"]
    exact = 4 / 3 * np.pi * 0.121**3
    vol = mesh.volumes.sum()
    assert 0.98 * exact < vol < exact
    assert np.linalg.norm(mesh.vertices, axis=1).max() <= 0.121 * (1 + 1e-12)
    _, c, _ = moments(mesh)
    assert np.linalg.norm(c) < 1e-6


def test_cube_volume_inertia_and_frame(paper_meshes):
    """The 5 cm cube is centred, has the exact volume and the exact box inertia."""
    mesh = paper_meshes["box"]
    np.testing.assert_allclose(mesh.vertices.min(0), -0.025, atol=1e-15)
    np.testing.assert_allclose(mesh.vertices.max(0), 0.025, atol=1e-15)
    assert mesh.volumes.sum() == pytest.approx(0.05**3, rel=1e-12)
    inertia = inertia_about_centroid(mesh)
    np.testing.assert_allclose(inertia, np.eye(3) * 0.05**3 * 2 * 0.05**2 / 12, rtol=1e-10, atol=1e-20)


@pytest.mark.parametrize("method", ["auto", "tetgen"])
def test_bar_box(method):
    """A non-cubic bar meets a small target and keeps its exact volume with both methods."""
    mesh = box(size=(0.1, 0.02, 0.02), target_tets=500, method=method)
    validate_mesh(mesh)
    assert abs(mesh.num_tets - 500) <= 75
    assert mesh.volumes.sum() == pytest.approx(0.1 * 0.02 * 0.02, rel=1e-10)
    np.testing.assert_allclose(mesh.vertices.max(0), [0.05, 0.01, 0.01], atol=1e-15)


def test_star_radius_area_and_fivefold_symmetry(paper_meshes):
    """The star reaches radius 1 m at five tips 72 degrees apart, has the analytic volume
    and (five-fold symmetry) an isotropic in-plane inertia."""
    mesh = paper_meshes["star"]
    v = mesh.vertices
    r = np.hypot(v[:, 0], v[:, 1])
    assert r.max() == pytest.approx(1.0, abs=1e-12)
    tips = np.sort(np.mod(np.degrees(np.arctan2(v[r > 1 - 1e-9, 1], v[r > 1 - 1e-9, 0])), 360))
    np.testing.assert_allclose(tips, np.repeat([0, 72, 144, 216, 288], 2), atol=1e-9)  # top and bottom
    area = 5 * 1.0 * 0.4 * np.sin(np.pi / 5)
    assert mesh.volumes.sum() == pytest.approx(area * 0.1, rel=1e-10)
    inertia = inertia_about_centroid(mesh)
    assert inertia[0, 0] == pytest.approx(inertia[1, 1], rel=1e-9)
    assert abs(inertia[0, 1]) < 1e-9 * inertia[0, 0]
    assert np.ptp(v[:, 2]) == pytest.approx(0.1)


def test_bunny_is_asymmetric_and_sized(paper_meshes):
    """The bunny is 0.3-0.5 m long, its three principal moments differ and its centre of
    mass is off the bounding-box centre (the origin)."""
    mesh = paper_meshes["bunny"]
    extent = np.ptp(mesh.vertices, axis=0)
    assert 0.3 <= extent.max() <= 0.5
    np.testing.assert_allclose((mesh.vertices.min(0) + mesh.vertices.max(0)) / 2, 0, atol=1e-12)
    moments_ = np.linalg.eigvalsh(inertia_about_centroid(mesh))
    gaps = np.diff(moments_) / moments_.max()
    assert (gaps > 0.05).all()
    _, c, _ = moments(mesh)
    assert np.linalg.norm(c) > 0.01
    # no mirror symmetry in y either: the ears differ
    assert abs(c[1]) > 1e-3


def test_bat_shape_and_handle_vertices(paper_meshes):
    """The bat runs 0.84 m along +x, grip 0.012 m, barrel 0.033 m; its 14 handle vertices
    are distinct surface vertices at the knob end, chosen deterministically."""
    mesh = paper_meshes["bat"]
    v = mesh.vertices
    assert v[:, 0].min() == pytest.approx(0.0, abs=1e-12)
    assert v[:, 0].max() == pytest.approx(0.84, abs=1e-12)
    radial = np.hypot(v[:, 1], v[:, 2])
    assert radial.max() == pytest.approx(0.033, rel=1e-6)
    grip = (v[:, 0] > 0.1) & (v[:, 0] < 0.25)
    assert radial[grip].max() == pytest.approx(0.012, rel=0.01)
    ids = bat_handle_vertices(mesh)
    assert ids.shape == (14,) and len(np.unique(ids)) == 14
    assert np.isin(ids, mesh.surface_vertices).all()
    assert (v[ids, 0] < 0.01).all()
    np.testing.assert_array_equal(ids, bat_handle_vertices(mesh, count=14))
    with pytest.raises(ValueError, match="count"):
        bat_handle_vertices(mesh, count=0)


@pytest.mark.parametrize("target", [1500, 9098])
def test_bat_barrel_faces_on_the_swing_plane_are_vertical(target):
    """Where the bat meets a ball moving in its swing plane (the barrel's +-y sides), the
    surface is planar quads with normals in the x-y plane: a zig-zag of tilted triangles there
    would send the rigid engines' single-contact ball out of the plane (docs/scenes.md#bat)."""
    mesh = bat(target_tets=target)
    V, F = mesh.vertices, mesh.faces
    c = V[F].mean(1)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    barrel = (c[:, 0] > 0.62) & (c[:, 0] < 0.8)
    side = barrel & (np.abs(c[:, 2]) < 0.2 * np.abs(c[:, 1]))  # within ~11 degrees of +-y
    assert side.sum() >= 8 and (c[side, 1] > 0).any() and (c[side, 1] < 0).any()
    assert np.abs(n[side, 2]).max() < 1e-9


def test_baseball(paper_meshes):
    """The baseball is a few-hundred-tet ball of radius 0.037 m."""
    mesh = paper_meshes["baseball"]
    assert 100 <= mesh.num_tets <= 1000
    assert np.linalg.norm(mesh.vertices, axis=1).max() == pytest.approx(0.037, rel=1e-9)
    validate_mesh(mesh)


@pytest.mark.parametrize("name", ["sphere", "box", "star", "bat", "baseball", "bunny"])
def test_generation_is_deterministic(paper_meshes, name):
    """Generating a mesh again gives bit-identical arrays."""
    again = generate(name, use_cache=False)
    np.testing.assert_array_equal(again.vertices, paper_meshes[name].vertices)
    np.testing.assert_array_equal(again.tets, paper_meshes[name].tets)


def test_cache_round_trip(tmp_path):
    """A cache miss writes one .npz; a hit returns identical arrays; defaults filled in
    explicitly hit the same entry; other parameters make another entry."""
    first = generate("sphere", target_tets=2000, cache_dir=tmp_path)
    files = sorted(tmp_path.glob("*.npz"))
    assert len(files) == 1 and files[0].name.startswith("sphere-")
    hit = generate("sphere", radius=0.121, target_tets=2000, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 1
    np.testing.assert_array_equal(hit.vertices, first.vertices)
    np.testing.assert_array_equal(hit.tets, first.tets)
    np.testing.assert_array_equal(first.tets, sphere(target_tets=2000).tets)
    generate("sphere", target_tets=3000, cache_dir=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 2
    assert not list(tmp_path.glob("*.tmp"))


def test_from_surface_file(tmp_path):
    """A trimesh-written OBJ is tetrahedralised to the target with its volume kept, and
    the cache notices when the file's content changes."""
    import trimesh

    path = tmp_path / "ball.obj"
    surface = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    surface.export(path)
    mesh = from_surface_file(path, target_tets=2000)
    validate_mesh(mesh)
    assert abs(mesh.num_tets - 2000) <= 300
    assert mesh.volumes.sum() == pytest.approx(surface.volume, rel=1e-6)  # OBJ keeps ~8 digits
    cached = generate("file", path=str(path), target_tets=2000, cache_dir=tmp_path / "c")
    np.testing.assert_array_equal(cached.tets, mesh.tets)
    trimesh.creation.icosphere(subdivisions=2, radius=0.2).export(path)
    bigger = generate("file", path=str(path), target_tets=2000, cache_dir=tmp_path / "c")
    assert len(list((tmp_path / "c").glob("*.npz"))) == 2
    assert bigger.volumes.sum() > 7 * mesh.volumes.sum()


@pytest.mark.parametrize(
    "call, field",
    [
        (lambda: generate("cone"), "name"),
        (lambda: generate("sphere", radious=1.0), "radious"),
        (lambda: generate("file", target_tets=100), "path"),
        (lambda: sphere(radius=-1.0), "radius"),
        (lambda: sphere(radius=float("nan")), "radius"),
        (lambda: sphere(target_tets=10), "target_tets"),
        (lambda: sphere(target_tets=1000.0), "target_tets"),
        (lambda: bunny(target_tets=True), "target_tets"),
        (lambda: box(size=(0.1, 0.2)), "size"),
        (lambda: box(size=(0.1, -0.2, 0.1)), "size[1]"),
        (lambda: box(method="voxel"), "method"),
        (lambda: box(size=(1.0, 0.01, 0.01), target_tets=100), "target_tets"),
        (lambda: star(points=2), "points"),
        (lambda: star(thickness=2.0), "thickness"),
        (lambda: bat(length="long"), "length"),
        (lambda: from_surface_file("/nonexistent/x.obj", 100), "path"),
    ],
)
def test_bad_parameters_raise_value_error_naming_them(call, field):
    """Bad names, parameters and values raise ValueError naming the field and what is allowed."""
    with pytest.raises(ValueError, match="allowed") as info:
        call()
    assert str(info.value).startswith(field)


def test_tet_quality_metrics():
    """Both metrics give 1 for the regular tet, ~0 for a flat one, < 0 for an inverted one."""
    regular = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float)
    flat = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 1e-6]], float)
    one = np.array([[0, 1, 2, 3]])
    good, sliver = TetMesh(regular, orient_tets(regular, one)), TetMesh(flat, orient_tets(flat, one))
    inverted = TetMesh(regular, good.tets[:, [0, 2, 1, 3]])
    for metric in ("radius_ratio", "mean_ratio"):
        assert tet_quality(good, metric)[0] == pytest.approx(1.0, abs=1e-12)
        assert 0 < tet_quality(sliver, metric)[0] < 1e-3
        assert tet_quality(inverted, metric)[0] == pytest.approx(-1.0, abs=1e-12)
    with pytest.raises(ValueError, match="metric"):
        tet_quality(good, "aspect")
    mesh = sliver
    with pytest.raises(RuntimeError, match="radius ratio"):
        check_quality(mesh, QualityBound(min_quality=0.01, sliver_threshold=0.2, max_poor_fraction=1.0))


@pytest.mark.parametrize(
    "surface",
    [
        lambda: geodesic_sphere(1.0, 3),
        lambda: box_surface((1.0, 2.0, 3.0), (2, 3, 4)),
        lambda: star_prism(1.0, 0.4, 5, 0.1, 3, 2),
        lambda: revolve_profile(np.array([[0, 0], [0, 0.5], [1, 0.5], [2, 0.2], [2, 0]]), 0.2),
    ],
)
def test_surfaces_are_closed_and_outward(surface):
    """Every directed edge of a built surface appears once and its reverse once (closed,
    consistently oriented), and the enclosed volume is positive (outward)."""
    v, f = surface()
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    keys = {tuple(e) for e in directed.tolist()}
    assert len(keys) == len(directed)
    assert all((b, a) in keys for a, b in keys)
    assert surface_volume(v, f) > 0


def test_marching_tetrahedra_sphere():
    """Marching tetrahedra of a sphere's distance gives a closed genus-0 outward surface
    close to the sphere's volume."""
    from rbadv.mesh.tetmesh import unique_edges

    v, f = marching_tetrahedra(lambda p: np.linalg.norm(p, axis=1) - 1.0, [-1.3] * 3, [1.3] * 3, 0.1)
    assert len(v) - len(unique_edges(f)) + len(f) == 2
    assert surface_volume(v, f) == pytest.approx(4 / 3 * np.pi, rel=0.02)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len({tuple(e) for e in directed.tolist()}) == len(directed)


def test_tetgen_volume_bound_is_applied():
    """A smaller maximum tet volume gives more tets (rbadv.mesh.tetgen passes ``fixedvolume``
    with it, without which the tetgen wrapper ignores the bound)."""
    v, f = geodesic_sphere(0.1, 4)
    coarse = tetrahedralize_bounded(v, f, None)
    fine = tetrahedralize_bounded(v, f, 4 / 3 * np.pi * 0.1**3 / 2000)
    assert fine.num_tets > 3 * coarse.num_tets
    assert np.median(fine.volumes) <= 4 / 3 * np.pi * 0.1**3 / 2000  # TetGen applies it loosely


def test_bat_profile_parameters_are_checked_and_change_the_moments():
    """The bat's radii and taper (fitted to Table 1 in scenes/bat.toml) are parameters: named when
    out of range, and a wider barrel makes a heavier bat."""
    from rbadv.mesh.coarsen import tet_moments
    from rbadv.mesh.generators.bat import bat

    with pytest.raises(ValueError, match=r"^handle_radius: 0.03 out of range"):
        bat(handle_radius=0.03, target_tets=600)
    with pytest.raises(ValueError, match=r"^taper_start: 0.9 out of range"):
        bat(taper_start=0.9, target_tets=600)
    thin, wide = bat(target_tets=600), bat(barrel_radius=0.036, target_tets=600)
    assert tet_moments(wide)[0] > 1.1 * tet_moments(thin)[0]
