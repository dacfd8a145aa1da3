"""The attacker environment: a Gymnasium wrapper of ``rbadv.attack.problem.AttackProblem``.

One step simulates a scene's ``construct`` stage with a material field and scores it; what the
action, the moment modes and the reward are is the problem's (``rbadv.attack.problem``).

Action: the attacked template's normalised material field, a Box in [-1, 1] of shape (T, F),
float32 (F = 4: E, nu, rho, alpha; 3 where the scene keeps alpha = 1).

Observation (float32, ``OBS_NAMES``): the tracked body's final centre of mass, orientation (rotation
vector of R_adv R_ref^T), linear and angular velocity relative to the reference run's, the ten
signed relative moment residuals (m - m_ref) / scale of the simulated field, and the divergence.
``reset`` returns the reference against itself (zeros). An episode terminates only when a
simulation fails (below); truncation comes from ``max_episode_steps`` at registration.

``info`` of ``step``: objective, divergence, target_cost (directed scenes), penalty, moments,
moment_residuals, max_moment_residual, rotation_deg, direction_deg (angle between the final
centre-of-mass velocity directions), diagnostics (steps, newton_iterations, min_det_F, internal_steps,
retries and rejected_steps (the forward's halved-step retries and error-control rejections;
gradient-free steps only), ...; wall times are in ``env.last_timings``, as ``info`` must be
deterministic) and, with ``gradients=True``, ``gradient``: d reward / d action, float32 (T, F),
from the adjoint.

Failures. ``step`` never raises for an action inside the action space (one outside it, or not
finite, raises ValueError). A simulation that still fails after the simulator's own retries
(``SimOptions.min_step``), or whose reward, observation or gradient would not be finite, ends the
episode: ``step`` returns
- observation: zeros (the reset observation: nothing was measured) except the moment residuals
  of the field, which are known without simulating it;
- reward: ``failure_reward`` when given, else the reward of the reference field (no attack: 0 for
  ``divergence`` scenes, -(x_c^ref - target)^2 for ``target_x`` ones; with ``robust``, the mean
  over the perturbed starts) minus the action's moment penalty in ``penalty`` mode. So a failure
  is never worth more than not attacking in a divergence scene, depends on the action alone
  (deterministic, Markov), and is on the scene's own scale; in a directed scene an attack can
  score below the reference, so give ``failure_reward`` below the rewards you expect (e.g.
  -(scene size)^2) if failures must never pay;
- terminated=True, truncated=False: the attempt has no outcome to build on;
- ``info``: ``simulation_failed`` (``failure_record``: the error's message and cause, completed
  steps, retries, ...), penalty, moments, moment_residuals, max_moment_residual, diagnostics
  (steps, completed_steps, retries); no objective, divergence or gradient (none was computed).
``evaluate`` (the attack loop's entry, which halves its own Adam step on a failure) still raises
``rbadv.runtime.errors.SimulationError``; so do ``reset`` and ``step`` when the reference field itself
cannot be simulated (a problem of the scene, not of an action; with ``robust``, a perturbed
start's reference). Nothing non-finite is returned.
"""
from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from rbadv.attack.problem import AttackProblem
from rbadv.attack.attempt import Attempt, failure_record
from rbadv.runtime.errors import SimulationError

OBS_NAMES = (
    ("com_x", "com_y", "com_z")
    + ("rot_x", "rot_y", "rot_z")
    + ("vel_x", "vel_y", "vel_z")
    + ("angvel_x", "angvel_y", "angvel_z")
    + tuple(f"residual_{n}" for n in ("m0", "m1_x", "m1_y", "m1_z", "m2_xx", "m2_yy", "m2_zz", "m2_xy", "m2_xz",
                                        "m2_yz"))
    + ("divergence",)
)
"""observation entries: relative final com [m], rotation vector [rad], velocity [m/s], angular
velocity [rad/s] (adversarial minus reference), moment residuals [-], divergence [m^2]"""

OBS_LIMIT = float(np.finfo(np.float32).max)
"""bound of the observation box (finite float32: an observation that overflows it raises)"""


class AttackEnv(gym.Env):
    """Attacker environment on one scene (module docstring): a thin wrapper of ``env.problem``.

    gradients: put d reward / d action in ``info["gradient"]``. failure_reward: the reward of a
    step whose simulation fails (None: the reference's reward minus the action's moment penalty;
    module docstring, "Failures"). ``scene`` and every other keyword make the problem: a
    ``ProblemConfig`` or its fields (``rbadv.attack.config``: size, moment_mode, max_steps,
    objective, robust, accuracy, ...). The problem's attributes and methods (``evaluate``, ``reference``,
    ``bounds``, ``scene``, ``stage``, ``num_tets``, ``steps``, ``starts``, ...) are the env's too.
    """

    metadata = {"render_modes": []}

    def __init__(self, scene="ball", *, gradients: bool = False, failure_reward: float | None = None,
                 render_mode: str | None = None, **options):
        if render_mode is not None:
            raise ValueError(f"render_mode: {render_mode!r} is not supported (allowed: None)")
        if failure_reward is not None and not (isinstance(failure_reward, (int, float))
                                               and not isinstance(failure_reward, bool) and math.isfinite(failure_reward)):
            raise ValueError(f"failure_reward: expected a finite number or None, got {failure_reward!r}")
        self.problem = AttackProblem(scene, **options)
        self.gradients = bool(gradients)
        self.failure_reward = None if failure_reward is None else float(failure_reward)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=self.problem.shape, dtype=np.float32)
        self.observation_space = gym.spaces.Box(-OBS_LIMIT, OBS_LIMIT, shape=(len(OBS_NAMES),), dtype=np.float32)

    def __getattr__(self, name: str):
        """The problem's attributes and methods (``bounds``, ``scene``, ``stage``, ``evaluate``, ...)."""
        if name.startswith("__") or name == "problem":  # copy/pickle probe an instance without __init__
            raise AttributeError(name)
        return getattr(self.problem, name)

    def evaluate(self, action, *, gradients: bool = False, schedule: list | None = None) -> Attempt:
        """``AttackProblem.evaluate``: raises SimulationError on a failed simulation (``step`` does not)."""
        return self.problem.evaluate(action, gradients=gradients, schedule=schedule)

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.problem.references()
        return np.zeros(len(OBS_NAMES), dtype=np.float32), {}

    def step(self, action):
        p = self.problem
        prep = p.prepare(action)  # an action outside the Box raises ValueError (nothing is clamped)
        p.references()  # a reference that cannot be simulated is the scene's problem: it raises
        try:
            ev = p.evaluate_prepared(prep, gradients=self.gradients)
            obs = ev.observation()
        except SimulationError as e:
            return self._failed_step(prep, e)
        info = dict(objective=ev.objective, divergence=ev.divergence, penalty=ev.penalty, moments=ev.moments,
                    moment_residuals=ev.moment_residuals, max_moment_residual=ev.max_moment_residual,
                    rotation_deg=ev.rotation_deg, direction_deg=ev.direction_deg, diagnostics=ev.diagnostics)
        if ev.target_cost is not None:
            info["target_cost"] = ev.target_cost
        if ev.gradient is not None:
            info["gradient"] = ev.gradient.astype(np.float32)
        return obs, float(ev.reward), False, False, info

    def _failed_step(self, prep, err: SimulationError):
        """``step``'s return for an action whose simulation failed (module docstring, "Failures")."""
        p = self.problem
        residuals = prep.residuals
        reward = p.reference_reward() - prep.penalty if self.failure_reward is None else self.failure_reward
        obs = np.zeros(len(OBS_NAMES), dtype=np.float32)
        obs[12:22] = residuals.astype(np.float32)
        failed = failure_record(err)
        info = dict(simulation_failed=failed, penalty=prep.penalty, moments=prep.moments, moment_residuals=residuals,
                    max_moment_residual=float(np.abs(residuals).max()),
                    diagnostics=dict(steps=int(p.steps), completed_steps=failed["completed_steps"],
                                     retries=failed["retries"]))
        p.last_timings = {}
        return obs, float(reward), True, False, info
