"""Damping as an attack field: bounds, the normalised column, files, the scene's [bounds] viscosity,
the attack problem's gradient in it, and an attack that varies it alone."""
from __future__ import annotations

import numpy as np
import pytest

from rbadv.field.material_field import MaterialBounds, MaterialField, load_material

from tinyscene import TINY_SCENE

DAMPED_BOUNDS = dict(viscosity_min=1e2, viscosity_max=1e5)


def _tiny_damped(folder, *, eta=1e3, bounds="viscosity = [1e2, 1e5]"):
    """The tiny ball scene with a damped reference (eta [Pa s]) and the viscosity as a field."""
    text = TINY_SCENE.format(alpha="true", objective='kind = "divergence"')
    text = text.replace('reference = { E = 1e7, nu = 0.3, rho = 2500.0 }',
                        f'reference = {{ E = 1e7, nu = 0.3, rho = 2500.0, viscosity = {eta} }}')
    text = text.replace("optimise_alpha = true", f"optimise_alpha = true\n{bounds}")
    path = folder / "tiny-damped.toml"
    path.write_text(text)
    return str(path)


def test_bounds_make_the_viscosity_a_column():
    b = MaterialBounds(**DAMPED_BOUNDS)
    assert b.field_names == ("E", "nu", "rho", "alpha", "viscosity") and b.num_fields == 5
    assert MaterialBounds(optimise_alpha=False, **DAMPED_BOUNDS).field_names == ("E", "nu", "rho", "viscosity")
    assert MaterialBounds().field_names == ("E", "nu", "rho", "alpha")
    assert MaterialBounds.from_array(b.as_array()) == b
    assert MaterialBounds.from_array(MaterialBounds().as_array()) == MaterialBounds()  # old (8,) files
    with pytest.raises(ValueError, match=r"MaterialBounds\.viscosity: got \[10, 1\]"):
        MaterialBounds(viscosity_min=10.0, viscosity_max=1.0)


def test_normalised_round_trip_is_log_scaled():
    b = MaterialBounds(**DAMPED_BOUNDS)
    f = MaterialField.random(50, b, seed=1)
    assert f.viscosity is not None and f.viscosity.min() >= 1e2 and f.viscosity.max() <= 1e5
    x = f.to_normalised(b)
    assert np.allclose(MaterialField.from_normalised(x, b).viscosity, f.viscosity, rtol=1e-12)
    mid = MaterialField.from_normalised(np.zeros((1, 5)), b)
    assert np.isclose(mid.viscosity[0], np.sqrt(1e2 * 1e5))  # the geometric middle
    g = MaterialField.uniform(3, 1e9, 0.3, 2500.0)
    with pytest.raises(ValueError, match=r"material\.viscosity: missing"):
        g.validate(b)


def test_files_keep_the_viscosity(tmp_path):
    b = MaterialBounds(**DAMPED_BOUNDS)
    f = MaterialField.random(20, b, seed=2)
    f.save(tmp_path / "f.npz", b)
    g, gb = load_material(tmp_path / "f.npz")
    assert gb == b and np.array_equal(g.viscosity, f.viscosity)
    h = MaterialField.uniform(20, 1e9, 0.3, 2500.0)
    h.save(tmp_path / "h.npz")
    assert load_material(tmp_path / "h.npz")[0].viscosity is None


def test_scene_bounds_and_reference_viscosity(tmp_path):
    from rbadv.scene import load_scene
    from rbadv.scene.schema import SceneError

    sc = load_scene(_tiny_damped(tmp_path))
    assert sc.bounds.optimise_viscosity and sc.templates["ball"].reference.viscosity == 1e3
    with pytest.raises(SceneError, match=r"bounds\.viscosity: \[10000, 100000\] does not hold the attacked body's reference"
                                         r" viscosity 1000 Pa s"):
        load_scene(_tiny_damped(tmp_path, bounds="viscosity = [1e4, 1e5]"))
    with pytest.raises(SceneError, match=r"bodies\.ball\.reference\.viscosity: -1\.0 outside the allowed range"):
        load_scene(_tiny_damped(tmp_path, eta=-1.0))


@pytest.fixture(scope="module")
def damped_problem(tmp_path_factory):
    from rbadv.attack.problem import AttackProblem

    return AttackProblem(_tiny_damped(tmp_path_factory.mktemp("damped")), size="full")


@pytest.mark.parametrize("step_control", ["frozen", "differentiate"])
def test_problem_gradient_in_the_viscosity_column(damped_problem, step_control):
    """The reward's gradient along the viscosity column (interior values) against a central FD:
    with the schedule held, of the forward with the schedule replayed (measured 4e-7); with the
    step controller differentiated, of the adaptive forward (1.1e-5). The column changes no moment."""
    p = damped_problem
    p.step_control = step_control
    assert p.shape == (p.num_tets, 5)
    rng = np.random.default_rng(3)
    x = rng.uniform(-0.8, 0.8, size=p.shape)
    x[:, 3] = rng.uniform(0.5, 0.9, size=p.num_tets)
    ev = p.evaluate(x, gradients=True)
    d = np.zeros(p.shape)
    d[:, 4] = rng.standard_normal(p.num_tets)
    eps = 1e-4
    sched = ev.schedule if step_control == "frozen" else None
    fp = p.evaluate(x + eps * d, schedule=sched)
    fm = p.evaluate(x - eps * d, schedule=sched)
    fd = (fp.reward - fm.reward) / (2 * eps)
    adj = float((ev.gradient * d).sum())
    assert abs(fd) > 1e-12
    assert abs(adj - fd) < 1e-4 * abs(fd), (adj, fd)
    assert np.array_equal(fp.moments, fm.moments)


def test_damping_alone_keeps_the_other_columns(tmp_path, damped_problem):
    """``fields = ["viscosity"]``: two Adam updates move the viscosity column only; the other
    columns stay at the reference's normalised value (its values to the log map's round-off), so the
    field's moments are the reference's."""
    from rbadv.attack.run import run_attack
    from rbadv.attack.config import AttackConfig

    cfg = AttackConfig(scene=_tiny_damped(tmp_path), size="full", iterations=2, fields=["viscosity"], lr=0.2)
    s = run_attack(cfg, tmp_path / "run", progress=False, evaluate=False, log=lambda m: None)
    best = load_material(tmp_path / "run" / "best_field.npz")[0]
    final = load_material(tmp_path / "run" / "final_field.npz")[0]
    ref = damped_problem.reference_field
    for f in (best, final):
        for k in ("E", "nu", "rho", "alpha"):
            assert np.allclose(getattr(f, k), getattr(ref, k), rtol=1e-12, atol=0), k
    assert not np.allclose(final.viscosity, ref.viscosity)
    assert s["fields"] == ["E", "nu", "rho", "alpha", "viscosity"]


def test_fields_not_in_the_scene_are_refused(tmp_path):
    from rbadv.attack.run import run_attack
    from rbadv.attack.config import AttackConfig

    text = TINY_SCENE.format(alpha="true", objective='kind = "divergence"')
    path = tmp_path / "tiny.toml"
    path.write_text(text)
    cfg = AttackConfig(scene=str(path), size="full", iterations=1, fields=["viscosity"])
    with pytest.raises(ValueError, match=r"fields: viscosity not a field of .*tiny\.toml \(allowed: E, nu, rho, alpha"):
        run_attack(cfg, tmp_path / "run", progress=False, evaluate=False, log=lambda m: None)
    with pytest.raises(ValueError, match=r"fields: \['damping'\]"):
        AttackConfig(scene=str(path), fields=["damping"]).validate()


def test_stage_materials_carry_each_bodys_viscosity(tmp_path):
    """The reference run takes the template's viscosity, the stiff baseline its stiff_viscosity (or
    the rule), a field without a viscosity keeps the reference's; an undamped scene builds none."""
    from rbadv.scene import load_scene
    from rbadv.scene.build import build_stage
    from rbadv.scene.schema import stiff_viscosity

    sc = load_scene(_tiny_damped(tmp_path, bounds=""))
    sm = build_stage(sc, "construct", size="full")
    T = sm.model.num_tets
    ref = sm.material("reference")
    assert ref.damped and np.all(ref.viscosity.numpy() == 1e3)
    rule = 1e3 * (1e13 / 1e7) ** 0.6
    assert np.isclose(stiff_viscosity(sc.templates["ball"], sc.stiff), rule)
    assert np.allclose(sm.material("stiff").viscosity.numpy(), rule)
    fld = MaterialField.uniform(T, 2e7, 0.3, 2500.0)
    assert np.all(sm.material("adversarial", fld).viscosity.numpy() == 1e3)
    fld.viscosity = np.full(T, 5.0)
    assert np.all(sm.material("adversarial", fld).viscosity.numpy() == 5.0)
    text = TINY_SCENE.format(alpha="true", objective='kind = "divergence"')
    (tmp_path / "undamped.toml").write_text(text)
    sm0 = build_stage(load_scene(str(tmp_path / "undamped.toml")), "construct", size="full")
    assert sm0.material("reference").viscosity is None and sm0.material("stiff").viscosity is None
