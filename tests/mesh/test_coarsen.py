"""Users' surfaces too fine for their target (issue 35): coarsened to the target with the change
measured and bounded, given in other units, re-centred, and refused with one line where they
cannot be used. Generated surfaces only (a 20k-face scan with holes is the largest)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from rbadv.mesh.coarsen import hausdorff, surface_moments, tet_moments
from rbadv.mesh.generators import from_surface_file
from rbadv.mesh.tetgen import tetrahedralize_bounded


def _ellipsoid(subdivisions=5, axes=(0.06, 0.045, 0.035)):
    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return np.asarray(ico.vertices) * np.asarray(axes), np.asarray(ico.faces)


def _fine_scan(path, unit=1.0):
    """An ellipsoid of 20,480 faces with two holes cut into it (a scan), coordinates / ``unit``."""
    v, f = _ellipsoid()
    c = v[f].mean(1)
    keep = (np.linalg.norm(c - [0.06, 0, 0], axis=1) > 0.012) & (np.linalg.norm(c - [0, 0, -0.035], axis=1) > 0.01)
    trimesh.Trimesh(v / unit, f[keep], process=False).export(path)
    return v, f


def test_uniform_fill_moments_of_a_surface_and_its_tet_mesh_agree():
    """The divergence-theorem moments of a box's surface are the analytic ones, and a tet mesh of
    the same surface has the same ten moments (both integrate the same polyhedron exactly)."""
    box = trimesh.creation.box(extents=(0.2, 0.1, 0.05))
    v = np.asarray(box.vertices) + [0.3, -0.1, 0.02]
    f = np.asarray(box.faces)
    m, first, second = surface_moments(v, f)
    assert m == pytest.approx(0.2 * 0.1 * 0.05, rel=1e-12)
    np.testing.assert_allclose(first / m, [0.3, -0.1, 0.02], atol=1e-12)
    central = second / m - np.outer(first / m, first / m)
    np.testing.assert_allclose(np.diag(central), np.array([0.2, 0.1, 0.05]) ** 2 / 12, rtol=1e-9)
    mesh = tetrahedralize_bounded(v, f, 1e-5)
    mt, ft, st = tet_moments(mesh)
    assert mt == pytest.approx(m, rel=1e-10)
    np.testing.assert_allclose(ft, first, rtol=1e-10)
    np.testing.assert_allclose(st, second, rtol=1e-9, atol=1e-18)


def test_hausdorff_of_two_concentric_spheres_is_their_gap():
    ico = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    v, f = np.asarray(ico.vertices), np.asarray(ico.faces)
    # vertex to the other surface: 0.1 to its vertex, a little less to the faces around it
    assert 0.095 < hausdorff(v, f, 1.1 * v, f) <= 0.1 + 1e-12
    assert hausdorff(v, f, v, f) < 1e-12


def test_fine_scan_is_repaired_coarsened_to_the_target_and_the_change_recorded(tmp_path, capsys):
    path = tmp_path / "scan.ply"
    v, f = _fine_scan(path)
    mesh = from_surface_file(path, target_tets=2000, repair=True)
    assert abs(mesh.num_tets - 2000) <= 0.15 * 2000
    rec = mesh.metadata["surface"]
    assert rec["repaired"] and rec["coarsening"]["faces_in"] > 20_000 > 5 * rec["coarsening"]["faces_out"]
    ch = rec["change"]
    # the change is measured against the surface as read and repaired (its holes filled flat)
    from rbadv.mesh.io import load_surface

    vr, fr, _ = load_surface(path, repair=True)
    assert 0 < ch["hausdorff_rel"] <= 0.01
    assert ch["hausdorff_rel"] == pytest.approx(hausdorff(vr, fr, *_surface(mesh)) / ch["diagonal_m"], rel=1e-9)
    m0, _, _ = surface_moments(v, f)
    assert abs(ch["volume_change"]) < 0.02 and abs(ch["moments"]["mass_change"]) < 0.02
    assert ch["moments"]["second_moment_change"] < 0.03 and ch["moments"]["com_shift"] < 1e-3
    np.testing.assert_allclose(rec["size_m"], [0.12, 0.09, 0.07], rtol=0.03)  # the +x hole is filled flat
    err = capsys.readouterr().err
    assert "coarsened" in err and "Hausdorff" in err and "m" in err.splitlines()[-1]


def _surface(mesh):
    from rbadv.mesh.tetmesh import surface_mesh

    return surface_mesh(mesh.vertices, mesh.tets)


def test_coarsening_beyond_the_hausdorff_bound_is_refused_with_one_line(tmp_path):
    path = tmp_path / "scan.ply"
    _fine_scan(path)
    with pytest.raises(ValueError, match=r"^max_hausdorff: coarsening .*scan.ply to 1200 tets moves its surface by"
                                         r" [0-9.]+% of its diagonal \(allowed: <= 0.01%"):
        from_surface_file(path, target_tets=1200, repair=True, max_hausdorff=1e-4)


def test_without_coarsening_a_fine_surface_is_out_of_reach(tmp_path):
    v, f = _ellipsoid(subdivisions=4)
    path = tmp_path / "fine.stl"
    trimesh.Trimesh(v, f).export(path)
    with pytest.raises(ValueError, match="target_tets: 300 is out of reach"):
        from_surface_file(path, target_tets=300, coarsen=False)


def test_units_scale_and_centre(tmp_path, capsys):
    """A surface in millimetres meshes in metres; ``scale`` multiplies; ``center`` moves the uniform
    fill's centre of mass to the origin; the size in metres is recorded and printed."""
    v, f = _ellipsoid(subdivisions=2)
    path = tmp_path / "part_mm.stl"
    trimesh.Trimesh(1000 * (v + [0.2, 0.0, 0.1]), f).export(path)
    mesh = from_surface_file(path, target_tets=1500, units="mm")
    np.testing.assert_allclose(mesh.metadata["surface"]["size_m"], [0.12, 0.09, 0.07], rtol=1e-6)
    assert "0.12 x 0.09 x 0.07 m" in capsys.readouterr().err
    m, first, _ = tet_moments(mesh)
    np.testing.assert_allclose(first / m, [0.2, 0.0, 0.1], atol=1e-6)
    centred = from_surface_file(path, target_tets=1500, units="mm", scale=2.0, center=True)
    m, first, _ = tet_moments(centred)
    np.testing.assert_allclose(first / m, 0.0, atol=1e-9)
    np.testing.assert_allclose(centred.metadata["surface"]["size_m"], [0.24, 0.18, 0.14], rtol=1e-6)


@pytest.mark.parametrize("kwargs, match", [
    (dict(units="furlong"), r"^units: 'furlong' is not a length unit \(allowed: m, cm, mm, in, ft\)"),
    (dict(scale=0.0), r"^scale: 0.0 out of range"),
    (dict(scale=-1.0), r"^scale: -1.0 out of range"),
    (dict(max_hausdorff=2.0), r"^max_hausdorff: 2.0 out of range"),
    (dict(center="yes"), r"^center: 'yes' is not true/false"),
    (dict(coarsen=1), r"^coarsen: 1 is not true/false"),
])
def test_bad_parameters_are_named(tmp_path, kwargs, match):
    v, f = _ellipsoid(subdivisions=1)
    path = tmp_path / "s.stl"
    trimesh.Trimesh(v, f).export(path)
    with pytest.raises(ValueError, match=match):
        from_surface_file(path, target_tets=200, **kwargs)


def test_not_a_surface_and_several_parts_are_refused(tmp_path):
    text = tmp_path / "notes.obj"
    text.write_text("this is not a mesh\n")
    with pytest.raises(ValueError, match="notes.obj"):
        from_surface_file(text, target_tets=200)
    a = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    b = a.copy()
    b.apply_translation([0.2, 0, 0])
    path = tmp_path / "two.stl"
    trimesh.util.concatenate([a, b]).export(path)
    with pytest.raises(ValueError, match=r"two.stl: 2 separate parts \(320, 320 faces\) \(allowed: one connected"):
        from_surface_file(path, target_tets=400)


def test_units_in_a_scene_mesh_table(tmp_path):
    """``units`` in a scene's mesh table reaches the file generator (and a bad one names the file)."""
    from rbadv.scene import load_scene
    from rbadv.scene.build import template_mesh
    from tinyscene import TINY_SCENE

    v, f = _ellipsoid(subdivisions=2, axes=(0.05, 0.05, 0.05))
    trimesh.Trimesh(1000 * v, f).export(tmp_path / "ball_mm.stl")
    text = TINY_SCENE.format(alpha="true", objective='kind = "divergence"').replace(
        'mesh = { generator = "sphere", radius = 0.05, target_tets = 80 }',
        'mesh = { generator = "file", path = "ball_mm.stl", target_tets = 1500, units = UNITS }')
    (tmp_path / "ok.toml").write_text(text.replace("UNITS", '"mm"'))
    mesh = template_mesh(load_scene(tmp_path / "ok.toml"), "ball")
    np.testing.assert_allclose(mesh.metadata["surface"]["size_m"], 0.1, rtol=1e-3)
    (tmp_path / "bad.toml").write_text(text.replace("UNITS", '"yd"'))
    with pytest.raises(ValueError, match=r"bad.toml: bodies.ball.mesh: units: 'yd'"):
        template_mesh(load_scene(tmp_path / "bad.toml"), "ball")


def test_axes_and_per_axis_scale(tmp_path):
    """``axes`` turns the file's axes into the body's (a rotation; a mirror is refused) before the
    per-axis ``scale``."""
    v, f = _ellipsoid(subdivisions=2)  # semi-axes 0.06, 0.045, 0.035 along x, y, z
    path = tmp_path / "e.stl"
    trimesh.Trimesh(v, f).export(path)
    mesh = from_surface_file(path, target_tets=1500, axes=["z", "x", "y"], scale=[1.0, 1.25, 1.5])
    np.testing.assert_allclose(mesh.metadata["surface"]["size_m"], [0.07, 0.15, 0.135], rtol=1e-6)
    turned = from_surface_file(path, target_tets=1500, axes=["-y", "x", "z"])
    np.testing.assert_allclose(turned.metadata["surface"]["size_m"], [0.09, 0.12, 0.07], rtol=1e-6)
    for axes, match in ((["y", "x", "z"], "mirrors the body"), (["x", "x", "z"], "uses an axis twice"),
                        (["x", "y"], r"allowed: three of x, y, z"), (["x", "y", "w"], r"allowed: three of x, y, z")):
        with pytest.raises(ValueError, match=rf"^axes: .*{match}"):
            from_surface_file(path, target_tets=1500, axes=axes)
    with pytest.raises(ValueError, match=r"^scale: \[1.0, 2.0\] \(allowed: one factor, or three"):
        from_surface_file(path, target_tets=1500, scale=[1.0, 2.0])
