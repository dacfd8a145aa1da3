"""``rbadv scene new drop`` (issue 35, item 3): a commented, valid scene for a user's own surface,
that the simulator runs, written without replacing a file, and refused with one line where the
input cannot be used."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from rbadv.cli.main import main
from rbadv.scene import load_scene


@pytest.fixture(scope="module")
def egg_mm(tmp_path_factory):
    """An egg-like ellipsoid of 80 x 56 x 40 mm, given in millimetres."""
    m = trimesh.creation.icosphere(subdivisions=3, radius=40.0)
    m.apply_scale([1.0, 0.7, 0.5])
    path = tmp_path_factory.mktemp("mesh") / "egg_mm.stl"
    m.export(path)
    return path


def test_new_drop_scene_is_valid_relative_and_runs(egg_mm, tmp_path, capsys):
    out = tmp_path / "scenes" / "egg.toml"
    out.parent.mkdir()
    rc = main(["scene", "new", "drop", "--mesh", str(egg_mm), "--units", "mm", "--material", "steel",
               "--target-tets", "1500", "--small-tets", "400", "--out", str(out)])
    assert rc == 0
    text = out.read_text()
    import re

    rel = re.search(r'path = "([^"]+)"', text).group(1)
    assert not rel.startswith("/") and (out.parent / rel).resolve() == egg_mm.resolve()  # relative to the file
    assert "# carbon steel" in text and 'units = "mm"' in text and "center = true" in text
    scene = load_scene(out)
    assert scene.templates["object"].reference.E == pytest.approx(2.0e11)
    assert scene.bounds.E_min == pytest.approx(2.0e10) and scene.bounds.E_max == pytest.approx(2.0e12)
    assert scene.outcome["rule"] == "direction"
    # the throw starts above the table whatever the tilt: the body's radius is below 0.05 m
    start = scene.construct.bodies[0].position
    assert 0.4 < start[2] < 0.45
    capsys.readouterr()
    rc = main(["simulate", str(out), "--stage", "construct", "--size", "small", "--no-logs", "--json",
               "--out", str(tmp_path / "run")])
    report = json.loads(capsys.readouterr().out)
    assert rc == 0 and report["error"] is None
    assert report["tets"] == pytest.approx(400, rel=0.15)
    assert report["min_det_F"] > 0.9 and report["min_distance_m"] > 0
    np.testing.assert_allclose(report["body_size_m"]["object"], [0.08, 0.056, 0.04], rtol=0.05)  # in metres


def test_new_scene_never_replaces_a_file_and_names_bad_input(egg_mm, tmp_path, capsys):
    out = tmp_path / "egg.toml"
    out.write_text("# mine\n")
    assert main(["scene", "new", "drop", "--mesh", str(egg_mm), "--units", "mm", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("rbadv: --out:") and "exists" in err[-1] and "--force" in err[-1]
    assert out.read_text() == "# mine\n"
    assert main(["scene", "new", "drop", "--mesh", str(tmp_path / "none.stl"), "--out", str(tmp_path / "a.toml")]) == 2
    assert "--mesh:" in capsys.readouterr().err and not (tmp_path / "a.toml").exists()
    assert main(["scene", "new", "drop", "--mesh", str(egg_mm), "--out", str(tmp_path / "a.txt")]) == 2
    assert "--out:" in capsys.readouterr().err
    # a coarsening beyond the asked bound is refused before anything is written
    rc = main(["scene", "new", "drop", "--mesh", str(egg_mm), "--units", "mm", "--small-max-hausdorff", "1e-5",
               "--out", str(tmp_path / "b.toml")])
    assert rc == 2 and "max_hausdorff" in capsys.readouterr().err and not (tmp_path / "b.toml").exists()
    with pytest.raises(SystemExit):
        main(["scene", "new", "drop", "--mesh", str(egg_mm), "--material", "unobtainium", "--out", str(tmp_path / "c.toml")])


def test_named_materials_are_physical():
    from rbadv.scene.template import MATERIALS

    for name, m in MATERIALS.items():
        assert 1e8 < m.E < 1e12 and 0 < m.nu < 0.5 and 500 < m.rho < 20000, name
        assert any(ch.isdigit() for ch in m.source), name  # a datasheet value is quoted
    assert np.isclose(MATERIALS["steel"].rho, 7850.0)
