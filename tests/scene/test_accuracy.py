"""Accuracy presets (issue 34, item 6): one setting on every command and on the environment, scaling
the step and Newton tolerances of both stages, the scene file's values the default."""
from __future__ import annotations

import json

import pytest

from rbadv.scene import load_scene
from rbadv.scene.accuracy import PRESETS, with_accuracy


def test_presets_scale_both_tolerances_of_both_stages_and_default_is_the_file():
    ball = load_scene("ball")  # its demo has its own newton_tol (1e-2), the construct the scene's
    assert with_accuracy(ball, "default") is ball
    def effective(sc, stage):
        st = sc.stage(stage)
        return (st.step_tol if st.step_tol is not None else sc.step_tol,
                st.newton_tol if st.newton_tol is not None else sc.newton_tol)

    for preset, factor in PRESETS.items():
        sc = with_accuracy(ball, preset)
        for stage in ("construct", "demo"):
            step, newton = effective(sc, stage)
            assert step == effective(ball, stage)[0] * factor and newton == effective(ball, stage)[1] * factor
    assert effective(ball, "demo")[1] == 1e-2 and effective(ball, "construct")[1] == ball.newton_tol
    assert with_accuracy(ball, "fine").demo.newton_tol == pytest.approx(2.5e-3)
    assert ball.construct.step_tol is None  # the loaded scene is not changed
    with pytest.raises(ValueError, match=r"^accuracy: 'rough' is not a preset \(allowed: draft, default, fine\)"):
        with_accuracy(ball, "rough")


def test_the_robust_checks_fine_scene_is_the_fine_preset_of_its_stage():
    from rbadv.scene.perturb import fine_scene

    star = load_scene("star")
    a, b = fine_scene(star), with_accuracy(star, "fine")
    assert (a.demo.step_tol, a.demo.newton_tol) == (b.demo.step_tol, b.demo.newton_tol)
    assert a.construct.step_tol is None  # only its stage


def test_simulate_takes_the_preset_and_it_changes_the_work(tiny_scene, tmp_path, capsys):
    """On the tiny ball's bounce, the draft preset takes fewer internal steps and Newton
    iterations than the fine one; the report names the preset."""
    from rbadv.cli.main import main

    reports = {}
    for preset in ("draft", "fine"):
        capsys.readouterr()
        rc = main(["simulate", tiny_scene, "--size", "small", "--accuracy", preset, "--no-logs", "--json",
                   "--out", str(tmp_path / preset)])
        assert rc == 0
        reports[preset] = json.loads(capsys.readouterr().out)
        assert reports[preset]["accuracy"] == preset
    assert reports["draft"]["newton_iterations"] < reports["fine"]["newton_iterations"]
    with pytest.raises(SystemExit) as info:
        main(["simulate", tiny_scene, "--accuracy", "rough"])
    assert info.value.code == 2


def test_attack_problem_and_env_take_the_preset(tiny_scene):
    import gymnasium as gym

    from rbadv.attack.config import AttackConfig, ProblemConfig
    from rbadv.attack.problem import AttackProblem
    from rbadv.gym.env import AttackEnv

    base = load_scene(tiny_scene)
    problem = AttackProblem(tiny_scene, size="small", accuracy="fine")
    assert problem.scene.construct.step_tol == base.step_tol / 4 and problem.scene_override
    assert not AttackProblem(tiny_scene, size="small").scene_override
    env = AttackEnv(tiny_scene, size="small", accuracy="draft")
    assert env.scene.construct.newton_tol == base.newton_tol * 4
    assert AttackConfig(scene=tiny_scene, accuracy="fine").problem_config().accuracy == "fine"
    with pytest.raises(ValueError, match=r"^accuracy: 'coarse' \(allowed: draft, default, fine\)"):
        ProblemConfig(tiny_scene, accuracy="coarse")
    assert isinstance(env, gym.Env)


def test_the_calibration_cache_key_sees_the_preset():
    from rbadv.evaluation.cache import cache_key

    ball = load_scene("ball")
    keys = {p: cache_key(with_accuracy(ball, p), "small") for p in PRESETS}
    assert len(set(keys.values())) == 3
    assert cache_key(load_scene("ball"), "small") == keys["default"]
