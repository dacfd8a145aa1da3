"""The attacker environment (rbadv.gym): registration, gymnasium's checker on every id, vector
envs, the adjoint gradient of the reward against central finite differences, moments, bad input.

Registered ids run at their small size with one construct step (``max_steps=1``, the same code
path as the whole stage) where tests/gym/test_env_stability.py does not run them at full length. The gradient tests use a tiny scene written here: an 80-tet ball with
soft bounds (E in [1e6, 1e8] Pa, so the divergence is well above the Newton tolerance's noise)
bouncing on a plane for 5 steps, Newton tolerance 1e-8 m/s; adjoint and central differences
must agree to 1e-4 (their measured agreement: docs/measurements/tests.md).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import rbadv  # noqa: F401  (registers the environments)
from rbadv.gym import ENV_IDS, MAX_EPISODE_STEPS
from rbadv.field.material_field import MaterialField

from stability_profiles import ENV_FULL_CHECK, env_profile
from tinyscene import random_action, write_tiny_scene


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    d = tmp_path_factory.mktemp("scenes")
    return dict(alpha=write_tiny_scene(d), no_alpha=write_tiny_scene(d, alpha=False),
                directed=write_tiny_scene(d, directed=True), velocity=write_tiny_scene(d, directed="velocity"),
                direction=write_tiny_scene(d, directed="direction"))


def _env(path, **kw):
    from rbadv.gym.env import AttackEnv

    return AttackEnv(path, **kw)


def test_registered_ids():
    """Every paper scene has an id on import rbadv, with a string entry point and a time limit."""
    assert set(ENV_IDS) == {"ball", "star", "bunny", "cubes", "bat"}
    for scene, env_id in ENV_IDS.items():
        spec = gym.spec(env_id)
        assert spec.entry_point == "rbadv.gym.env:AttackEnv"
        assert spec.kwargs["scene"] == scene
        assert spec.max_episode_steps == MAX_EPISODE_STEPS


_IDS = [ENV_IDS[s] for s in ENV_IDS if s not in env_profile(ENV_FULL_CHECK)]
# the ids whose full construct stage is too long for this profile; the others are checked at
# full length by tests/gym/test_env_stability.py::test_check_env_full_episode


@pytest.mark.parametrize("env_id", _IDS)
def test_check_env(env_id):
    """gymnasium's env checker passes without warnings at small size and one construct step (the
    ids that tests/gym/test_env_stability.py does not check at the full stage in this profile)."""
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id, size="small", max_steps=1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    gym_warnings = [str(w.message) for w in caught if "WARN" in str(w.message)]
    assert gym_warnings == []
    u = env.unwrapped
    # no alpha in the star and the bat; the ball and the bunny attack the viscosity too
    F = {"rbadv/Star-v0": 3, "rbadv/Bat-v0": 3, "rbadv/Cubes-v0": 4}.get(env_id, 5)
    assert env.action_space.shape == (u.num_tets, F) and env.action_space.dtype == np.float32
    env.close()


def test_truncation_by_time_limit():
    """Episodes never terminate; the TimeLimit wrapper truncates after max_episode_steps."""
    env = gym.make("rbadv/Star-v0", size="small", max_steps=1, max_episode_steps=2)
    env.reset(seed=0)
    a = env.unwrapped.reference_field.to_normalised(env.unwrapped.bounds).astype(np.float32)
    flags = [env.step(a)[2:4] for _ in range(2)]
    assert flags == [(False, False), (False, True)]


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec(mode):
    """make_vec builds two environments (async: in forked processes) that reset and step."""
    envs = gym.make_vec("rbadv/Star-v0", num_envs=2, vectorization_mode=mode, size="small", max_steps=1)
    try:
        obs, _ = envs.reset(seed=0)
        assert obs.shape == (2, 23) and obs.dtype == np.float32
        obs, rew, term, trunc, info = envs.step(envs.action_space.sample())
        assert obs.shape == (2, 23) and np.isfinite(obs).all() and np.isfinite(rew).all()
        assert not term.any() and not trunc.any()
        assert info["max_moment_residual"].shape == (2,) and (info["max_moment_residual"] < 1e-10).all()
    finally:
        envs.close()


@pytest.mark.parametrize("mode,fields,step_control", [
    ("project", "alpha", "frozen"), ("project", "no_alpha", "frozen"), ("penalty", "alpha", "frozen"),
    ("project", "velocity", "frozen"), ("project", "direction", "frozen"), ("project", "alpha", "differentiate")])
def test_gradient_matches_central_differences(scenes, mode, fields, step_control):
    """d reward / d action from the adjoint (through the moment projection) against central
    finite differences of the reward in a random direction: with the schedule held, on the same
    internal steps; with the step controller differentiated, of the adaptive forward."""
    env = _env(scenes[fields], gradients=True, moment_mode=mode, step_control=step_control)
    x = random_action(env, seed=1)
    ev = env.evaluate(x, gradients=True)
    rng = np.random.default_rng(2)
    d = rng.standard_normal(x.shape)
    d /= np.abs(d).max()
    adj = float((ev.gradient * d).sum())
    eps = 1e-4
    sched = ev.schedule if step_control == "frozen" else None
    fd = (env.evaluate(x + eps * d, schedule=sched).reward -
          env.evaluate(x - eps * d, schedule=sched).reward) / (2 * eps)
    assert abs(fd) > 1e-3 * abs(ev.reward)  # the direction matters at all
    assert abs(adj - fd) <= 1e-4 * abs(fd), (adj, fd)


def test_projection_gradient_is_tangent(scenes):
    """In project mode the reward's gradient w.r.t. the mass per tet is orthogonal to the
    moment rows of the free tets (moving along it keeps the moments)."""
    env = _env(scenes["no_alpha"], gradients=True)
    x = random_action(env, seed=3)
    ev = env.evaluate(x, gradients=True)
    # alpha = 1: w = rho V, rho linear in x_rho, so dR/dw is the rho column up to a per-tet factor
    lo, hi = env.bounds.range("rho")
    g_w = ev.gradient[:, 2] * 2.0 / ((hi - lo) * env.volumes)
    free = (ev.field.rho > lo) & (ev.field.rho < hi)
    A = env.A[:, free] / np.linalg.norm(env.A[:, free], axis=1, keepdims=True)
    assert np.abs(A @ g_w[free]).max() <= 1e-9 * np.linalg.norm(g_w[free])
    assert np.linalg.norm(g_w[free]) > 0


def test_moments_exact_and_paths_agree(scenes):
    """Project mode simulates a moment-exact field; forward-only and adjoint evaluations give
    the same reward; the reference field scores zero with a zero gradient."""
    env = _env(scenes["alpha"])
    x = random_action(env, seed=4)
    raw = env.A @ MaterialField.from_normalised(x, env.bounds).per_tet_mass(env.volumes)
    assert np.abs((raw - env.m_ref) / env.scales).max() > 1e-2  # the raw action is far off
    e0, e1 = env.evaluate(x), env.evaluate(x, gradients=True)
    assert e0.max_moment_residual <= 1e-12
    assert abs(e0.reward - e1.reward) <= 1e-12 * abs(e0.reward)
    ref = env.evaluate(env.reference_field.to_normalised(env.bounds), gradients=True)
    assert abs(ref.reward) < 1e-25 and np.abs(ref.gradient).max() < 1e-15


def test_divergence_formula_and_orientation_weight(scenes):
    """The divergence is the mass-weighted mean squared vertex distance plus tau^2 times the final
    velocity one (reference masses); orientation_weight = 0 keeps the centre of mass's part only."""
    x = None
    for w in (1.0, 0.0, 2.5):
        env = _env(scenes["alpha"], orientation_weight=w, horizon=0.7)
        x = random_action(env, seed=8) if x is None else x
        ev = env.evaluate(x)
        ref, adv = env.reference(), ev.trajectory
        m = ref.vertex_masses / ref.vertex_masses.sum()
        dq, dv = adv.positions[1:] - ref.positions[1:], adv.velocities[-1] - ref.velocities[-1]
        dqc, dvc = np.einsum("n,snk->sk", m, dq), m @ dv
        rot = np.einsum("n,snk,snk->s", m, dq - dqc[:, None], dq - dqc[:, None]).mean()
        rot_v = np.einsum("n,nk,nk->", m, dv - dvc, dv - dvc)
        want = (dqc**2).sum(1).mean() + w * rot + 0.7**2 * ((dvc**2).sum() + w * rot_v)
        assert ev.divergence == pytest.approx(want, rel=1e-10)
        if w == 1.0:
            full = np.einsum("n,snk,snk->s", m, dq, dq).mean() + 0.49 * np.einsum("n,nk,nk->", m, dv, dv)
            assert ev.divergence == pytest.approx(full, rel=1e-10)
            assert rot > 1e-3 * (dqc**2).sum(1).mean()  # both parts matter here


def test_the_scene_sets_the_default_orientation_weight(scenes, tmp_path):
    """``[objective] orientation_weight`` is the attack's default (the star's is 0: its outcome reads
    the direction); an explicit weight overrides it; a negative one names the field."""
    from rbadv.attack.problem import AttackProblem
    from rbadv.scene import load_scene

    assert load_scene("star").objective["orientation_weight"] == 0.0
    text = Path(scenes["alpha"]).read_text().replace('kind = "divergence"', 'kind = "divergence"\norientation_weight = 0.25')
    assert "orientation_weight = 0.25" in text
    (tmp_path / "w.toml").write_text(text)
    assert AttackProblem(str(tmp_path / "w.toml"), size="small").orientation_weight == 0.25
    assert AttackProblem(str(tmp_path / "w.toml"), size="small", orientation_weight=2.0).orientation_weight == 2.0
    assert AttackProblem(scenes["alpha"], size="small").orientation_weight == 1.0
    (tmp_path / "bad.toml").write_text(text.replace("0.25", "-1.0"))
    with pytest.raises(ValueError, match=r"objective\.orientation_weight"):
        load_scene(str(tmp_path / "bad.toml"))


def test_step_observation_and_info(scenes):
    """step returns a float32 observation in the space whose blocks match info, and a float32
    gradient of the action's shape."""
    env = _env(scenes["alpha"], gradients=True)
    env.reset(seed=0)
    a = random_action(env, seed=5).astype(np.float32)
    obs, rew, term, trunc, info = env.step(a)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert (term, trunc) == (False, False)
    assert info["gradient"].dtype == np.float32 and info["gradient"].shape == a.shape
    assert np.allclose(obs[12:22], info["moment_residuals"].astype(np.float32))
    assert obs[22] == np.float32(info["divergence"]) and rew == info["objective"] == info["divergence"]
    assert "target_cost" not in info and info["diagnostics"]["steps"] == 5


def test_directed_objective(scenes):
    """A target_x scene's reward is -(final centre-of-mass x - target)^2 of the tracked body."""
    env = _env(scenes["directed"])
    ref = env.reference()
    m = ref.vertex_masses
    x_ref = float(m @ ref.positions[-1, :, 0] / m.sum())
    ev = env.evaluate(env.reference_field.to_normalised(env.bounds))
    assert ev.target_cost == pytest.approx(x_ref**2, rel=1e-10)
    assert ev.reward == pytest.approx(-x_ref**2, rel=1e-10)


def test_velocity_objective(scenes):
    """A target_velocity scene's reward is -tau^2 |v_c(S) - velocity|^2 of the tracked body's final
    centre-of-mass velocity (tau: the demo's duration beyond the construct's)."""
    env = _env(scenes["velocity"])
    ref = env.reference()
    m = ref.vertex_masses
    vc = m @ ref.velocities[-1] / m.sum()
    cost = env.horizon**2 * float(((vc - [0.5, 0.0, 0.0]) ** 2).sum())
    assert abs(vc[2]) > 0.1  # the rebound's vertical velocity is in the cost
    ev = env.evaluate(env.reference_field.to_normalised(env.bounds))
    assert ev.target_cost == pytest.approx(cost, rel=1e-10)
    assert ev.reward == pytest.approx(-cost, rel=1e-10) == pytest.approx(env.reference_reward(), rel=1e-12)


def test_direction_objective_and_its_override(scenes):
    """A direction scene's objective is 1 - cos of the angle between the final centre-of-mass
    velocities of the field's run and the reference's (0 for the reference); objective="direction"
    on a divergence scene scores the same, and a kind that needs parameters cannot be chosen."""
    env = _env(scenes["direction"])
    assert env.evaluate(env.reference_field.to_normalised(env.bounds)).objective == pytest.approx(0.0, abs=1e-12)
    x = random_action(env, seed=3)
    ev = env.evaluate(x)
    assert ev.target_cost is None and ev.divergence > 0 and 1e-8 < ev.objective < 2
    # the angle the rigid fit measures between the runs' centre-of-mass velocities (each weighed
    # by its own lumped masses, as the objective weighs them)
    assert ev.objective == pytest.approx(1 - np.cos(np.radians(ev.direction_deg)), rel=1e-6)
    over = _env(scenes["alpha"], objective="direction").evaluate(x)
    assert over.objective == ev.objective and over.reward == ev.reward
    with pytest.raises(ValueError, match="objective: 'target_x'"):
        _env(scenes["alpha"], objective="target_x")


@pytest.mark.parametrize("bad,msg", [
    (lambda a: a[:-1], "expected shape"),
    (lambda a: a * 2.0, "outside the allowed range"),
    (lambda a: np.where(a > 0.5, np.nan, a), "not finite"),
    (lambda a: a.astype(np.int64), "float array"),
])
def test_bad_actions_raise(scenes, bad, msg):
    """Malformed actions raise ValueError naming the problem (nothing is clamped)."""
    env = _env(scenes["alpha"])
    a = random_action(env, seed=6)
    a[0, 0] = 0.9
    with pytest.raises(ValueError, match=msg):
        env.evaluate(bad(a))


def test_bad_arguments_raise(scenes):
    """Constructor options outside their ranges raise ValueError naming them."""
    for kw, name in ((dict(moment_mode="soft"), "moment_mode"), (dict(max_steps=0), "max_steps"),
                     (dict(penalty_coefficient=-1.0), "penalty_coefficient"), (dict(horizon=-1.0), "horizon"),
                     (dict(orientation_weight=-1.0), "orientation_weight")):
        with pytest.raises(ValueError, match=name):
            _env(scenes["alpha"], **kw)


# ----------------------------------------------------------------------------- failures (issue 18)
def _failing_env(path, **kw):
    """An env on ``path`` whose reference run is done and whose later simulations all fail: Newton
    is capped at one iteration per internal step after the reference (a real simulator failure,
    after its halved-step retries down to min_step)."""
    env = _env(path, **kw)
    env.reset(seed=0)
    env.stage.model.options.max_newton_iterations = 1
    return env


@pytest.mark.parametrize("gradients", [False, True])
def test_failed_simulation_ends_the_episode_without_raising(tmp_path, gradients):
    """An action inside the Box whose simulation fails: step does not raise; it returns a finite
    observation inside the space (zeros but the field's moment residuals), the reference's reward
    (0 in a divergence scene), terminated=True, and info["simulation_failed"] with the error's
    message and cause; evaluate (what the attack loop calls) still raises SimulationError."""
    from rbadv.runtime.errors import SimulationError

    env = _failing_env(write_tiny_scene(tmp_path), gradients=gradients)
    a = random_action(env, seed=7).astype(np.float32)
    obs, rew, term, trunc, info = env.step(a)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs) and np.isfinite(obs).all()
    assert (term, trunc) == (True, False)
    assert rew == 0.0 == env.reference_reward()
    f = info["simulation_failed"]
    assert f["cause"] == "newton" and "Newton did not converge" in f["message"] and f["retries"] > 0
    assert f["failures"] and set(f["failures"]) == {"newton"}
    assert np.all(obs[:12] == 0) and obs[22] == 0
    assert np.allclose(obs[12:22], info["moment_residuals"].astype(np.float32)) and info["max_moment_residual"] < 1e-10
    assert "gradient" not in info and "objective" not in info
    if not gradients:
        assert f["completed_steps"] == 0 and info["diagnostics"]["completed_steps"] == 0
    with pytest.raises(SimulationError, match="Newton did not converge"):
        env.evaluate(a)


def test_failure_reward_directed_and_penalty(tmp_path):
    """The failure reward is the reference's reward minus the action's moment penalty: in a
    directed scene -(x_ref - target)^2; in penalty mode minus c * penalty of the field as given;
    failure_reward overrides it with a fixed value."""
    from rbadv.moments.matrix import moment_penalty

    d = _failing_env(write_tiny_scene(tmp_path, directed=True))
    ref = d.reference()
    m = ref.vertex_masses
    x_ref = float(m @ ref.positions[-1, :, 0] / m.sum())
    rew = d.step(random_action(d, seed=8))[1]
    assert rew == pytest.approx(-x_ref**2, rel=1e-12) and rew < 0
    p = _failing_env(write_tiny_scene(tmp_path), moment_mode="penalty", penalty_coefficient=3.0)
    a = random_action(p, seed=9)
    _, rew, term, _, info = p.step(a)
    import torch

    fld = MaterialField.from_normalised(a, p.bounds)
    pen = float(moment_penalty(torch.from_numpy(fld.per_tet_mass(p.volumes)), p.A, p.m_ref, p.scales, 3.0))
    assert term and pen > 0 and info["penalty"] == pytest.approx(pen, rel=1e-12) and rew == pytest.approx(-pen, rel=1e-12)
    fixed = _failing_env(write_tiny_scene(tmp_path), failure_reward=-5.0)
    assert fixed.step(random_action(fixed, seed=9))[1] == -5.0
    with pytest.raises(ValueError, match="failure_reward"):
        _env(write_tiny_scene(tmp_path), failure_reward=float("nan"))


def test_check_env_with_failing_simulations(tmp_path):
    """gymnasium's checker passes on an env whose every attempt fails (terminated steps): the
    failure path is deterministic, returns fresh objects and valid spaces."""
    from gymnasium.utils.env_checker import check_env

    env = _failing_env(write_tiny_scene(tmp_path))
    env.action_space.seed(0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True, skip_close_check=True)
    assert [str(w.message) for w in caught if "WARN" in str(w.message)] == []
    assert env.step(env.action_space.sample())[2] is True
