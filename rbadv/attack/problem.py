"""The attack problem: one scene's ``construct`` stage simulated with a material field and scored.

What the attack (``rbadv.attack.run``) optimises and the Gymnasium environment (``rbadv.gym.env``)
wraps. One pass per evaluation: normalised action -> field -> per-tet mass -> moment projection ->
field -> simulator (forward, or forward and adjoint) -> objective (``rbadv.attack.objective``).

Action x: the attacked body template's material field in its normalised form
(``rbadv.field.material_field``), shape (T, F), in [-1, 1]: columns E (log scale), nu, rho and alpha, or
E, nu, rho where the scene keeps alpha = 1 (star, bat). T is the number of tets of the attacked
template's mesh; every instance of that template in the stage takes the field, other bodies keep
their reference.

Moments (``moment_mode``):
- ``"project"`` (default): the field is made moment-exact before it is simulated
  (``rbadv.moments.projection.project_material_field``), and gradients are differentiated through the
  projection (``rbadv.moments.jacobian``).
- ``"penalty"``: the field is simulated as given; reward = objective - c * moment_penalty.
- ``"none"``: simulated as given, no moment term.

Reward (the attack's objective, ``scene.objective.kind``; the terms are ``rbadv.attack.objective``'s):
- ``divergence`` (undirected) [m^2]: D, the mass-weighted mean squared distance of the tracked
  body's vertices from the reference run's over the construct stage, plus their final velocity
  difference extrapolated over ``horizon`` tau [s] (default: the demo's duration beyond the
  construct stage's); ``orientation_weight`` w scales its non-centre-of-mass part (w = 0: the
  centre of mass's path and velocity alone, the direction of travel).
- ``direction`` (undirected) [1]: 1 - cos theta between the tracked body's final centre-of-mass
  velocity and the reference run's.
- ``target_x`` (directed) [m^2]: -(x_c(S) - target)^2, x_c the tracked body's final centre of mass x.
- ``target_velocity`` (directed) [m^2]: -tau^2 |v_c(S) - velocity|^2, v_c the tracked body's
  final centre-of-mass velocity (its exit velocity once it has left the ground).
The tracked body is the objective's ``body`` when the scene names one, else the attacked body.

``evaluate`` raises ``rbadv.runtime.errors.SimulationError`` when a simulation fails after the
simulator's own retries, or when its reward or gradient would not be finite; ValueError for an
action outside [-1, 1] or of the wrong shape or dtype (nothing is clamped).
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from rbadv.attack.attempt import Attempt
from rbadv.attack.config import ProblemConfig
from rbadv.moments.jacobian import projected_parts, value_with_gradient
from rbadv.runtime.errors import SimulationError
from rbadv.field.material_field import MaterialField, from_normalised_torch
from rbadv.moments.matrix import body_size, moment_matrix, moment_penalty, moment_scales
from rbadv.attack.objective import Objective
from rbadv.moments.projection import MomentProjection, mass_bounds, project_material_field
from rbadv.scene import load_scene
from rbadv.scene.build import build_stage, template_mesh
from rbadv.scene.outcome import angle_between_deg, rigid_motion
from rbadv.sim.energies import inertia, neo_hookean
from rbadv.sim.simulator import Material
from rbadv.recording.trajectory import Trajectory

FIELDS = ("E", "nu", "rho", "alpha")

_FORKED = False
"""set in a child process made by fork (gymnasium's async vector env on Linux)"""


def _after_fork_in_child() -> None:
    """A forked child inherits the parent's GNU OpenMP thread team in a state it cannot use: its
    first OpenMP parallel region waits forever (e.g. a torch indexing op, and CHOLMOD's
    supernodal factorisation, whose OpenMP loops name their own thread count). So the child runs
    torch on one intra-op thread (no team) and ``AttackProblem`` picks a linear solver without OpenMP."""
    global _FORKED
    _FORKED = True
    torch.set_num_threads(1)


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)
_REFERENCE_CACHE: dict = {}
"""reference construct runs, one per process and configuration (``AttackProblem.reference``)"""


def _finite_min(a) -> float:
    """Smallest finite entry (inf when there is none, e.g. no contact pair within dhat)."""
    a = np.asarray(a, dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(a.min()) if a.size else math.inf


@dataclass
class PreparedField:
    """A checked action on its way to the simulator (``AttackProblem.prepare``): computed once per
    attempt and shared by the perturbed starts and the failure path."""

    x: np.ndarray
    """the action, float64 (T, F)"""
    field0: MaterialField
    """the action's field"""
    field: MaterialField
    """the field simulated (moment-projected in ``project`` mode, else ``field0``)"""
    projection: MomentProjection | None
    moments: np.ndarray
    """(10,) moments of ``field``"""
    residuals: np.ndarray
    """(10,) signed relative moment residuals (m - m_ref) / scale"""
    penalty: float
    """the moment penalty of ``field`` (``penalty`` mode, else 0)"""


class AttackProblem:
    """The attack problem on one scene (module docstring).

    ``AttackProblem(config)`` with a :class:`~rbadv.attack.config.ProblemConfig`, or
    ``AttackProblem(scene, **options)`` with that config's fields as keywords (size, moment_mode,
    max_steps, objective, robust, ...: what each means is documented there). With ``robust`` = K
    an action is scored by the mean over K construct stages with perturbed throws (``starts``, one
    simulation and adjoint each); a failure in any start fails the evaluation (its
    SimulationError's diagnostics name the ``start``).
    """

    def __init__(self, scene="ball", **options):
        cfg = scene if isinstance(scene, ProblemConfig) else ProblemConfig(scene, **options)
        if isinstance(scene, ProblemConfig) and options:
            raise ValueError(f"AttackProblem: a ProblemConfig and options {sorted(options)}: give one or the other")
        self.config = cfg
        """the problem's options (``rbadv.attack.config.ProblemConfig``), checked once"""
        from rbadv.scene.accuracy import with_accuracy

        self.scene = with_accuracy(load_scene(cfg.scene), cfg.accuracy)
        self.barrier_override = cfg.inversion_barrier is not None or cfg.inversion_barrier_stiffness is not None
        """whether the scene's inversion barrier was overridden"""
        self.scene_override = self.barrier_override or cfg.accuracy != "default"
        """whether this scene object differs from the file's (barrier, accuracy): the evaluation then runs it"""
        if self.barrier_override:
            from rbadv.scene.schema import with_inversion_barrier

            self.scene = with_inversion_barrier(self.scene, cfg.inversion_barrier, cfg.inversion_barrier_stiffness)
        w = cfg.orientation_weight  # None: the scene's [objective] orientation_weight, else 1
        self.orientation_weight = float(self.scene.objective.get("orientation_weight", 1.0) if w is None else w)
        self.scene_arg, self.size = cfg.scene, cfg.size
        self.moment_mode, self.penalty_coefficient = cfg.moment_mode, float(cfg.penalty_coefficient)
        self.checkpoint = bool(cfg.checkpoint)
        linear_solver = cfg.linear_solver
        if linear_solver == "auto" and _FORKED:  # CHOLMOD's OpenMP hangs in a forked child
            from rbadv.sim.linear import available_backends

            linear_solver = next(b for b in available_backends() if b != "cholmod")
        self.linear_solver = linear_solver
        opts = dict(linear_solver=linear_solver)
        if cfg.newton_tol is not None:
            opts["newton_tol"] = float(cfg.newton_tol)
        if cfg.factor_reuse_cg is not None:
            opts["factor_reuse_cg"] = int(cfg.factor_reuse_cg)
        self._options = opts
        self.stage = build_stage(self.scene, "construct", size=cfg.size, linear_solver=linear_solver, options=opts)
        self.steps = self.stage.steps if cfg.max_steps is None else min(self.stage.steps, cfg.max_steps)
        from rbadv.sim.adjoint.rollout import prescribed_motion_terms

        moving = prescribed_motion_terms(self.stage.model)
        self.step_control = cfg.step_control if cfg.step_control != "auto" else ("frozen" if moving else "differentiate")
        """the adjoint's step sizes: "differentiate" (the step controller's) or "frozen" (held)"""
        sc = self.scene
        tau = cfg.horizon
        self.horizon = float(max(sc.demo.duration - sc.construct.duration, 0.0) if tau is None else tau)
        self.bounds = sc.bounds
        self.template = sc.attacked_template
        self.mesh = template_mesh(sc, self.template, cfg.size)
        self.num_tets = self.mesh.num_tets
        self.volumes = self.mesh.volumes
        self.A = moment_matrix(self.mesh.vertices, self.mesh.tets)
        ref = sc.templates[self.template].reference
        self.reference_field = MaterialField.uniform(self.num_tets, ref.E, ref.nu, ref.rho,
                                                     viscosity=ref.viscosity if self.bounds.optimise_viscosity else None)
        self.m_ref = self.A @ self.reference_field.per_tet_mass(self.volumes)
        self.scales = moment_scales(self.m_ref[0], body_size(self.mesh.vertices))
        self.mass_lo, self.mass_hi = mass_bounds(self.volumes, self.bounds)
        bodies = self.stage.bodies
        self.attacked_bodies = [i for i, b in enumerate(bodies) if b.instance.template == self.template]
        names = [b.instance.name for b in bodies]
        obj = sc.objective
        self.objective_kind = obj["kind"] if cfg.objective is None else cfg.objective
        tracked = obj.get("body")
        if tracked is not None:
            match = [i for i, b in enumerate(bodies) if b.instance.name == tracked or b.instance.template == tracked]
            if not match:
                raise ValueError(f"{sc.path}: objective.body: {tracked!r} is not a construct body (allowed: {names})")
            self.tracked = match[0]
        else:
            self.tracked = self.attacked_bodies[0]
        self.target = float(obj.get("target", 0.0))
        self.target_velocity = tuple(float(c) for c in obj.get("velocity", (0.0, 0.0, 0.0)))
        self._ref = None
        self.last_timings: dict = {}
        """wall times [s] of the last evaluation: forward_s, backward_s, wall_s"""
        self.robust, self.robust_seed = cfg.robust, cfg.robust_seed
        self.starts: list[AttackProblem] = []
        """with ``robust`` = K: K problems on construct stages with perturbed throws (``rbadv.scene.perturb``);
        the objective is then their mean (expectation over the perturbations), one adjoint each"""
        if self.robust:
            from rbadv.scene.perturb import perturbed_scene

            rng = np.random.default_rng(self.robust_seed)
            self.starts = [AttackProblem(replace(cfg, scene=perturbed_scene(self.scene, rng, "construct"), robust=0,
                                                 robust_seed=0, inversion_barrier=None,
                                                 inversion_barrier_stiffness=None))
                           for _ in range(self.robust)]

    @property
    def fields(self) -> tuple[str, ...]:
        """the per-tet fields an action sets: E, nu, rho, alpha, and the viscosity where the bounds
        make it a field (``FIELDS`` otherwise)"""
        return FIELDS + (("viscosity",) if self.bounds.optimise_viscosity else ())

    @property
    def shape(self) -> tuple[int, int]:
        """(T, F) of an action"""
        return self.num_tets, self.bounds.num_fields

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
                                       self.horizon, self.orientation_weight, self.target, self.target_velocity)
            self._ref_motion = rigid_motion(self._ref, self.tracked)
        return self._ref

    def references(self) -> None:
        """The reference runs that evaluations score against (the perturbed starts' with ``robust``);
        one that cannot be simulated is the scene's problem: SimulationError."""
        for p in self.starts or [self]:
            p.reference()

    def reference_reward(self) -> float:
        """The reward of the reference field itself (no attack): 0 for ``divergence`` scenes,
        minus the reference's target cost for directed ones (its moment penalty is 0); with ``robust``,
        the mean over the perturbed starts."""
        if self.starts:
            return float(np.mean([p.reference_reward() for p in self.starts]))
        ref = self.reference()
        return float(self.objective.value(torch.from_numpy(ref.positions), torch.from_numpy(ref.velocities)))

    # ------------------------------------------------------------------ action -> field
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

    def prepare(self, action) -> PreparedField:
        """The action checked, its field, the field simulated (projected in ``project`` mode), its
        moments, residuals and penalty: everything known without simulating it."""
        x = self.check_action(action)
        field0 = MaterialField.from_normalised(x, self.bounds)
        proj = None
        if self.moment_mode == "project":
            fld, proj = project_material_field(field0, self.mesh.vertices, self.mesh.tets, self.bounds, self.m_ref,
                                               A=self.A, volumes=self.volumes)
        else:
            fld = field0
        w = fld.per_tet_mass(self.volumes)
        m = self.A @ w
        penalty = 0.0
        if self.moment_mode == "penalty":
            penalty = float(moment_penalty(torch.from_numpy(w), self.A, self.m_ref, self.scales,
                                           self.penalty_coefficient))
        return PreparedField(x, field0, fld, proj, m, (m - self.m_ref) / self.scales, penalty)

    @property
    def action_fields(self) -> tuple[str, ...]:
        """the names of the action's columns"""
        return self.bounds.field_names

    @property
    def field_bounds(self):
        """the box the simulated fields lie in (their files are saved with it)"""
        return self.bounds

    def save_field(self, fld: MaterialField, path) -> None:
        """Write a field this problem simulated (``MaterialField.save`` with ``field_bounds``)."""
        fld.save(path, self.field_bounds)

    def normalised(self, prep: PreparedField) -> np.ndarray:
        """The simulated field in the action's normalised form (the Attempt's ``normalised``)."""
        return prep.field.to_normalised(self.bounds)

    def parts(self, prep: PreparedField, xt: torch.Tensor) -> dict:
        """The simulated field's (T,) tensors (``self.fields``) as differentiable functions of the
        action ``xt`` (a leaf), their values ``prep.field``'s exactly."""
        f0 = from_normalised_torch(xt, self.bounds)
        parts = {k: value_with_gradient(f0[k], torch.from_numpy(getattr(prep.field0, k))) for k in self.fields}
        if self.moment_mode == "project":
            parts = projected_parts(parts, prep.field0, prep.field, prep.projection, self.A, self.volumes,
                                    self.bounds, w_bounds=(self.mass_lo, self.mass_hi))
        return parts

    def material(self, parts: dict) -> Material:
        """All bodies' per-tet tensors: the attacked template's bodies take ``parts`` (T,) tensors."""
        keys = FIELDS + ("viscosity",)
        cols = {k: [] for k in keys}
        damped = False
        for i, b in enumerate(self.stage.bodies):
            T = b.mesh.num_tets
            r = self.scene.templates[b.instance.template].reference
            damped = damped or r.viscosity > 0 or "viscosity" in parts
            full = lambda v: torch.full((T,), float(v), dtype=torch.float64)  # noqa: E731
            if i in self.attacked_bodies:
                for k in FIELDS:
                    cols[k].append(parts[k])
                cols["viscosity"].append(parts["viscosity"] if "viscosity" in parts else full(r.viscosity))
            else:
                for k, v in zip(keys, (r.E, r.nu, r.rho, 1.0, r.viscosity)):
                    cols[k].append(full(v))
        out = [torch.cat(cols[k]) for k in keys]
        return Material(*out[:4], out[4] if damped else None)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, action, *, gradients: bool = False, schedule: list | None = None) -> Attempt:
        """Simulate the construct stage with ``action`` (float32 or float64 (T, F) in [-1, 1]) and
        score it; ``gradients`` adds d reward / d action (float64) from the adjoint. schedule:
        replay an earlier evaluation's internal steps (``diagnostics["schedule"]``): the gradient
        is that of the discretisation with those steps held fixed."""
        return self.evaluate_prepared(self.prepare(action), gradients=gradients, schedule=schedule)

    def evaluate_prepared(self, prep: PreparedField, *, gradients: bool = False,
                          schedule: list | None = None) -> Attempt:
        """``evaluate`` of an action already through ``prepare``."""
        if self.starts:
            return self._evaluate_robust(prep, gradients, schedule)
        self.reference()
        fld = prep.field
        t0 = time.perf_counter()
        if gradients:
            out = self._evaluate_with_gradient(prep, schedule)
        else:
            out = self._evaluate_forward(prep, schedule)
        qs, vs, penalty, grad, diag, traj = out
        sched = diag.pop("schedule")
        timings = dict(forward_s=diag.pop("forward_s"), backward_s=diag.pop("backward_s"),
                       wall_s=time.perf_counter() - t0)
        self.last_timings = timings
        masses = self._lumped_masses(self.material({k: torch.from_numpy(getattr(fld, k)) for k in FIELDS}))
        scores = self.objective.scores(torch.from_numpy(qs), torch.from_numpy(vs), masses)
        objective, div, target_cost = (None if v is None else float(v) for v in scores)
        rigid, rot_deg, dir_deg = self._rigid_differences(qs, vs, masses.numpy())
        ev = Attempt(reward=objective - penalty, objective=objective, divergence=div, target_cost=target_cost,
                        penalty=penalty, field=fld, normalised=self.normalised(prep), moments=prep.moments,
                        moment_residuals=prep.residuals, rigid=rigid, rotation_deg=rot_deg, direction_deg=dir_deg,
                        diagnostics=diag, timings=timings, gradient=grad, trajectory=traj, schedule=sched)
        for name, v in (("reward", ev.reward), ("divergence", div)):
            if not math.isfinite(v):
                raise SimulationError(f"evaluate: the {name} is not finite ({v})", diagnostics=dict(cause="nonfinite"))
        return ev

    def _evaluate_robust(self, prep: PreparedField, gradients: bool, schedule) -> Attempt:
        """The mean over the perturbed starts: reward, objective and gradient are means (the
        gradient of the mean is the mean of the per-start adjoint gradients); schedule: one per start.
        The starts share the attacked template's mesh, so they share the prepared field."""
        evs = []
        for i, s in enumerate(self.starts):
            try:
                evs.append(s.evaluate_prepared(prep, gradients=gradients,
                                               schedule=None if schedule is None else schedule[i]))
            except SimulationError as e:  # say which start failed (step ends the episode on it)
                raise SimulationError(f"perturbed start {i} of {len(self.starts)}: {e}", trajectory=e.trajectory,
                                      diagnostics=dict(e.diagnostics, start=i)) from e
        mean = lambda key: float(np.mean([getattr(e, key) for e in evs]))  # noqa: E731
        e0 = evs[0]
        diag = {k: sum(e.diagnostics[k] for e in evs)
                for k in ("newton_iterations", "internal_steps", "retries", "rejected_steps", "factorizations",
                          "newton_cg_iterations") if k in e0.diagnostics}
        diag.update(steps=e0.diagnostics["steps"], starts=len(evs), min_det_F=min(e.diagnostics["min_det_F"] for e in evs),
                    start_objectives=[e.objective for e in evs])
        timings = {k: sum(e.timings[k] for e in evs) for k in e0.timings}
        self.last_timings = timings
        tc = None if e0.target_cost is None else mean("target_cost")
        return Attempt(reward=mean("reward"), objective=mean("objective"), divergence=mean("divergence"),
                          target_cost=tc, penalty=e0.penalty, field=e0.field, normalised=e0.normalised,
                          moments=e0.moments, moment_residuals=e0.moment_residuals, rigid=e0.rigid,
                          rotation_deg=mean("rotation_deg"), direction_deg=mean("direction_deg"), diagnostics=diag,
                          timings=timings, gradient=None if not gradients else np.mean([e.gradient for e in evs], 0),
                          trajectory=e0.trajectory, schedule=[e.schedule for e in evs])

    def _min_det_F(self, qs: np.ndarray) -> float:
        mdl = self.stage.model
        with torch.no_grad():
            dets = [float(neo_hookean.det3(neo_hookean.deformation_gradient(torch.from_numpy(q), mdl.tets_t,
                                                                             mdl.dm_inv)).min()) for q in qs[1:]]
        return min(dets) if dets else 1.0

    def _evaluate_forward(self, prep: PreparedField, schedule=None):
        sim = self.stage.simulator("adversarial", prep.field)
        tr = sim.rollout(self.steps, schedule=schedule)
        d = tr.diagnostics
        diag = dict(steps=int(self.steps), newton_iterations=int(d["newton_iterations"].sum()),
                    max_step_newton_iterations=int(d["newton_iterations"].max()),
                    forward_s=float(d["wall_s"].sum()), backward_s=0.0,
                    min_distance_m=_finite_min(d["min_distance_m"]), min_det_F=float(d["min_det_F"].min()),
                    internal_steps=int(d["substeps"].sum()), retries=int(np.nansum(d["retries"])),
                    rejected_steps=int(np.nansum(d["rejected"])),
                    schedule=tr.metadata["schedule"])  # popped by evaluate
        return tr.positions, tr.velocities, prep.penalty, None, diag, tr

    def _evaluate_with_gradient(self, prep: PreparedField, schedule=None):
        from rbadv.sim.adjoint.rollout import differentiable_rollout

        xt = torch.from_numpy(prep.x.copy()).requires_grad_(True)
        V = torch.from_numpy(self.volumes)
        parts = self.parts(prep, xt)
        penalty_t = torch.zeros((), dtype=torch.float64)
        if self.moment_mode == "penalty":
            penalty_t = moment_penalty(parts["rho"] * parts["alpha"] * V, self.A, self.m_ref, self.scales,
                                       self.penalty_coefficient)
        mat = self.material(parts)
        rec: dict = {}
        qs, vs = differentiable_rollout(self.stage.model, mat, self.steps, checkpoint=self.checkpoint, record=rec,
                                        schedule=schedule, step_control="frozen" if schedule is not None else self.step_control)
        qs_t, vs_t = torch.stack(qs), torch.stack(vs)
        reward = self.objective.value(qs_t, vs_t, self._lumped_masses(mat)) - penalty_t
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
                    factorizations=int(sum(d.get("factorizations", 0) for d in fw)),
                    newton_cg_iterations=int(sum(d.get("cg_iterations", 0) for d in fw)),
                    min_det_F=self._min_det_F(qn), internal_steps=len(fw), schedule=rec["schedule"])
        return qn, vn, float(penalty_t.detach()), grad, diag, None

    def _lumped_masses(self, mat: Material) -> torch.Tensor:
        """(N,) [kg] the model's lumped vertex masses under ``mat`` (differentiable)."""
        mdl = self.stage.model
        return inertia.lumped_masses(mdl.tets_t, mat.rho * mat.alpha * mdl.volumes, mdl.num_vertices)

    def _rigid_differences(self, qs: np.ndarray, vs: np.ndarray, masses: np.ndarray):
        """The tracked body's rigid motion under the field (lumped vertex masses ``masses`` (N,))
        against the reference's at the last sample."""
        from scipy.spatial.transform import Rotation

        ref = self.reference()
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
        direction = angle_between_deg(adv.lin_vel[-1], rm.lin_vel[-1])
        return rigid, float(np.degrees(np.linalg.norm(rotvec))), direction
