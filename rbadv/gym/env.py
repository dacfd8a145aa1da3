"""The attacker environment: one step simulates a scene's ``construct`` stage with a material field.

Action: the attacked body template's material field in its normalised form (``rbadv.material_field``),
shape (T, F), in [-1, 1]: columns E (log scale), nu, rho and alpha, or E, nu, rho where the scene
keeps alpha = 1 (star, bat). T is the number of tets of the attacked template's mesh; every
instance of that template in the stage takes the field, other bodies keep their reference.

Moments (``moment_mode``):
- ``"project"`` (default): the field is made moment-exact before it is simulated
  (``rbadv.projection.project_material_field``), and gradients are differentiated through the
  projection (``rbadv.differentiable_projection``).
- ``"penalty"``: the field is simulated as given; reward = objective - c * moment_penalty.
- ``"none"``: simulated as given, no moment term.

Reward (the attack's objective, ``scene.objective.kind``; the terms are ``rbadv.objective``'s):
- ``divergence`` (undirected) [m^2]: D, the mass-weighted mean squared distance of the tracked
  body's vertices from the reference run's over the construct stage, plus their final velocity
  difference extrapolated over ``horizon`` tau [s] (default: the demo's duration beyond the
  construct stage's); ``orientation_weight`` w scales its non-centre-of-mass part (w = 0: the
  centre of mass's path and velocity alone, the direction of travel).
- ``target_x`` (directed) [m^2]: -(x_c(S) - target)^2, x_c the tracked body's final centre of mass x.
The tracked body is the objective's ``body`` when the scene names one, else the attacked body.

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
``rbadv.errors.SimulationError``; so do ``reset`` and ``step`` when the reference field itself
cannot be simulated (a problem of the scene, not of an action; with ``robust``, a perturbed
start's reference). Nothing non-finite is returned.
"""
from __future__ import annotations

import math
import os
import time

import gymnasium as gym
import numpy as np
import torch

from ..errors import SimulationError
from ..differentiable_projection import projected_parts, value_with_gradient
from ..material_field import MaterialField, from_normalised_torch
from ..moments import MOMENT_MODES, body_size, moment_matrix, moment_penalty, moment_scales
from ..objective import Objective
from ..projection import mass_bounds, project_material_field
from ..scenes import load_scene
from ..scenes.build import build_stage, template_mesh
from ..scenes.outcome import rigid_motion
from ..sim.energies import inertia, neo_hookean
from ..sim.simulator import Material
from ..trajectory import Trajectory
from .results import Evaluation, failure_record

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

FIELDS = ("E", "nu", "rho", "alpha")


_FORKED = False
"""set in a child process made by fork (gymnasium's async vector env on Linux)"""


def _after_fork_in_child() -> None:
    """A forked child inherits the parent's GNU OpenMP thread team in a state it cannot use: its
    first OpenMP parallel region waits forever (e.g. a torch indexing op, and CHOLMOD's
    supernodal factorisation, whose OpenMP loops name their own thread count). So the child runs
    torch on one intra-op thread (no team) and ``AttackEnv`` picks a linear solver without OpenMP."""
    global _FORKED
    _FORKED = True
    torch.set_num_threads(1)


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)
OBS_LIMIT = float(np.finfo(np.float32).max)
"""bound of the observation box (finite float32: an observation that overflows it raises)"""
_REFERENCE_CACHE: dict = {}


def _finite_min(a) -> float:
    """Smallest finite entry (inf when there is none, e.g. no contact pair within dhat)."""
    a = np.asarray(a, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(a.min()) if a.size else math.inf


class AttackEnv(gym.Env):
    """Attacker environment on one scene (module docstring).

    scene: a scene name (``envs/NAME.toml``) or path. size: "full" or "small" (the scene's
    reduced meshes). gradients: put d reward / d action in ``info["gradient"]``. moment_mode:
    "project" | "penalty" | "none". penalty_coefficient: c >= 0 of the penalty mode [m^2].
    max_steps: simulate at most this many construct steps (None: the stage's duration; tests use
    a few). horizon: tau [s] of the divergence's velocity term (None: demo minus construct
    duration). orientation_weight: w >= 0 of the divergence's non-centre-of-mass part.
    failure_reward: the reward of a step whose simulation fails (None: the reference's reward
    minus the action's moment penalty; module docstring, "Failures").
    newton_tol: override of the scene's Newton tolerance [m/s]. linear_solver: the simulator's
    backend ("auto": CHOLMOD, except in a forked child process where CHOLMOD's OpenMP
    hangs: cholespy, else scipy). checkpoint: the adjoint's low-memory mode (refactorise in backward).
    robust: K > 0 scores an action by the mean over K construct stages with perturbed throws
    (``rbadv.robust.perturbed_scene``, seeded by robust_seed; one simulation and adjoint each); a
    failure in any start fails the step (``info["simulation_failed"]["start"]``), and the failure
    reward is then the mean of the starts' reference rewards.
    """

    metadata = {"render_modes": []}

    def __init__(self, scene: str = "ball", *, size: str = "full", gradients: bool = False,
                 moment_mode: str = "project", penalty_coefficient: float = 1.0, max_steps: int | None = None,
                 horizon: float | None = None, orientation_weight: float = 1.0, newton_tol: float | None = None,
                 linear_solver: str = "auto", checkpoint: bool = False, failure_reward: float | None = None,
                 render_mode: str | None = None, robust: int = 0, robust_seed: int = 0):
        if render_mode is not None:
            raise ValueError(f"render_mode: {render_mode!r} is not supported (allowed: None)")
        if moment_mode not in MOMENT_MODES:
            raise ValueError(f"moment_mode: {moment_mode!r} is not one of {MOMENT_MODES}")
        if not (isinstance(penalty_coefficient, (int, float)) and math.isfinite(penalty_coefficient)
                and penalty_coefficient >= 0):
            raise ValueError(f"penalty_coefficient: expected a finite number >= 0, got {penalty_coefficient!r}")
        if max_steps is not None and not (isinstance(max_steps, int) and max_steps >= 1):
            raise ValueError(f"max_steps: expected an integer >= 1 or None, got {max_steps!r}")
        if horizon is not None and not (isinstance(horizon, (int, float)) and math.isfinite(horizon) and horizon >= 0):
            raise ValueError(f"horizon: expected a finite number >= 0 [s] or None, got {horizon!r}")
        if not (isinstance(orientation_weight, (int, float)) and math.isfinite(orientation_weight)
                and orientation_weight >= 0):
            raise ValueError(f"orientation_weight: expected a finite number >= 0, got {orientation_weight!r}")
        self.orientation_weight = float(orientation_weight)
        if failure_reward is not None and not (isinstance(failure_reward, (int, float))
                                               and not isinstance(failure_reward, bool) and math.isfinite(failure_reward)):
            raise ValueError(f"failure_reward: expected a finite number or None, got {failure_reward!r}")
        self.failure_reward = None if failure_reward is None else float(failure_reward)
        if newton_tol is not None and not (isinstance(newton_tol, (int, float)) and newton_tol > 0):
            raise ValueError(f"newton_tol: expected a number > 0 [m/s] or None, got {newton_tol!r}")
        if not (isinstance(robust, int) and not isinstance(robust, bool) and 0 <= robust <= 1000):
            raise ValueError(f"robust: expected a number of perturbed starts in [0, 1000], got {robust!r}")
        self.scene = load_scene(scene)
        self.scene_arg, self.size, self.gradients = scene, size, bool(gradients)
        self.moment_mode, self.penalty_coefficient = moment_mode, float(penalty_coefficient)
        self.checkpoint = bool(checkpoint)
        if linear_solver == "auto" and _FORKED:  # CHOLMOD's OpenMP hangs in a forked child
            from ..sim.linear import available_backends

            linear_solver = next(b for b in available_backends() if b != "cholmod")
        self.linear_solver = linear_solver
        opts = dict(linear_solver=linear_solver)
        if newton_tol is not None:
            opts["newton_tol"] = float(newton_tol)
        self._options = opts
        self.stage = build_stage(self.scene, "construct", size=size, linear_solver=linear_solver, options=opts)
        self.steps = self.stage.steps if max_steps is None else min(self.stage.steps, max_steps)
        sc = self.scene
        self.horizon = float(max(sc.demo.duration - sc.construct.duration, 0.0) if horizon is None else horizon)
        self.bounds = sc.bounds
        self.template = sc.attacked_template
        self.mesh = template_mesh(sc, self.template, size)
        self.num_tets = self.mesh.num_tets
        self.volumes = self.mesh.volumes
        self.A = moment_matrix(self.mesh.vertices, self.mesh.tets)
        ref = sc.templates[self.template].reference
        self.reference_field = MaterialField.uniform(self.num_tets, ref.E, ref.nu, ref.rho)
        self.m_ref = self.A @ self.reference_field.per_tet_mass(self.volumes)
        self.scales = moment_scales(self.m_ref[0], body_size(self.mesh.vertices))
        self.mass_lo, self.mass_hi = mass_bounds(self.volumes, self.bounds)
        bodies = self.stage.bodies
        self.attacked_bodies = [i for i, b in enumerate(bodies) if b.instance.template == self.template]
        names = [b.instance.name for b in bodies]
        obj = sc.objective
        self.objective_kind = obj["kind"]
        tracked = obj.get("body")
        if tracked is not None:
            match = [i for i, b in enumerate(bodies) if b.instance.name == tracked or b.instance.template == tracked]
            if not match:
                raise ValueError(f"{sc.path}: objective.body: {tracked!r} is not a construct body (allowed: {names})")
            self.tracked = match[0]
        else:
            self.tracked = self.attacked_bodies[0]
        self.target = float(obj.get("target", 0.0))
        F = self.bounds.num_fields
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(self.num_tets, F), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-OBS_LIMIT, OBS_LIMIT, shape=(len(OBS_NAMES),), dtype=np.float32)
        self._ref = None
        self.last_timings: dict = {}
        """wall times [s] of the last evaluation: forward_s, backward_s, wall_s"""
        self.robust, self.robust_seed = int(robust), int(robust_seed)
        self.starts: list[AttackEnv] = []
        """with ``robust`` = K: K envs on construct stages with perturbed throws (``rbadv.robust``);
        the objective is then their mean (expectation over the perturbations), one adjoint each"""
        if self.robust:
            from ..robust import perturbed_scene

            rng = np.random.default_rng(self.robust_seed)
            self.starts = [AttackEnv(perturbed_scene(self.scene, rng, "construct"), size=size, gradients=gradients,
                                     moment_mode=moment_mode, penalty_coefficient=penalty_coefficient,
                                     max_steps=max_steps, horizon=horizon, orientation_weight=orientation_weight,
                                     newton_tol=newton_tol, linear_solver=linear_solver, checkpoint=checkpoint,
                                     failure_reward=failure_reward)
                           for _ in range(self.robust)]

    # ------------------------------------------------------------------ reference
    def reference(self) -> Trajectory:
        """The reference material's construct run (computed once per process and configuration)."""
        if self._ref is None:
            starts = tuple((b.name, tuple(b.position), tuple(np.asarray(b.velocity))) for b in self.scene.construct.bodies)
            key = (str(self.scene.path), self.size, self.steps, tuple(sorted(self._options.items())), starts)
            if key not in _REFERENCE_CACHE:
                _REFERENCE_CACHE[key] = self.stage.simulator("reference").rollout(self.steps)
            self._ref = _REFERENCE_CACHE[key]
            s, e = self.stage.model.body_vertex_ranges[self.tracked]
            m = self._ref.vertex_masses[s:e]
            self.objective = Objective(self.objective_kind, s, e, torch.from_numpy(self._ref.positions[:, s:e]),
                                       torch.from_numpy(self._ref.velocities[:, s:e]), torch.from_numpy(m / m.sum()),
                                       self.horizon, self.orientation_weight, self.target)
            self._ref_motion = rigid_motion(self._ref, self.tracked)
        return self._ref

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._references()
        return np.zeros(len(OBS_NAMES), dtype=np.float32), {}

    def _references(self) -> None:
        """The reference runs that ``step`` scores against (the perturbed starts' with ``robust``);
        one that cannot be simulated is the scene's problem: SimulationError."""
        for env in self.starts or [self]:
            env.reference()

    def step(self, action):
        x = self.check_action(action)  # an action outside the Box raises ValueError (nothing is clamped)
        self._references()  # a reference that cannot be simulated is the scene's problem: it raises
        try:
            ev = self.evaluate(x, gradients=self.gradients)
            obs = ev.observation()
        except SimulationError as e:
            return self._failed_step(x, e)
        info = dict(objective=ev.objective, divergence=ev.divergence, penalty=ev.penalty, moments=ev.moments,
                    moment_residuals=ev.moment_residuals, max_moment_residual=ev.max_moment_residual,
                    rotation_deg=ev.rotation_deg, direction_deg=ev.direction_deg, diagnostics=ev.diagnostics)
        if ev.target_cost is not None:
            info["target_cost"] = ev.target_cost
        if ev.gradient is not None:
            info["gradient"] = ev.gradient.astype(np.float32)
        return obs, float(ev.reward), False, False, info

    def reference_reward(self) -> float:
        """The reward of the reference field itself (no attack): 0 for ``divergence`` scenes,
        -(x_c^ref(S) - target)^2 for ``target_x`` ones (its moment penalty is 0); with ``robust``,
        the mean over the perturbed starts."""
        if self.starts:
            return float(np.mean([env.reference_reward() for env in self.starts]))
        ref = self.reference()
        return float(self.objective.value(torch.from_numpy(ref.positions), torch.from_numpy(ref.velocities)))

    def _failed_step(self, x: np.ndarray, err: SimulationError):
        """``step``'s return for an action whose simulation failed (module docstring, "Failures")."""
        _, fld, _, m, residuals = self._field(x)
        penalty = self._penalty_value(fld)
        reward = self.reference_reward() - penalty if self.failure_reward is None else self.failure_reward
        obs = np.zeros(len(OBS_NAMES), dtype=np.float32)
        obs[12:22] = residuals.astype(np.float32)
        failed = failure_record(err)
        info = dict(simulation_failed=failed, penalty=penalty, moments=m, moment_residuals=residuals,
                    max_moment_residual=float(np.abs(residuals).max()),
                    diagnostics=dict(steps=int(self.steps), completed_steps=failed["completed_steps"],
                                     retries=failed["retries"]))
        self.last_timings = {}
        return obs, float(reward), True, False, info

    # ------------------------------------------------------------------ evaluation
    def check_action(self, action) -> np.ndarray:
        """The action as float64 (T, F); ValueError naming the problem for a bad one (never clamped)."""
        a = np.asarray(action)
        F = self.bounds.num_fields
        if a.shape != (self.num_tets, F):
            raise ValueError(f"action: expected shape ({self.num_tets}, {F}) (tets x fields"
                             f" {', '.join(self.bounds.field_names)}), got {a.shape}")
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"action: expected a float array, got dtype {a.dtype}")
        a = a.astype(np.float64)
        bad = ~(np.abs(a) <= 1.0)
        if bad.any():
            i, j = np.argwhere(bad)[0]
            raise ValueError(f"action: {int(bad.sum())} entries outside the allowed range [-1, 1] or not finite"
                             f" (first: tet {i}, field {self.bounds.field_names[j]}, value {a[i, j]!r})")
        return a

    def evaluate(self, action, *, gradients: bool = False, schedule: list | None = None) -> Evaluation:
        """Simulate the construct stage with ``action`` (float32 or float64 (T, F) in [-1, 1]) and
        score it; ``gradients`` adds d reward / d action (float64) from the adjoint. schedule:
        replay an earlier evaluation's internal steps (``diagnostics["schedule"]``): the gradient
        is that of the discretisation with those steps held fixed."""
        x = self.check_action(action)
        if self.starts:
            return self._evaluate_robust(x, gradients, schedule)
        self.reference()
        field0, fld, proj, m, residuals = self._field(x)
        t0 = time.perf_counter()
        if gradients:
            out = self._evaluate_with_gradient(x, field0, fld, proj, schedule)
        else:
            out = self._evaluate_forward(fld, schedule)
        qs, vs, penalty, grad, diag, traj = out
        sched = diag.pop("schedule")
        timings = dict(forward_s=diag.pop("forward_s"), backward_s=diag.pop("backward_s"),
                       wall_s=time.perf_counter() - t0)
        self.last_timings = timings
        div, target_cost = (float(v) for v in self.objective.terms(torch.from_numpy(qs), torch.from_numpy(vs)))
        target_cost = target_cost if self.objective_kind == "target_x" else None
        objective = div if target_cost is None else -target_cost
        rigid, rot_deg, dir_deg = self._rigid_differences(qs, vs, fld)
        ev = Evaluation(reward=objective - penalty, objective=objective, divergence=div, target_cost=target_cost,
                        penalty=penalty, field=fld, normalised=fld.to_normalised(self.bounds), moments=m,
                        moment_residuals=residuals, rigid=rigid, rotation_deg=rot_deg, direction_deg=dir_deg,
                        diagnostics=diag, timings=timings, gradient=grad, trajectory=traj, schedule=sched)
        for name, v in (("reward", ev.reward), ("divergence", div)):
            if not math.isfinite(v):
                raise SimulationError(f"evaluate: the {name} is not finite ({v})", diagnostics=dict(cause="nonfinite"))
        return ev

    def _field(self, x: np.ndarray):
        """(field of the action, field simulated, projection or None, its moments (10,), signed
        relative moment residuals (10,)) for a checked action x (T, F)."""
        field0 = MaterialField.from_normalised(x, self.bounds)
        proj = None
        if self.moment_mode == "project":
            fld, proj = project_material_field(field0, self.mesh.vertices, self.mesh.tets, self.bounds, self.m_ref,
                                               A=self.A, volumes=self.volumes)
        else:
            fld = field0
        m = self.A @ fld.per_tet_mass(self.volumes)
        return field0, fld, proj, m, (m - self.m_ref) / self.scales

    def _evaluate_robust(self, x: np.ndarray, gradients: bool, schedule) -> Evaluation:
        """The mean over the perturbed starts: reward, objective and gradient are means (the
        gradient of the mean is the mean of the per-start adjoint gradients); schedule: one per start."""
        evs = []
        for i, s in enumerate(self.starts):
            try:
                evs.append(s.evaluate(x, gradients=gradients, schedule=None if schedule is None else schedule[i]))
            except SimulationError as e:  # say which start failed (step ends the episode on it)
                raise SimulationError(f"perturbed start {i} of {len(self.starts)}: {e}", trajectory=e.trajectory,
                                      diagnostics=dict(e.diagnostics, start=i)) from e
        mean = lambda key: float(np.mean([getattr(e, key) for e in evs]))  # noqa: E731
        e0 = evs[0]
        diag = {k: sum(e.diagnostics[k] for e in evs)
                for k in ("newton_iterations", "internal_steps", "retries", "rejected_steps") if k in e0.diagnostics}
        diag.update(steps=e0.diagnostics["steps"], starts=len(evs), min_det_F=min(e.diagnostics["min_det_F"] for e in evs),
                    start_objectives=[e.objective for e in evs])
        timings = {k: sum(e.timings[k] for e in evs) for k in e0.timings}
        self.last_timings = timings
        tc = None if e0.target_cost is None else mean("target_cost")
        return Evaluation(reward=mean("reward"), objective=mean("objective"), divergence=mean("divergence"),
                          target_cost=tc, penalty=e0.penalty, field=e0.field, normalised=e0.normalised,
                          moments=e0.moments, moment_residuals=e0.moment_residuals, rigid=e0.rigid,
                          rotation_deg=mean("rotation_deg"), direction_deg=mean("direction_deg"), diagnostics=diag,
                          timings=timings, gradient=None if not gradients else np.mean([e.gradient for e in evs], 0),
                          trajectory=e0.trajectory, schedule=[e.schedule for e in evs])

    def _material(self, parts: dict) -> Material:
        """All bodies' per-tet tensors: the attacked template's bodies take ``parts`` (T,) tensors."""
        cols = {k: [] for k in FIELDS}
        for i, b in enumerate(self.stage.bodies):
            T = b.mesh.num_tets
            if i in self.attacked_bodies:
                for k in FIELDS:
                    cols[k].append(parts[k])
            else:
                r = self.scene.templates[b.instance.template].reference
                for k, v in zip(FIELDS, (r.E, r.nu, r.rho, 1.0)):
                    cols[k].append(torch.full((T,), float(v), dtype=torch.float64))
        return Material(*(torch.cat(cols[k]) for k in FIELDS))

    def _min_det_F(self, qs: np.ndarray) -> float:
        mdl = self.stage.model
        with torch.no_grad():
            dets = [float(neo_hookean.det3(neo_hookean.deformation_gradient(torch.from_numpy(q), mdl.tets_t,
                                                                             mdl.dm_inv)).min()) for q in qs[1:]]
        return min(dets) if dets else 1.0

    def _evaluate_forward(self, fld: MaterialField, schedule=None):
        sim = self.stage.simulator("adversarial", fld)
        tr = sim.rollout(self.steps, schedule=schedule)
        d = tr.diagnostics
        diag = dict(steps=int(self.steps), newton_iterations=int(d["newton_iterations"].sum()),
                    max_step_newton_iterations=int(d["newton_iterations"].max()),
                    forward_s=float(d["wall_s"].sum()), backward_s=0.0,
                    min_distance_m=_finite_min(d["min_distance_m"]), min_det_F=float(d["min_det_F"].min()),
                    internal_steps=int(d["substeps"].sum()), retries=int(np.nansum(d["retries"])),
                    rejected_steps=int(np.nansum(d["rejected"])),
                    schedule=tr.metadata["schedule"])  # popped by evaluate
        penalty = self._penalty_value(fld)
        return tr.positions, tr.velocities, penalty, None, diag, tr

    def _penalty_value(self, fld: MaterialField) -> float:
        if self.moment_mode != "penalty":
            return 0.0
        w = torch.from_numpy(fld.per_tet_mass(self.volumes))
        return float(moment_penalty(w, self.A, self.m_ref, self.scales, self.penalty_coefficient))

    def _evaluate_with_gradient(self, x: np.ndarray, field0: MaterialField, fld: MaterialField, proj, schedule=None):
        from ..sim.adjoint import differentiable_rollout

        xt = torch.from_numpy(x.copy()).requires_grad_(True)
        f0 = from_normalised_torch(xt, self.bounds)
        V = torch.from_numpy(self.volumes)
        parts = {k: value_with_gradient(f0[k], torch.from_numpy(getattr(field0, k))) for k in FIELDS}
        if self.moment_mode == "project":
            parts = projected_parts(parts, field0, fld, proj, self.A, self.volumes, self.bounds)
        penalty_t = torch.zeros((), dtype=torch.float64)
        if self.moment_mode == "penalty":
            penalty_t = moment_penalty(parts["rho"] * parts["alpha"] * V, self.A, self.m_ref, self.scales,
                                       self.penalty_coefficient)
        mat = self._material(parts)
        rec: dict = {}
        qs, vs = differentiable_rollout(self.stage.model, mat, self.steps, checkpoint=self.checkpoint, record=rec,
                                        schedule=schedule)
        qs_t, vs_t = torch.stack(qs), torch.stack(vs)
        reward = self.objective.value(qs_t, vs_t) - penalty_t
        t0 = time.perf_counter()
        reward.backward()
        backward_s = time.perf_counter() - t0
        g = xt.grad
        if g is None:  # the reward does not depend on the field (e.g. no contact in the steps simulated)
            g = torch.zeros_like(xt)
        grad = g.numpy().copy()
        if not np.isfinite(grad).all():
            raise SimulationError("evaluate: the gradient is not finite", diagnostics=dict(cause="nonfinite"))
        qn, vn = qs_t.detach().numpy(), vs_t.detach().numpy()
        fw = rec.get("forward", [])
        bw = rec.get("backward", [])
        diag = dict(steps=int(self.steps), newton_iterations=int(sum(d["newton_iterations"] for d in fw)),
                    max_step_newton_iterations=int(max((d["newton_iterations"] for d in fw), default=0)),
                    forward_s=float(sum(d["wall_s"] for d in fw)), backward_s=backward_s,
                    cg_iterations=int(sum(max(d.get("cg_iterations", 0), 0) for d in bw)),
                    min_det_F=self._min_det_F(qn), internal_steps=len(fw), schedule=rec["schedule"])
        return qn, vn, float(penalty_t.detach()), grad, diag, None

    def _rigid_differences(self, qs: np.ndarray, vs: np.ndarray, fld: MaterialField):
        from scipy.spatial.transform import Rotation

        ref = self.reference()
        mdl = self.stage.model
        mat = self._material({k: torch.from_numpy(getattr(fld, k)) for k in FIELDS})
        masses = inertia.lumped_masses(mdl.tets_t, mat.rho * mat.alpha * mdl.volumes, mdl.num_vertices).numpy()
        last = slice(len(qs) - 1, len(qs))
        first = np.concatenate([qs[:1], qs[last]])
        tr = Trajectory(times=ref.times[[0, -1]], positions=first, velocities=np.concatenate([vs[:1], vs[last]]),
                        tets=ref.tets, surface_faces=ref.surface_faces, body_names=ref.body_names,
                        body_vertex_ranges=ref.body_vertex_ranges, vertex_masses=masses)
        adv = rigid_motion(tr, self.tracked)
        rm = self._ref_motion
        R = Rotation.from_quat(adv.quat[-1, [1, 2, 3, 0]]) * Rotation.from_quat(rm.quat[-1, [1, 2, 3, 0]]).inv()
        rotvec = R.as_rotvec()
        rigid = dict(com=adv.com[-1] - rm.com[-1], rotvec=rotvec, vel=adv.lin_vel[-1] - rm.lin_vel[-1],
                     angvel=adv.ang_vel[-1] - rm.ang_vel[-1])
        a, b = adv.lin_vel[-1], rm.lin_vel[-1]
        na, nb = np.linalg.norm(a), np.linalg.norm(b)
        direction = float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0)))) if na > 0 and nb > 0 else 0.0
        return rigid, float(np.degrees(np.linalg.norm(rotvec))), direction
