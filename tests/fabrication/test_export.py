"""An assignment exported (rbadv.fabrication.export): every part closed and manifold to an
independent reader (trimesh), the manifest's moments recomputed from the surfaces equal to the
reference's, the 3MF and VTU readable, and the parts read back into the same object."""
from __future__ import annotations

import json

import numpy as np
import pytest

from rbadv.fabrication.assignment import assign_palette
from rbadv.fabrication.export import export_object, read_back
from rbadv.fabrication.regions import make_manifold, region_surface
from rbadv.fabrication.palette import load_palette
from rbadv.field.material_field import load_material
from rbadv.moments.matrix import body_size, moment_scales, relative_moment_errors


@pytest.fixture(scope="module")
def exported(tmp_path_factory, glass_ball_field):
    mesh, A, m_ref, fld = glass_ball_field(5)
    a = assign_palette(fld, load_palette("pla_tpu_steel"), mesh.vertices, mesh.tets, m_ref)
    out = tmp_path_factory.mktemp("export") / "obj"
    man = export_object(a, mesh.vertices, mesh.tets, m_ref, out, log=lambda m: None)
    return mesh, A, m_ref, a, out, man


def test_every_part_is_closed_and_manifold_to_trimesh(exported):
    import trimesh

    mesh, A, m_ref, a, out, man = exported
    files = [p["file"] for p in man["parts"]] + [b["file"] for p in man["parts"] for b in p.get("infill_bands", [])]
    assert len(files) >= 4
    for f in files + ["parts/outer.stl"]:
        m = trimesh.load(out / f, file_type="stl", force="mesh")  # vertices merged by position, as read
        assert m.is_watertight and m.is_winding_consistent and m.is_volume, f
        assert m.volume > 0, f


def test_the_manifest_moments_are_the_references(exported):
    mesh, A, m_ref, a, out, man = exported
    saved = json.loads((out / "manifest.json").read_text())
    assert saved["max_relative_error_printed_on_tets"] <= 1e-12  # one infill per band, re-fitted
    assert saved["max_relative_error_assigned"] <= 1e-12
    assert saved["max_relative_error_exported"] <= 1e-5  # the surfaces' (split vertices nudged), air inside
    assert saved["max_relative_error_stl_read_back"] <= 1e-5  # float32 coordinates
    assert saved["band_infill_fitted_to_moments"]
    total = np.zeros(10)
    for p in saved["parts"]:
        total += np.array(p["moments"])
    scales = moment_scales(m_ref[0], body_size(mesh.vertices))
    assert relative_moment_errors(total, np.array(saved["moments_exported_without_air"]), scales).max() <= 1e-13
    assert relative_moment_errors(total, m_ref, scales).max() > 1e-8  # the air is not nothing
    assert saved["counts"] == a.counts() or saved["tets_reassigned_for_manifold"] > 0


def test_threemf_and_vtu_read_back(exported):
    import meshio
    import trimesh

    mesh, A, m_ref, a, out, man = exported
    scene = trimesh.load(out / "object.3mf")
    assert sorted(scene.geometry) == sorted(p["name"] for p in man["parts"])
    vtu = meshio.read(out / "object.vtu")
    np.testing.assert_array_equal(vtu.cell_data["material"][0], np.load(out / "assignment.npz")["index"])
    assert (out / "cutaway.png").stat().st_size > 10_000


def test_the_parts_read_back_into_the_printed_object(exported):
    mesh, A, m_ref, a, out, man = exported
    fld, info = read_back(out, mesh.vertices, mesh.tets)
    np.testing.assert_array_equal(info["assignment"].index, np.load(out / "assignment.npz")["index"])
    printed, _ = load_material(out / "object_field.npz")
    for k in ("E", "nu", "rho", "alpha"):
        np.testing.assert_allclose(getattr(fld, k), getattr(printed, k), rtol=1e-15, atol=0)
    scales = moment_scales(m_ref[0], body_size(mesh.vertices))
    assert relative_moment_errors(A @ fld.per_tet_mass(mesh.volumes), m_ref, scales).max() <= 1e-12


def test_an_existing_folder_is_never_written_into_without_force(exported):
    mesh, A, m_ref, a, out, man = exported
    before = (out / "manifest.json").read_bytes()
    with pytest.raises(ValueError, match="exists and is not empty"):
        export_object(a, mesh.vertices, mesh.tets, m_ref, out, log=lambda m: None)
    assert (out / "manifest.json").read_bytes() == before


def test_regions_touching_at_an_edge_are_mended_and_at_a_vertex_split():
    """On a 4 x 4 x 4 grid of cubes: in one layer two opposite quadrants, between full layers, meet along
    the z axis, and around the axis' vertices they are joined through the layer, so splitting
    vertices cannot separate them: an edge in four faces, until make_manifold mends it. Regions that
    meet at vertices only are split there instead (closed bodies, no tet changed)."""
    import trimesh

    from rbadv.mesh.generators.grid import grid_tets, lattice_points
    from rbadv.mesh.tetmesh import orient_tets, signed_volumes

    pts = lattice_points([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], (4, 4, 4))
    tets = orient_tets(pts, grid_tets((4, 4, 4)))
    V = signed_volumes(pts, tets)
    c = pts[tets].mean(axis=1)
    column = ((c[:, 0] > 0) == (c[:, 1] > 0)) | (c[:, 2] > 0.5) | (c[:, 2] < 0.0)
    idx = np.where(column, 0, 1)
    v, f = region_surface(pts, tets, idx == 0)
    assert not trimesh.Trimesh(v, f, process=True).is_watertight  # before the mend
    fixed, changed = make_manifold(idx, pts, tets, [0, 1], V)
    assert changed > 0
    for k in (0, 1):
        v, f = region_surface(pts, tets, fixed == k)
        assert trimesh.Trimesh(v, f, process=True).is_watertight
    edge_only = (c[:, 0] > 0) == (c[:, 1] > 0)  # whole columns: the axis' vertices split
    corner = ((c > 0).all(axis=1) & (c < 0.5).all(axis=1)) | ((c < 0).all(axis=1) & (c > -0.5).all(axis=1))
    for touching in (edge_only, corner):
        idx = np.where(touching, 0, 1)
        assert make_manifold(idx, pts, tets, [0], V)[1] == 0
        v, f = region_surface(pts, tets, idx == 0)
        m = trimesh.Trimesh(v, f, process=True)
        assert m.is_watertight and m.is_volume and len(m.split(only_watertight=False)) == 2
    v, f = region_surface(pts, tets, edge_only, split=False)
    assert not trimesh.Trimesh(v, f, process=True).is_watertight  # what the split mends
