"""Structured starting fields (rbadv.field.structured): the rattle and the porous body."""
from __future__ import annotations

import numpy as np
import pytest

from rbadv.attack.config import AttackConfig
from rbadv.moments.matrix import body_size, moment_matrix, moment_scales, relative_moment_errors
from rbadv.scene import load_scene
from rbadv.scene.build import build_stage, template_mesh
from rbadv.scene.outcome import rigid_motion
from rbadv.field.structured import parse_spec, rattle_parts
from rbadv.evaluation.material_input import structured_field


def test_rattle_is_moment_exact_in_bounds_and_its_core_hangs_in_the_layer():
    ball = load_scene("ball")
    mesh = template_mesh(ball, "ball", "small")
    fld, rec = structured_field(ball, "small", "rattle:0.02")
    fld.validate(ball.bounds)
    V = mesh.volumes
    A = moment_matrix(mesh.vertices, mesh.tets)
    m_ref = A @ (np.full(mesh.num_tets, ball.templates["ball"].reference.rho) * V)
    errs = relative_moment_errors(A @ fld.per_tet_mass(V), m_ref, moment_scales(m_ref[0], body_size(mesh.vertices)))
    assert errs.max() < 1e-12 and rec.max_relative_error < 1e-12
    skin, layer, core = rattle_parts(mesh.tets, mesh.surface_vertices, len(mesh.vertices), 2)
    assert skin.any() and layer.any() and core.any() and not (skin & core).any()
    # no stiff strut: core and skin tets share no vertex
    assert not set(mesh.tets[skin].ravel()) & set(mesh.tets[core].ravel())
    E_lo, E_hi = ball.bounds.range("E")
    assert (fld.E[layer] == E_lo).all() and (fld.E[~layer] == E_hi).all()
    assert np.median(fld.alpha[layer]) < 0.03 and (fld.alpha[~layer] == 1.0).all()
    # the core is denser than the skin: the mass the layer lacks sits in the middle
    w = fld.rho * fld.alpha
    assert w[core].mean() > w[skin].mean() > 2500.0


@pytest.mark.parametrize("scene,size,spec,words", [
    ("star", "small", "rattle", "alpha = 1"),
    ("ball", "small", "rattle:2", "alpha_soft"),
    ("ball", "small", "rattle:0.02:4", "skin"),
    ("cubes", "small", "rattle", "outside the allowed range [800, 11300]"),
    ("star", "small", "porous", "alpha = 1"),
    ("bunny", "small", "porous:1e14", "E: 1e+14 outside the allowed range [2.5e+09, 6.5e+11] Pa"),
])
def test_rattle_refuses_what_it_cannot_build(scene, size, spec, words):
    with pytest.raises(ValueError, match=None) as ei:
        structured_field(load_scene(scene), size, spec)
    assert words in str(ei.value), str(ei.value)


def test_porous_is_uniform_with_the_reference_mass_per_volume():
    """porous: rho = rho_max, alpha = rho_ref / rho_max in every tet, so rho alpha and all ten
    moments are the reference's; the stiffness E alpha^3 is what changes."""
    cubes = load_scene("cubes")
    fld, rec = structured_field(cubes, "small", "porous")
    fld.validate(cubes.bounds)
    assert rec.max_relative_error < 1e-12
    assert np.allclose(fld.rho * fld.alpha, 2500.0, rtol=1e-12) and (fld.E == 2.5e9).all()
    assert np.allclose(fld.E * fld.alpha**3, 2.5e9 * (2500.0 / 11300.0) ** 3)


def test_rattle_specs_parse_and_reach_the_attack_config(tmp_path):
    assert parse_spec("rattle") == ("rattle", {})
    assert parse_spec("rattle:0.05:3") == ("rattle", {"alpha_soft": 0.05, "skin": 3})
    assert parse_spec("porous:1e10") == ("porous", {"E": 1e10})
    for bad in ("rattle:x", "shell:0.1", "rattle:0.1:2:9", "porous:1e10:2", "porous:soft"):
        with pytest.raises(ValueError):
            parse_spec(bad)
    AttackConfig("ball", init_field="rattle:0.02").validate()
    with pytest.raises(ValueError, match="init_field"):
        AttackConfig("ball", init_field="rattle:soft").validate()


def test_rattle_ball_rebounds_slower_off_the_backboard_plane():
    """The point of the rattle: at the construct's impact the skin stops, the core goes on, and
    the ball leaves with less momentum (small mesh, resolved impact: e 0.90, the scene's damped
    glass, -> 0.33)."""
    ball = load_scene("ball")
    fld, _ = structured_field(ball, "small", "rattle:0.02")
    out = {}
    for which, f in (("reference", None), ("rattle", fld)):
        sm = build_stage(ball, "construct", size="small")
        sim = sm.simulator("reference") if f is None else sm.simulator("adversarial", f)
        tr = sim.rollout(sm.steps)
        out[which] = rigid_motion(tr, 0).lin_vel[-1]
    v_in = 3.516  # the release's speed towards the board (normal -y)
    e_ref, e_rat = -out["reference"][1] / v_in, -out["rattle"][1] / v_in
    assert 0.85 < e_ref < 0.95 and e_rat < e_ref - 0.25, (e_ref, e_rat)


def test_simulate_takes_a_structured_spec_and_logs_it(tmp_path):
    """``rbadv simulate --material porous`` builds the field (no file to hash); the run's logs name
    the spec, and report.json is written before the logs."""
    from rbadv.cli.simulate import run_stage
    from rbadv.recording.mcap_log import read_mcap

    rep = run_stage("ball", "construct", "porous", size="small", out=tmp_path / "run", logs=True, progress=False)
    assert rep["error"] is None and rep["steps"] == rep["steps_planned"]
    assert (tmp_path / "run" / "report.json").exists() and (tmp_path / "run" / "simulation.mcap").exists()
    md = read_mcap(tmp_path / "run" / "simulation.mcap").metadata
    assert md["material"] == "porous" and "material_sha256" not in md
