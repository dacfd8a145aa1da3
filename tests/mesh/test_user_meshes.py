"""Users' surface files (issue 18, item 5): welding UV-split vertices, refusing a scan with holes or
self-intersections with a line that says how to ask for a repair, and the repair itself (MeshFix,
then TetGen) through a scene's ``repair = true``. Small surfaces only (< 1,300 faces)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from rbadv.mesh.tetmesh import validate_mesh

from rbadv.mesh.io import load_surface
from rbadv.mesh.generators import from_surface_file, generate

CUBE_OBJ_WITH_UV_SEAMS = """# a closed cube whose texture coordinates split every corner vertex (as a UV unwrap does)
v -0.05 -0.05 -0.05
v 0.05 -0.05 -0.05
v 0.05 0.05 -0.05
v -0.05 0.05 -0.05
v -0.05 -0.05 0.05
v 0.05 -0.05 0.05
v 0.05 0.05 0.05
v -0.05 0.05 0.05
vt 0 0
vt 1 0
vt 1 1
vt 0 1
f 1/1 3/3 2/2
f 1/1 4/4 3/3
f 5/1 6/2 7/3
f 5/1 7/3 8/4
f 1/1 2/2 6/3
f 1/1 6/3 5/4
f 2/4 3/1 7/2
f 2/4 7/2 6/3
f 3/2 4/3 8/4
f 3/2 8/4 7/1
f 4/3 1/2 5/1
f 4/3 5/1 8/4
"""


def _sphere_with_holes(path, radius=0.05):
    """An icosphere (1,280 faces) with two patches of faces cut out: a scan with holes."""
    ico = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    c = ico.triangles_center
    keep = (np.linalg.norm(c - [radius, 0, 0], axis=1) > 0.25 * radius) & \
           (np.linalg.norm(c - [0, 0, -radius], axis=1) > 0.3 * radius)
    trimesh.Trimesh(ico.vertices, ico.faces[keep], process=False).export(path)
    return float(ico.volume)


def test_textured_obj_is_welded_before_the_watertight_check(tmp_path):
    """trimesh reads the UV-seamed cube as open (24 vertices, the library's behaviour this fix is
    for); the reader welds the coincident vertices, meshes the closed cube and records the weld."""
    path = tmp_path / "cube.obj"
    path.write_text(CUBE_OBJ_WITH_UV_SEAMS)
    plain = trimesh.load(str(path), force="mesh")
    assert len(plain.vertices) > 8 and not plain.is_watertight
    v, f, rec = load_surface(path)
    assert len(v) == 8 and len(f) == 12 and rec["vertices_welded"] == len(plain.vertices) - 8
    mesh = from_surface_file(path, target_tets=200)
    validate_mesh(mesh)
    assert mesh.volumes.sum() == pytest.approx(1e-3, rel=1e-9)
    assert mesh.metadata["surface"]["vertices_welded"] > 0 and not mesh.metadata["surface"]["repaired"]
    # the weld record survives the mesh cache
    cached = generate("file", path=str(path), target_tets=200, cache_dir=tmp_path / "c")
    again = generate("file", path=str(path), target_tets=200, cache_dir=tmp_path / "c")
    assert again.metadata == cached.metadata and again.metadata["surface"]["vertices_welded"] > 0


def test_scan_with_holes_is_refused_with_the_way_to_repair_it_and_repaired_on_request(tmp_path):
    """Without repair: ValueError naming the file, the open edges and ``repair = true``. With it:
    MeshFix closes the holes, TetGen meshes the result, and the volume changes by less than 1 %
    from the intact sphere's (both recorded)."""
    path = tmp_path / "scan.ply"
    intact = _sphere_with_holes(path)
    with pytest.raises(ValueError, match=r"scan\.ply: surface is not watertight.*open edges.*repair = true"):
        from_surface_file(path, target_tets=1500)
    mesh = generate("file", path=str(path), target_tets=4000, repair=True, cache_dir=tmp_path / "c")
    validate_mesh(mesh)
    rec = mesh.metadata["surface"]
    assert rec["repaired"] and rec["repair"]["boundary_edges_in"] > 0 and "pymeshfix" in rec["repair"]["tool"]
    assert rec["repair"]["faces_out"] > rec["faces_in_file"]
    assert abs(mesh.volumes.sum() - intact) / intact < 0.01
    assert abs(rec["tet_volume_change"]) < 1e-6  # TetGen keeps the repaired surface (to round-off)


def test_self_intersecting_surface_is_refused_not_a_crash(tmp_path):
    """A closed sphere with one vertex pushed through its far side: one part, closed, but
    intersecting itself (TetGen 0.8.4 aborts the process on it). Refused with the count of crossing
    triangles and the repair hint. Two overlapping spheres in one file are refused as separate
    parts, with repair too (MeshFix would keep only one of them)."""
    ico = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    v = np.array(ico.vertices)
    v[0] *= -1.6
    path = tmp_path / "poked.stl"
    trimesh.Trimesh(v, ico.faces, process=False).export(path)
    with pytest.raises(ValueError, match=r"triangles intersect another.*repair = true"):
        from_surface_file(path, target_tets=500)
    a = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    b = a.copy()
    b.apply_translation([0.05, 0, 0])
    path = tmp_path / "two.stl"
    trimesh.util.concatenate([a, b]).export(path)
    for repair in (False, True):
        with pytest.raises(ValueError, match="separate parts"):
            from_surface_file(path, target_tets=500, repair=repair)


def test_repair_in_a_scene_mesh_table(tmp_path):
    """``repair = true`` in a scene's mesh table reaches the file generator; a wrong type is named."""
    from rbadv.scene import load_scene
    from rbadv.scene.build import template_mesh
    from tinyscene import TINY_SCENE

    _sphere_with_holes(tmp_path / "scan.ply")
    text = TINY_SCENE.format(alpha="true", objective='kind = "divergence"').replace(
        'mesh = { generator = "sphere", radius = 0.05, target_tets = 80 }',
        'mesh = { generator = "file", path = "scan.ply", target_tets = 4000, repair = REPAIR }')
    for value, ok in (("true", True), ("false", False), ('"yes"', False)):
        scene_file = tmp_path / f"scan-{ok}-{len(value)}.toml"
        scene_file.write_text(text.replace("REPAIR", value))
        scene = load_scene(scene_file)
        if ok:
            assert template_mesh(scene, "ball").metadata["surface"]["repaired"]
        else:
            with pytest.raises(ValueError, match="repair") as info:
                template_mesh(scene, "ball")
            assert str(info.value).startswith(str(scene_file))
