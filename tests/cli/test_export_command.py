"""``rbadv export RUN --palette P --out DIR`` end to end on the tiny scene, and its refusals."""
from __future__ import annotations

import json

import numpy as np

from rbadv.cli.main import main


def _run_folder(tmp_path, tiny_scene):
    from rbadv.field.material_field import MaterialField
    from rbadv.moments.matrix import moment_matrix
    from rbadv.moments.projection import project_material_field
    from rbadv.scene import load_scene
    from rbadv.scene.build import template_mesh

    scene = load_scene(tiny_scene)
    mesh = template_mesh(scene, scene.attacked_template, "small")
    m_ref = moment_matrix(mesh.vertices, mesh.tets) @ (2500.0 * mesh.volumes)
    fld, _ = project_material_field(MaterialField.random(mesh.num_tets, scene.bounds, seed=2), mesh.vertices,
                                    mesh.tets, scene.bounds, m_ref)
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(dict(scene=tiny_scene, size="small")))
    fld.save(run / "best_field.npz", scene.bounds)
    return run, mesh


def test_export_writes_the_object_and_evaluate_takes_it(tmp_path, tiny_scene, capsys):
    from rbadv.evaluation.material_input import resolve_material
    from rbadv.scene import load_scene

    run, mesh = _run_folder(tmp_path, tiny_scene)
    out = tmp_path / "obj"
    assert main(["export", str(run), "--palette", "pla_steel", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["all_watertight"] and summary["max_relative_error_assigned"] <= 1e-12
    man = json.loads((out / "manifest.json").read_text())
    assert man["max_relative_error_printed_on_tets"] <= 1e-12
    for f in ("object.3mf", "object.vtu", "object_field.npz", "cutaway.png", "assignment.npz"):
        assert (out / f).is_file(), f
    # the object's E (PLA infill down to 2.3e9 x 0.15^2 Pa, steel 2e11) leaves the tiny scene's search
    # box [1e6, 1e8]: evaluate checks it against the palette's range instead, and keeps the moments
    mi = resolve_material(load_scene(tiny_scene), str(out / "object_field.npz"), size="small")
    assert mi.max_relative_moment_error <= 1e-12 and "palette pla_steel" in mi.description
    assert mi.field.E.max() > 1e8
    # the round trip: the manifest's parts (STL) read back onto the mesh are the same object
    back = resolve_material(load_scene(tiny_scene), str(out / "manifest.json"), size="small")
    assert "read back" in back.description and back.max_relative_moment_error <= 1e-12
    for k in ("E", "nu", "rho", "alpha"):
        np.testing.assert_allclose(getattr(back.field, k), getattr(mi.field, k), rtol=1e-15, atol=0)


def test_export_refusals_are_one_line(tmp_path, tiny_scene, capsys):
    run, _ = _run_folder(tmp_path, tiny_scene)
    out = tmp_path / "obj"
    out.mkdir()
    (out / "keep.txt").write_text("a user's file")
    assert main(["export", str(run), "--palette", "pla_steel", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "exists and is not empty" in err[0]
    assert (out / "keep.txt").read_text() == "a user's file" and not (out / "manifest.json").exists()
    assert main(["export", str(run), "--palette", "nosuch", "--out", str(tmp_path / "o2")]) == 2
    assert "shipped: pla_steel, pla_tpu_steel" in capsys.readouterr().err
    assert main(["export", str(tmp_path), "--palette", "pla_steel", "--out", str(tmp_path / "o3")]) == 2
    assert "no config.json" in capsys.readouterr().err


def test_an_ordinary_field_outside_the_scene_bounds_is_still_refused(tmp_path, tiny_scene):
    import pytest

    from rbadv.evaluation.material_input import resolve_material
    from rbadv.field.material_field import MaterialField
    from rbadv.scene import load_scene

    run, mesh = _run_folder(tmp_path, tiny_scene)
    bad = MaterialField.uniform(mesh.num_tets, 2e11, 0.3, 2500.0)
    bad.save(tmp_path / "bad.npz")
    with pytest.raises(ValueError, match="E: .* outside the allowed range"):
        resolve_material(load_scene(tiny_scene), str(tmp_path / "bad.npz"), size="small")
    assert np.isfinite(bad.E).all()
