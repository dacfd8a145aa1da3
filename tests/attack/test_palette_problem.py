"""The attack over a palette (rbadv.attack.palette_problem): every evaluation is a buildable object
with the reference's ten moments, and its gradient (through the infill's moment projection and
Gibson-Ashby) matches finite differences with the step schedule replayed."""
from __future__ import annotations

import numpy as np

from rbadv.attack.config import AttackConfig
from rbadv.attack.run import initial_field, make_problem


def test_palette_problem_gradient_and_moments(tiny_scene):
    cfg = AttackConfig(scene=tiny_scene, size="small", seed=1, palette="pla_steel", step_control="frozen")
    cfg.validate()
    p = make_problem(cfg)
    x = initial_field(p, cfg)
    n = int(p.infilled.sum())
    assert p.shape == (n, 1) and n > 0 and np.abs(x).max() < 1.0
    ev = p.evaluate(x, gradients=True)
    assert ev.max_moment_residual <= 1e-12
    rng = np.random.default_rng(3)
    d = rng.standard_normal(x.shape)
    d /= np.abs(d).max()
    eps = 1e-3  # central; smaller steps meet the Newton tolerance's noise (1e-5: 6e-5 relative)
    fd = (p.evaluate(x + eps * d, schedule=ev.schedule).reward - p.evaluate(x - eps * d, schedule=ev.schedule).reward) / (2 * eps)
    adj = float((ev.gradient * d).sum())
    assert abs(fd) > 1e-6 and abs(adj - fd) <= 1e-5 * abs(fd), (adj, fd)
    ev2 = p.evaluate(np.clip(x + 0.3 * d, -1, 1))
    assert ev2.max_moment_residual <= 1e-12
    phi = p.infill_from_field(ev2.field)
    assert (phi[p.infilled] >= p.palette.infill_min - 1e-12).all() and (phi <= 1 + 1e-12).all()


def test_a_palette_attack_run_leaves_an_object_export_takes_as_it_is(tiny_scene, tmp_path):
    from rbadv.attack.run import run_attack
    from rbadv.cli.main import main
    from rbadv.fabrication.export import palette_of_file

    cfg = AttackConfig(scene=tiny_scene, size="small", seed=1, palette="pla_steel", iterations=2)
    summary = run_attack(cfg, tmp_path / "run", progress=False, evaluate=False, log=lambda m: None)
    run = tmp_path / "run"
    assert summary["fields"] == ["infill"] and summary["best"]["max_moment_residual"] <= 1e-12
    assert palette_of_file(run / "best_field.npz") == "pla_steel"
    own = np.load(run / "best_assignment.npz")
    assert main(["export", str(run), "--out", str(tmp_path / "obj")]) == 0  # the run's own palette
    exported = np.load(tmp_path / "obj" / "assignment.npz")
    np.testing.assert_array_equal(exported["index"], own["index"])
    np.testing.assert_allclose(exported["infill"], own["infill"], rtol=0, atol=0)
    assert main(["export", str(run), "--palette", "pla_tpu_steel", "--out", str(tmp_path / "o2")]) == 2


def test_the_command_line_runs_a_palette_attack_at_fine_unless_told():
    import argparse

    from rbadv.attack.options import add_arguments, config_from_args

    p = argparse.ArgumentParser()
    add_arguments(p)
    cfg, _ = config_from_args(p.parse_args(["ball", "--size", "small", "--palette", "pla_steel"]))
    assert cfg.accuracy == "fine"
    cfg, _ = config_from_args(p.parse_args(["ball", "--size", "small", "--palette", "pla_steel", "--accuracy",
                                            "default"]))
    assert cfg.accuracy == "default"
    cfg, _ = config_from_args(p.parse_args(["ball", "--size", "small"]))
    assert cfg.accuracy == "default" and cfg.palette is None
