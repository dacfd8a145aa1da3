"""Stability of the paper scenes through the attacker environment (issue 18), small meshes:

- gymnasium's ``check_env`` at the full construct stage (not one construct step: a random action
  can fail later in the stage; docs/reliability.md#6-stability-suite); every attempt it makes
  must converge;
- a fuzz of random Box actions (``action_space.sample()``, seeded): ``step`` returns a finite
  observation inside the space and a finite reward, and the simulation converges over the whole
  construct stage; each case prints (``-s``) and logs (``RBADV_STABILITY_LOG``) how many
  halved-step retries the simulator needed;
- the stiff baseline (E = 1e13 Pa, the scene's ``[stiff]``) completes every scene's construct
  stage, and the demo of the issue's corner contact: a 2 cm box, tilted and spinning, thrown
  with friction 0.3 onto a table (tests/evaluation/test_evaluation.py's ``SPINNING_BOX_SCENE``).

How much runs depends on the profile (tests/stability_profiles.py: ``ENV_FULL_CHECK``,
``FUZZ_ACTIONS``, ``STIFF_CONSTRUCT``; run times: docs/reliability.md#6-stability-suite): the
default runs the quick scenes, ``RBADV_HYPOTHESIS_PROFILE=thorough`` covers every scene. Cases not
run in the current profile are skipped with that reason. A case found to fail in the simulator is kept as an
``xfail(strict=True)`` with its reproducer (``KNOWN_FAILURES``).
"""
from __future__ import annotations

import json
import os
import time
import warnings

import gymnasium as gym
import numpy as np
import pytest

import rbadv  # noqa: F401  (registers the environments)
from rbadv.gym import ENV_IDS
from rbadv.scene import load_scene
from rbadv.scene.build import build_stage

from stability_profiles import ENV_FULL_CHECK, FUZZ_ACTIONS, STIFF_CONSTRUCT, env_profile, profile_name

SCENES = tuple(ENV_IDS)
FUZZ_SEED = 1800
"""action_space.seed(FUZZ_SEED + k) draws the k-th fuzzed action of a scene"""
LOG_VARIABLE = "RBADV_STABILITY_LOG"

KNOWN_FAILURES: dict = {}
"""(scene, k) -> reason: fuzzed actions that fail in the simulator (xfail strict)"""

_ENVS: dict = {}


def _env(scene: str):
    """One small-mesh environment per scene and process (its reference run is shared)."""
    if scene not in _ENVS:
        _ENVS[scene] = gym.make(ENV_IDS[scene], size="small").unwrapped
    return _ENVS[scene]


def _log(rec: dict) -> None:
    print(json.dumps(rec))
    path = os.environ.get(LOG_VARIABLE)
    if path:
        with open(path, "a") as f:
            f.write(json.dumps(rec) + "\n")


def _profiled(scenes_in_profile, scene: str, *extra):
    """A parameter that is skipped (with the reason) outside the profile that runs it."""
    if scene in scenes_in_profile:
        return pytest.param(scene, *extra)
    return pytest.param(scene, *extra, marks=pytest.mark.skip(
        reason=f"{scene}: runs in the thorough profile (RBADV_HYPOTHESIS_PROFILE=thorough), not in {profile_name()}"))


# ----------------------------------------------------------------------------- check_env
@pytest.mark.parametrize("scene", [_profiled(env_profile(ENV_FULL_CHECK), s) for s in SCENES])
def test_check_env_full_episode(scene):
    """gymnasium's env checker passes without warnings on the registered id at small size and
    the full construct stage, and each of its attempts (five steps of random Box actions, the
    action space seeded) simulated the whole stage and converged (none terminated)."""
    from gymnasium.utils.env_checker import check_env

    env = gym.make(ENV_IDS[scene], size="small")
    u = env.unwrapped
    u.action_space.seed(0)
    steps = []
    step = u.step

    def recorded(action):
        out = step(action)
        steps.append(out)
        return out

    u.step = recorded  # the checker calls the unwrapped env's step: record what it returned
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(u)
    assert [str(w.message) for w in caught if "WARN" in str(w.message)] == []
    failed = [o[4]["simulation_failed"] for o in steps if o[2]]
    _log(dict(test="check_env_full_episode", scene=scene, attempts=len(steps), failed=len(failed),
              retries=[o[4]["diagnostics"]["retries"] for o in steps], wall_s=round(time.perf_counter() - t0, 1)))
    assert failed == [], f"{scene}: attempts failed in the simulator: {failed}"
    assert len(steps) == 5 and all(o[4]["diagnostics"]["steps"] == u.stage.steps for o in steps)
    # alpha is fixed in the star and the bat; the ball and the bunny attack the damping's viscosity too
    F = {"star": 3, "bat": 3, "cubes": 4}.get(scene, 5)
    assert env.action_space.shape == (u.num_tets, F) and env.action_space.dtype == np.float32
    env.close()


# ----------------------------------------------------------------------------- fuzz
def _fuzz_cases():
    cases = []
    run = env_profile(FUZZ_ACTIONS)
    most = max(FUZZ_ACTIONS["thorough"].values())
    for scene in SCENES:
        for k in range(max(FUZZ_ACTIONS["thorough"][scene], run[scene])):
            if k < run[scene]:
                marks = ()
                if (scene, k) in KNOWN_FAILURES:
                    marks = (pytest.mark.xfail(strict=True, reason=KNOWN_FAILURES[scene, k]),)
                cases.append(pytest.param(scene, k, marks=marks, id=f"{scene}-{k}"))
            elif k < most:
                cases.append(pytest.param(scene, k, id=f"{scene}-{k}", marks=pytest.mark.skip(
                    reason=f"{scene}: action {k} runs in the thorough profile, not in {profile_name()}")))
    return cases


@pytest.mark.parametrize("scene,k", _fuzz_cases())
def test_random_box_action(scene, k):
    """A random action inside the Box (seeded): step does not raise, returns a finite observation
    inside the observation space and a finite reward, and the simulation converged over the
    whole construct stage (not terminated, not truncated); prints how many halved-step retries
    the simulator needed."""
    env = _env(scene)
    env.reset(seed=0)
    env.action_space.seed(FUZZ_SEED + k)
    a = env.action_space.sample()
    assert env.action_space.contains(a)
    t0 = time.perf_counter()
    obs, rew, term, trunc, info = env.step(a)
    d = info["diagnostics"]
    f = info.get("simulation_failed")
    _log(dict(test="random_box_action", scene=scene, k=k, seed=FUZZ_SEED + k, converged=not term,
              retries=d["retries"], rejected_steps=d.get("rejected_steps"), internal_steps=d.get("internal_steps"),
              newton_iterations=d.get("newton_iterations"), reward=float(rew),
              wall_s=round(time.perf_counter() - t0, 1), failure=f))
    assert obs.dtype == np.float32 and np.isfinite(obs).all() and env.observation_space.contains(obs)
    assert np.isfinite(rew) and trunc is False
    assert not term, f"{scene}: action_space.seed({FUZZ_SEED + k}).sample() failed in the simulator: {f}"
    assert f is None and d["steps"] == env.stage.steps and np.isfinite(info["divergence"])


# ----------------------------------------------------------------------------- stiff baseline
def _check_stiff_run(stage, tr, what: str) -> dict:
    """The stiff run's trajectory covers the stage, is finite, converged, and no tet inverted."""
    o = stage.model.options
    d = tr.diagnostics
    assert tr.num_samples == stage.steps + 1, what
    assert np.isfinite(tr.positions).all() and np.isfinite(tr.velocities).all(), what
    assert (d["residual"] < o.newton_tol).all(), f"{what}: a step did not converge: {d['residual'].max():.3g}"
    assert (d["min_det_F"] > 0).all(), f"{what}: an element of the E = 1e13 Pa body inverted"
    return dict(steps=stage.steps, internal_steps=int(np.nansum(d["substeps"])), retries=int(np.nansum(d["retries"])),
                newton_iterations=int(np.nansum(d["newton_iterations"])))


@pytest.mark.parametrize("scene", [_profiled(env_profile(STIFF_CONSTRUCT), s) for s in SCENES])
def test_stiff_baseline_completes_the_construct_stage(scene):
    """The stiff baseline (every body at the scene's [stiff] material, E = 1e13 Pa) completes the
    construct stage at small size: every step converged (after the simulator's retries), finite,
    no inverted element."""
    sc = load_scene(scene)
    assert sc.stiff.E == 1e13
    stage = build_stage(sc, "construct", size="small")
    t0 = time.perf_counter()
    tr = stage.simulator("stiff").rollout(stage.steps)
    rec = _check_stiff_run(stage, tr, f"{scene} construct")
    _log(dict(test="stiff_construct", scene=scene, **rec, wall_s=round(time.perf_counter() - t0, 1)))


def test_stiff_baseline_completes_the_spinning_box_corner_contact(tmp_path):
    """The issue's corner contact: a 2 cm box tilted (74, 14, 36 deg) and spinning
    ((-4.8, -7.2, -5.2) rad/s), thrown at 0.3 m/s with friction 0.3 onto a table from 5 cm
    (where the stiff baseline's Newton once failed: docs/reliability.md#6-stability-suite): the
    stiff baseline completes the whole 0.4 s demo, and the box lands (it reaches the table: a pair
    within dhat)."""
    from tinyscene import SPINNING_BOX_SCENE

    path = tmp_path / "spinning-box.toml"
    path.write_text(SPINNING_BOX_SCENE)
    sc = load_scene(str(path))
    assert sc.stiff.E == 1e13
    stage = build_stage(sc, "demo", size="small")
    t0 = time.perf_counter()
    tr = stage.simulator("stiff").rollout(stage.steps)
    rec = _check_stiff_run(stage, tr, "spinning box demo")
    assert np.nanmin(tr.diagnostics["min_distance_m"]) < stage.model.options.dhat  # it did touch the table
    _log(dict(test="stiff_spinning_box_demo", **rec, wall_s=round(time.perf_counter() - t0, 1)))
