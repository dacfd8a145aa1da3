"""The attack loop (rbadv.attack.run) and its CLI: Adam ascent, files written, checkpoints and resume.

Runs on the tiny test scene of test_gym_env (80 tets, 5 steps: well under a second per iteration); the
evaluation at the end is switched off (it runs the scene's long demo).
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from rbadv.attack.run import run_attack

from rbadv.attack.optimiser import Adam, step_size

from rbadv.attack.config import AttackConfig
from rbadv.cli.main import main as cli
from rbadv.field.material_field import load_material
from tinyscene import FILES


def test_adam_ascends_a_concave_quadratic():
    """Adam with the paper's betas climbs to the maximum of -(x - c)^2 per entry."""
    c = np.array([[0.3, -0.6], [0.1, 0.9]])
    x = np.zeros_like(c)
    opt = Adam(x.shape, lr=0.05, beta1=0.7, beta2=0.95)
    for _ in range(400):
        x = np.clip(x + opt.step(-2.0 * (x - c), 1e-8), -1, 1)
    assert np.abs(x - c).max() < 0.02


def test_step_size_schedule(tiny_scene, tmp_path):
    """lr_final decays the step on a cosine from lr (first iteration) to lr_final (last); without
    it the step is constant; the attack records the step it took in each history entry."""
    cfg = AttackConfig(scene=tiny_scene, iterations=5, lr=0.2, lr_final=0.02)
    lrs = [step_size(cfg, k) for k in range(5)]
    assert lrs[0] == 0.2 and lrs[-1] == pytest.approx(0.02, rel=1e-12)
    assert lrs[2] == pytest.approx(0.11, rel=1e-12) and all(a > b for a, b in zip(lrs, lrs[1:]))
    assert {step_size(AttackConfig(scene=tiny_scene, iterations=5, lr=0.2), k) for k in range(5)} == {0.2}
    run_attack(AttackConfig(scene=tiny_scene, iterations=2, lr=0.2, lr_final=0.05), tmp_path / "run", progress=False,
               evaluate=False)
    hist = json.loads((tmp_path / "run" / "history.json").read_text())
    assert [h["lr"] for h in hist if h["kind"] == "gradient"] == [0.2, pytest.approx(0.05, rel=1e-12)]


def test_attack_writes_everything_and_resumes(tiny_scene, tmp_path, capsys):
    """Two iterations raise the objective, keep moments exact, write every file; --resume to 3
    continues bit for bit like an uninterrupted 3-iteration run; with --json stdout is the summary alone."""
    cfg = AttackConfig(scene=tiny_scene, iterations=2, lr=0.2, checkpoint_every=1)
    out = tmp_path / "run"
    s = run_attack(cfg, out, progress=False, evaluate=False)
    for name in FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    hist = json.loads((out / "history.json").read_text())
    assert [h["kind"] for h in hist] == ["gradient", "gradient", "final"]
    assert all(h["max_moment_residual"] < 1e-12 for h in hist)
    assert s["best"]["objective"] > s["initial_objective"]
    field, bounds = load_material(out / "best_field.npz")
    assert bounds is not None and field.num_tets == s["tets"]
    # resume through the CLI up to 3 iterations
    capsys.readouterr()
    assert cli(["attack", "--resume", str(out), "--iterations", "3", "--no-evaluate", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["iterations"] == 3
    resumed = json.loads((out / "history.json").read_text())
    assert [h["iteration"] for h in resumed if h["kind"] == "gradient"] == [0, 1, 2]
    assert [h["reward"] for h in resumed[:2]] == [h["reward"] for h in hist[:2]]
    # an uninterrupted run
    full = tmp_path / "full"
    run_attack(AttackConfig(scene=tiny_scene, iterations=3, lr=0.2, checkpoint_every=1), full, progress=False,
               evaluate=False)
    ref = json.loads((full / "history.json").read_text())
    assert resumed[2]["reward"] == pytest.approx(ref[2]["reward"], rel=1e-12)
    assert int(np.load(out / "checkpoint.npz")["next_iteration"]) == 3
    # a run started from the best field (no update) scores what that field scored
    again = run_attack(AttackConfig(scene=tiny_scene, iterations=0, init_field=str(out / "best_field.npz")),
                       tmp_path / "init", progress=False, evaluate=False)
    best = json.loads((out / "summary.json").read_text())["best"]["objective"]
    assert again["final"]["objective"] == pytest.approx(best, rel=1e-9)


def _one_line(capsys, code, *args):
    """Run the CLI; assert exit code ``code`` and a single ``rbadv: ...`` line on stderr (no
    traceback); returns that line."""
    rc = cli(list(args))
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == code, err
    assert len(err) == 1 and err[0].startswith("rbadv: ") and "Traceback" not in err[0], err
    return err[0]


def test_cli_rejects_bad_options(tiny_scene, tmp_path, capsys):
    """Bad options are one line naming them, exit code 2; a resumed run takes no other option than
    --iterations; nothing is left behind in an --out that a refused run had claimed."""
    assert "lr: -1.0 (allowed: a finite number > 0)" in _one_line(capsys, 2, "attack", tiny_scene, "--lr", "-1",
                                                                   "--out", str(tmp_path / "x"))
    assert not (tmp_path / "x").exists()
    assert "lr_final: -0.1 (allowed: a finite number > 0" in _one_line(capsys, 2, "attack", tiny_scene, "--lr-final",
                                                                        "-0.1", "--out", str(tmp_path / "v"))
    assert "objective: 'target_x' (allowed: divergence, direction" in _one_line(
        capsys, 2, "attack", tiny_scene, "--objective", "target_x", "--out", str(tmp_path / "u"))
    assert "config.json" in _one_line(capsys, 2, "attack", "--resume", str(tmp_path))
    (tmp_path / "config.json").write_text(json.dumps(dict(scene=tiny_scene)))
    assert "only --iterations" in _one_line(capsys, 2, "attack", "--resume", str(tmp_path), "--lr", "0.1")
    assert "scene: required" in _one_line(capsys, 2, "attack")
    assert "init_field" in _one_line(capsys, 2, "attack", tiny_scene, "--init-field", str(tmp_path / "missing.npz"),
                                     "--out", str(tmp_path / "y"))
    assert "not a scene file" in _one_line(capsys, 2, "attack", "no-such-scene")
    assert "inversion_barrier: 1.0 (allowed: a det F threshold in [0, 1)" in _one_line(
        capsys, 2, "attack", tiny_scene, "--inversion-barrier", "1", "--out", str(tmp_path / "w"))
    # --debug: the same mistake raises, with its traceback
    with pytest.raises(ValueError, match="lr"):
        cli(["--debug", "attack", tiny_scene, "--lr", "-1", "--out", str(tmp_path / "z")])


def test_inversion_barrier_reaches_the_construct_and_the_robust_starts(tiny_scene):
    """``rbadv attack --inversion-barrier J --inversion-barrier-stiffness K`` (AttackConfig fields):
    the construct's simulator and each perturbed start run with the barrier (the star: its throw
    tolerates the perturbations); unset: the scene's (off)."""
    from rbadv.attack.run import make_problem
    from rbadv.attack.config import AttackConfig

    p = make_problem(AttackConfig(scene="star", size="small", robust=2, inversion_barrier=0.3,
                                  inversion_barrier_stiffness=1e6))
    for sm in [p.stage] + [s.stage for s in p.starts]:
        o = sm.model.options
        assert (o.inversion_barrier, o.inversion_barrier_stiffness) == (0.3, 1e6)
    assert p.barrier_override
    plain = make_problem(AttackConfig(scene=tiny_scene, size="small"))
    assert plain.stage.model.options.inversion_barrier == 0.0 and not plain.barrier_override


def test_step_control_option_and_runs_made_before_it(tiny_scene, tmp_path, capsys):
    """--step-control reaches the problem; a bad value is one line; a run folder made before
    the option resumes with the schedule held, as it ran (its gradient unchanged)."""
    import argparse

    from rbadv.attack.options import add_arguments, config_from_args
    from rbadv.attack.run import make_problem

    ap = argparse.ArgumentParser()
    add_arguments(ap)
    cfg, _ = config_from_args(ap.parse_args([tiny_scene, "--step-control", "frozen"]))
    assert cfg.step_control == "frozen" and make_problem(cfg).step_control == "frozen"
    cfg, _ = config_from_args(ap.parse_args([tiny_scene]))
    assert cfg.step_control == "auto" and make_problem(cfg).step_control == "differentiate"
    (tmp_path / "config.json").write_text(json.dumps(dict(scene=tiny_scene)))
    cfg, _ = config_from_args(ap.parse_args(["--resume", str(tmp_path)]))
    assert cfg.step_control == "frozen"
    with pytest.raises(ValueError, match=r"step_control: 'adaptive' \(allowed: auto, differentiate, frozen\)"):
        AttackConfig(scene=tiny_scene, step_control="adaptive").validate()
