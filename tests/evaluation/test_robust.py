"""Perturbed throws (rbadv.evaluation.robust): the perturbation's bounds, a deterministic robust evaluation,
and the robust attack objective's gradient (FD-checked against the mean reward over the starts)."""
from __future__ import annotations

import numpy as np
import pytest

from rbadv.evaluation.robust import robust_evaluation

from rbadv.scene.perturb import DIRECTION_DEG, POSITION_M, SPEED_REL, perturbed_scene
from rbadv.scene import load_scene

from tinyscene import write_tiny_scene


def test_perturbation_stays_within_its_bounds():
    """Thrown bodies move by <= 1 cm per axis, change speed by <= 2 % and direction by <= 1 deg;
    a swung bat and resting cubes are not touched; the same seed gives the same throw."""
    for name in ("bat", "cubes", "ball"):
        scene = load_scene(name)
        a = perturbed_scene(scene, np.random.default_rng(7))
        b = perturbed_scene(scene, np.random.default_rng(7))
        moved = 0
        for b0, b1, b2 in zip(scene.demo.bodies, a.demo.bodies, b.demo.bodies):
            np.testing.assert_array_equal(b1.position, b2.position)
            v0, v1 = np.asarray(b0.velocity), np.asarray(b1.velocity)
            if b0.swing is not None or not np.linalg.norm(v0) > 0:
                assert np.array_equal(b0.position, b1.position) and np.array_equal(v0, v1)
                continue
            moved += 1
            assert 0 < np.abs(b1.position - b0.position).max() <= POSITION_M
            assert abs(np.linalg.norm(v1) / np.linalg.norm(v0) - 1) <= SPEED_REL
            cos = v0 @ v1 / np.linalg.norm(v0) / np.linalg.norm(v1)
            assert np.degrees(np.arccos(min(1.0, cos))) <= DIRECTION_DEG + 1e-9
        assert moved == 1, name  # the ball, the striker, the thrown ball
        assert scene.demo.bodies[0].position is not a.demo.bodies[0].position  # a copy


def test_robust_evaluation_is_deterministic_for_a_seed(tiny_scene):
    """Two robust evaluations with the same seed give the same throws and outcomes; the JSON keys
    are there and the fractions are fractions."""
    kw = dict(size="small", k=2, seed=3, calibration=None)
    r1 = robust_evaluation(tiny_scene, "random:1", **kw)
    r2 = robust_evaluation(tiny_scene, "random:1", **kw)
    for key in ("k", "flipped_fraction", "reference_outcomes", "adversarial_outcomes", "rigid_identical_fraction",
                "fine_tolerance_outcome"):
        assert key in r1
    assert r1["k"] == 2 and len(r1["throws"]) == 2
    assert 0.0 <= r1["rigid_identical_fraction"] <= 1.0
    assert r1["flipped_fraction"] is None or 0.0 <= r1["flipped_fraction"] <= 1.0
    for t1, t2 in zip(r1["throws"], r2["throws"]):
        assert t1["release"] == t2["release"]
        for run in t1["runs"]:
            assert t1["runs"][run]["direction"] == t2["runs"][run]["direction"], run
    assert r1["throws"][0]["release"] != r1["throws"][1]["release"]
    fine = r1["fine_tolerance_outcome"]  # the direction rule: the angle that decides "differs"
    assert fine["angle_deg"] is not None and fine["differs"] == (fine["angle_deg"] > 5.0)


def test_robust_objective_gradient_is_the_mean_of_the_starts_and_matches_fd(tiny_scene):
    """With robust = 2 the reward is the mean over two perturbed construct starts and its adjoint
    gradient agrees with a central FD of that mean on the same internal steps (the FD resolved:
    steps eps and 2 eps agree to 1e-5). The check can tell the mean's gradient from a wrong
    combination: each start's own gradient (and so their sum, or a weighting other than 1/2 by more
    than 0.5 %) is off the FD by far more than its tolerance. Measured: FD -9.67026e-6, adjoint
    -9.67025e-6 (1.8e-6 relative), the starts -9.396e-6 and -9.945e-6 (2.8 % off); the FD with eps
    and 2 eps agree to 5e-7. A gradient of the sum, or of start 0 alone, or 0.6 / 0.4 weights fail the
    FD check."""
    from rbadv.gym.env import AttackEnv

    env = AttackEnv(tiny_scene, size="small", gradients=True, robust=2, robust_seed=5, step_control="frozen")
    rng = np.random.default_rng(1)
    x = rng.uniform(-0.9, 0.9, size=env.action_space.shape)
    x[:, 3] = rng.uniform(0.5, 1.0, size=len(x))
    ev = env.evaluate(x, gradients=True)
    per = [s.evaluate(x, gradients=True) for s in env.starts]
    assert ev.reward == pytest.approx(np.mean([e.reward for e in per]), rel=1e-12)  # the objective
    assert per[0].objective != per[1].objective  # the starts differ
    d = rng.standard_normal(x.shape)
    d /= np.abs(d).max()

    def fd(eps):
        return (env.evaluate(x + eps * d, schedule=ev.schedule).reward
                - env.evaluate(x - eps * d, schedule=ev.schedule).reward) / (2 * eps)

    fd1, fd2 = fd(1e-4), fd(2e-4)
    tol = 1e-4 * abs(fd1)
    assert abs(fd1 - fd2) <= 0.1 * tol, (fd1, fd2)  # truncation and noise far below the tolerance
    adj = float((ev.gradient * d).sum())
    assert abs(adj - fd1) <= tol, (adj, fd1)
    starts = [float((e.gradient * d).sum()) for e in per]  # each start's own directional derivative
    assert all(abs(g - fd1) > 30 * tol for g in starts), (starts, fd1)
    assert abs(starts[0] - starts[1]) > 0.02 * abs(fd1), starts  # (w - 1/2)(g0 - g1) > tol for |w - 1/2| > 0.5 %


def test_robust_step_ends_the_episode_when_a_start_fails(tmp_path):
    """Issue 18 with robust = K: a converged step sums the starts' retries; when one perturbed
    start's simulation fails (Newton capped at one iteration there, after its reference), step
    does not raise: terminated, a finite observation, info["simulation_failed"] names the start,
    and the reward is the mean of the starts' reference rewards (a directed scene, where they
    differ); evaluate still raises, naming the start."""
    from rbadv.runtime.errors import SimulationError
    from rbadv.gym.env import AttackEnv

    from tinyscene import random_action

    env = AttackEnv(write_tiny_scene(tmp_path, directed=True), size="small", robust=2, robust_seed=5)
    env.reset(seed=0)
    a = random_action(env, seed=4).astype(np.float32)
    obs, rew, term, trunc, info = env.step(a)
    d = info["diagnostics"]
    assert (term, trunc) == (False, False) and "simulation_failed" not in info and d["starts"] == 2
    assert d["retries"] == sum(s.evaluate(a).diagnostics["retries"] for s in env.starts)
    refs = [s.reference_reward() for s in env.starts]
    assert refs[0] != refs[1] and all(r < 0 for r in refs)
    env.starts[1].stage.model.options.max_newton_iterations = 1
    obs, rew, term, trunc, info = env.step(a)
    assert (term, trunc) == (True, False)
    assert obs.dtype == np.float32 and np.isfinite(obs).all() and env.observation_space.contains(obs)
    f = info["simulation_failed"]
    assert f["start"] == 1 and f["cause"] == "newton" and f["message"].startswith("perturbed start 1 of 2: ")
    assert rew == pytest.approx(np.mean(refs), rel=1e-12) == env.reference_reward()
    with pytest.raises(SimulationError, match="perturbed start 1 of 2"):
        env.evaluate(a)


def test_held_out_seed_differs_from_the_training_seed(tmp_path):
    """``rbadv evaluate --robust`` without --seed: a field in an attack run folder is evaluated on
    its run's seed + 1 (not the seed its robust starts were drawn with), any other material on
    HELD_OUT_SEED; the source is said."""
    import json

    from rbadv.evaluation.robust import HELD_OUT_SEED, held_out_seed

    run = tmp_path / "run"
    run.mkdir()
    (run / "best_field.npz").write_bytes(b"x")
    (run / "config.json").write_text(json.dumps(dict(scene="ball", seed=7)))
    seed, source = held_out_seed(str(run / "best_field.npz"))
    assert seed == 8 and "seed 7 + 1" in source
    assert held_out_seed("reference") == (HELD_OUT_SEED, held_out_seed("reference")[1])
    assert HELD_OUT_SEED != 0  # the default attack seed
    (run / "config.json").write_text("not json")
    assert held_out_seed(str(run / "best_field.npz"))[0] == HELD_OUT_SEED
