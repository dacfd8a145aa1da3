"""The forward simulator: one internal step = one projected-Newton solve of the incremental potential.

    E(q) = 1/2 (q - q~)^T M (q - q~) + w (Psi(q) - g^T M (q - q_n) + kappa B(q)) + D(q) / c_v

with w the BDF weight of the step (``integrator.BDFStep``), kappa the barrier stiffness in
physical units and B ipctk's barrier over active pairs, and D the lagged friction
potential on U = h v(q) (c_v = dU/dq). Pinned (Dirichlet) DOFs move to their prescribed
positions along a CCD-checked path first and are eliminated from the system.

``Simulator.step`` advances one output step h through ``stepping.StepPlan`` (adaptive
internal steps while a contact is resolved); ``solve_step`` is one internal step. Its parts,
one job each: the potential, its gradient and Hessian (``potential``), Newton with its line
search (``newton``), Newton's start and the step's motion checks (``initial_guess``).
"""
from __future__ import annotations

import time

import numpy as np
import torch

from rbadv.runtime.errors import SimulationError
from rbadv.recording.trajectory import Trajectory
from rbadv.sim.energies import inertia
from rbadv.sim.forward.initial_guess import InitialGuess
from rbadv.sim.integrator import BDFStep
from rbadv.sim.linear import make_solver
from rbadv.sim.material import Material, stable_neo_hookean_params
from rbadv.sim.model import Model
from rbadv.sim.forward.newton import NewtonSolve
from rbadv.sim.forward.potential import IncrementalPotential
from rbadv.sim.state import PHASES, State, StepResult, StepTape


class Simulator(IncrementalPotential, NewtonSolve, InitialGuess):
    """Steps a model with one material field."""

    def __init__(self, model: Model, material: Material):
        material.validate(model.num_tets)
        self.model = model
        self.material = material
        self.opts = model.options
        self.g = None if self.opts.gravity is None else torch.tensor(self.opts.gravity, dtype=torch.float64)
        with torch.no_grad():
            self._set_material(material)
        self.solver = make_solver(self.opts.linear_solver)
        self.iterate_hook = None
        """optional callable(q (N, 3), collision vertices or None) run on every accepted Newton iterate"""
        self._project = True
        self._snapshot = None
        self._col_memo: list = []
        self._kappa_max = float("inf")
        from rbadv.sim.forward.stepping import StepPlan

        self.plan = StepPlan(self)

    def _set_material(self, m: Material):
        mdl = self.model
        mu, lam = stable_neo_hookean_params(m.E, m.nu)
        self.mu, self.lam = mu.detach(), lam.detach()
        self.a3 = (m.alpha**3).detach()
        self.w = (m.rho * m.alpha * mdl.volumes).detach()  # per-tet mass [kg]
        self.lumped = inertia.lumped_masses(mdl.tets_t, self.w, mdl.num_vertices)
        self._mass_cache = None
        self.avg_mass = float(self.lumped.mean())
        self._strain_scale = float((mdl.volumes * self.a3 * (2.5 * self.mu + self.lam)).sum())
        # the forward's numpy side: compiled strain kernels and a sparse consistent mass matrix
        self._k_mu = self.mu.numpy().astype(np.float64)
        self._k_lam = self.lam.numpy().astype(np.float64)
        self._k_scale = (mdl.volumes * self.a3).numpy().astype(np.float64)
        self._k_dmi = np.ascontiguousarray(mdl.dm_inv.numpy())
        # the inversion barrier's per-tet modulus before the alpha^3 of the scale (None: mu)
        kb = self.opts.inversion_barrier_stiffness
        self._k_bmod = None if kb == 0 else (kb / self.a3).numpy().astype(np.float64)
        # Kelvin-Voigt damping: c_t = V alpha^3 eta per tet (None: undamped, nothing of it runs)
        self._k_visc = None
        if m.damped:
            self._k_visc = (mdl.volumes * self.a3 * m.viscosity.detach()).numpy().astype(np.float64)
        self.M = inertia.mass_matrix(mdl.tets, self.w.numpy(), mdl.num_vertices)
        self._lumped_np = self.lumped.numpy()
        self._gravity_force = None if self.g is None else self._lumped_np[:, None] * self.g.numpy()[None, :]

    def _mass_data(self) -> np.ndarray:
        """M scattered into the Hessian pattern (cached per pattern version)."""
        pat = self.model.pattern
        if self._mass_cache is None or self._mass_cache[0] != pat.version:
            self._mass_cache = (pat.version, pat.scatter_blocks(inertia.mass_blocks(self.w.numpy())))
        return self._mass_cache[1]

    # ---------------------------------------------------------------- initial state
    def initial_state(self) -> State:
        mdl = self.model
        st = State(0.0, mdl.rest.copy(), mdl.initial_velocity.copy())
        if mdl.mesh_obstacles:
            st.obstacle = np.concatenate([np.asarray(o.vertices, float) for o in mdl.mesh_obstacles])
        return st

    # ---------------------------------------------------------------- one output step
    def step(self, st: State, *, schedule: list | None = None) -> tuple[State, dict]:
        """One output step of h from ``st``: (new state, diagnostics), through the step plan
        (``SimOptions.adaptive``: internal steps resolve contacts; the sample lands on the h
        grid). schedule: replay these internal step sizes instead (``diagnostics["schedule"]``)."""
        iv = self.plan.advance(st, schedule=schedule)
        iv.diagnostics["schedule"] = [r.diagnostics["h"] for r in iv.steps]
        return iv.state, iv.diagnostics

    # ---------------------------------------------------------------- contact queries
    def _touching(self, q, obstacle) -> set:
        """The pairs of things (bodies, planes, mesh obstacles) with a pair within dhat at q
        (``ContactSystem.touching_pairs``)."""
        V, col = self._collisions_at(q, obstacle)
        return self.model.contact.touching_pairs(col, V)

    def _collisions_at(self, q, obstacle):
        """(collision vertices, pairs within dhat) at q with the obstacles at ``obstacle``,
        remembered for the last few positions: a step's start is asked for by the step control,
        the barrier stiffness and the friction lag, and was the previous step's solution."""
        for qk, ok, V, col in self._col_memo:
            if np.array_equal(qk, q) and (ok is None if obstacle is None else ok is not None and
                                          np.array_equal(ok, obstacle)):
                return V, col
        c = self.model.contact
        V = c.collision_vertices(q, obstacle)
        col = c.collisions(c.candidates(V), V)
        self._remember_collisions(q, obstacle, V, col)
        return V, col

    def _remember_collisions(self, q, obstacle, V, col) -> None:
        self._col_memo = [(q.copy(), None if obstacle is None else obstacle.copy(), V, col)] + self._col_memo[:3]

    # ---------------------------------------------------------------- one internal step
    def bdf_for(self, st: State, h: float) -> BDFStep:
        """The integrator of a step of h from st: BDF-1 without history, else variable-step BDF-2."""
        if st.q_prev is None or self.opts.bdf_order == 1:
            return BDFStep(1, h)
        return BDFStep(2, h, h / st.h_prev)

    def solve_step(self, st: State, h: float, *, record: bool = False, keep_factor: bool = True,
                   approach: set | None = None) -> StepResult:
        """One internal step of ``h`` from ``st`` (Newton solve); raises SimulationError on
        failure (``StepTooLarge`` when the step should be shorter).

        record: fill the step's tape for the adjoint (keep_factor: with a copy of its factor).
        approach: the pairs touching at st (``_touching``) when the caller wants the approach
        limit: a body that touches nothing and whose rigid predictor reaches contact well
        inside the step raises ``StepTooLarge`` with the safe fraction.
        Friction is lagged at q_n; when contact begins inside the step (no pair at q_n, pairs at
        the solution) it is lagged at the frictionless solution and the step solved again."""
        mdl, o = self.model, self.opts
        t_start = time.perf_counter()
        timer = {k: 0.0 for k in PHASES}
        bdf = self.bdf_for(st, h)
        t1 = st.t + h
        q_tilde = bdf.predictor(st.q, st.v, st.q_prev, st.v_prev)
        c = mdl.contact
        obstacle = self._move_obstacles(st, t1) if c is not None else st.obstacle
        q = self._initial_guess(st, q_tilde, t1, obstacle, approach)
        if o.inversion_barrier > 0 and self.min_det_F(q) <= 0:
            q = self._uninverted_guess(st, q)
        ctx = dict(q_tilde=q_tilde, q_n=st.q, q_prev=st.q_prev, bdf=bdf, pot=None, fric=None, obstacle=obstacle,
                   kappa_ip=0.0, kappa_max_ip=np.inf, damp=self._damping_history(bdf, st.q, st.q_prev))
        kappa_phys = None
        if c is not None:
            tc0 = time.perf_counter()
            kappa_phys = self._step_kappa(st, q, ctx)
            ctx["kappa_ip"] = bdf.weight * kappa_phys
            ctx["kappa_max_ip"] = bdf.weight * self._kappa_max
            ctx["pot"] = c.barrier(ctx["kappa_ip"])
            q_lag = st.q
            if o.friction > 0:
                ctx["fric"] = self._lagged_friction(q_lag, obstacle, ctx["pot"], h)
            timer["contact"] += time.perf_counter() - tc0
        rec = {} if record else None
        q, info = self._newton(st, q, ctx, timer, rec)
        lag_tape = None
        if c is not None and o.friction > 0 and ctx["fric"] is None and info["min_distance_m"] < o.dhat:
            # contact began inside the step: lag the friction at the frictionless solution, solve again
            fric = self._lagged_friction(q, obstacle, ctx["pot"], h)
            if fric is not None:
                if record:
                    lag_tape = self._tape(st, q, bdf, ctx, rec, keep_factor, info)
                q_lag = q
                ctx = dict(ctx, fric=fric, pot=c.barrier(ctx["kappa_ip"]))
                rec = {} if record else None
                q, info2 = self._newton(st, q, ctx, timer, rec)
                for k in ("newton_iterations", "factorizations", "cg_iterations"):
                    info2[k] += info[k]
                info2["alphas"] = info["alphas"] + info2["alphas"]
                info = info2
                info["friction_lag"] = "solution"
        v_new = bdf.velocity(q, st.q, st.q_prev)
        if not (np.isfinite(q).all() and np.isfinite(v_new).all()):
            raise SimulationError(f"step {st.step} (t = {t1:.4g} s): NaN or Inf in the state", diagnostics=dict(info, cause="nan"))
        kappa_out = None
        if c is not None:  # the physical value, exactly, unless the Newton loop doubled it
            kappa_out = kappa_phys if ctx["kappa_ip"] == bdf.weight * kappa_phys else ctx["kappa_ip"] / bdf.weight
        diag = dict(info, min_det_F=self.min_det_F(q), energy_J=self.mechanical_energy(q, v_new),
                    dissipated_J=self.damping_work(q, st.q, ctx["damp"]),
                    kappa=kappa_out if kappa_out is not None else 0.0, bdf_order=bdf.order, h=h, weight=bdf.weight)
        total = time.perf_counter() - t_start
        timer["other"] = max(0.0, total - sum(timer[k] for k in PHASES if k != "other"))
        diag["wall_s"] = total
        diag["time_split"] = timer
        new = State(t1, q, v_new, st.q.copy(), st.v.copy(), h, None, kappa_out, obstacle, st.step,
                    list(st.wrenches))
        tape = None
        if record:
            tape = self._tape(st, q, bdf, ctx, rec, keep_factor, diag)
            tape.v_new = v_new
            tape.q_lag = q_lag if c is not None else None
            tape.lag_tape = lag_tape
        return StepResult(new, diag, tape)

    def _uninverted_guess(self, st: State, q: np.ndarray) -> np.ndarray:
        """With the inversion barrier, a Newton start that inverts a tet (the rigid fit keeps
        det F; a CCD-shortened blend or a handle's prescribed motion need not): without
        handles, the guess moved back along st.q -> q to 0.8 of the first det F = 0 (a point
        of the CCD-checked segment); with handles, ``StepTooLarge`` (the handles must arrive)."""
        from rbadv.sim.energies import nh_kernels
        from rbadv.sim.forward.initial_guess import StepTooLarge

        a = nh_kernels.inversion_free_step(st.q, q - st.q, self.model.tets, self._k_dmi, 1.0)
        if self.model.handles:
            raise StepTooLarge(f"step {st.step}: the handles' prescribed motion would invert a tet within the step",
                               0.5 * a, cause="inversion")
        return st.q + 0.8 * a * (q - st.q)

    def _tape(self, st, q, bdf, ctx, rec, keep_factor, diag) -> StepTape:
        tape = StepTape(bdf=bdf, q_new=q, v_new=bdf.velocity(q, st.q, st.q_prev), q_n=st.q, v_n=st.v,
                        q_prev=st.q_prev if bdf.order == 2 else None, v_prev=st.v_prev if bdf.order == 2 else None,
                        pot=rec.get("pot"), fric=ctx["fric"], pot_lag=ctx["fric"][2] if ctx["fric"] else None,
                        q_lag=st.q, obstacle=ctx["obstacle"], t=st.t, newton=diag)
        if ctx["fric"] is not None:
            tape.fric = ctx["fric"][:2]
        if keep_factor:
            tape.col, tape.V = rec.get("col"), rec.get("V")
            tape.precond = self._factor_snapshot()
        return tape

    def _factor_snapshot(self):
        """``solver.snapshot()`` of the current factor, one copy per factorisation (steps
        that factorised nothing share the snapshot of the factor they solved with)."""
        key = (id(self.solver), self.solver.count)
        if self._snapshot is None or self._snapshot[0] != key:
            self._snapshot = (key, self.solver.snapshot())
        return self._snapshot[1]


    # ---------------------------------------------------------------- rollout
    def rollout(self, steps: int, state: State | None = None, *, progress: bool = False, callback=None,
                schedule: list | None = None) -> Trajectory:
        """Simulate ``steps`` output steps; on failure raise SimulationError carrying the trajectory
        so far. schedule: per output step, the internal step sizes to replay (an earlier run's
        ``Trajectory.metadata["schedule"]``)."""
        st = state or self.initial_state()
        if schedule is not None and len(schedule) < steps:
            raise ValueError(f"schedule: {len(schedule)} output steps given, {steps} needed")
        qs, vs, ts, diags = [st.q.copy()], [st.v.copy()], [st.t], []
        it = range(steps)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="simulate", unit="step", leave=False)
        for k in it:
            try:
                st, d = self.step(st, schedule=None if schedule is None else schedule[k])
            except SimulationError as e:
                e.trajectory = self._trajectory(ts, qs, vs, diags)
                raise
            qs.append(st.q.copy())
            vs.append(st.v.copy())
            ts.append(st.t)
            diags.append(d)
            if callback is not None:
                callback(st, d)
        self.final_state = st
        tr = self._trajectory(ts, qs, vs, diags)
        tr.metadata["schedule"] = [d["schedule"] for d in diags]
        return tr

    def _trajectory(self, ts, qs, vs, diags) -> Trajectory:
        mdl = self.model
        keys = ("newton_iterations", "residual", "min_distance_m", "min_det_F", "energy_J", "dissipated_J", "wall_s",
                "kappa",
                "substeps", "rejected", "retries", "h_min", "factorizations", "cg_iterations")
        dg = {k: np.array([d.get(k, np.nan) for d in diags], float) for k in keys} if diags else {k: np.zeros(0) for k in keys}
        if diags:
            for ph in PHASES:
                dg["time_" + ph] = np.array([d["time_split"][ph] for d in diags])
        obstacles = [dict(name=p.name, kind="plane", normal=np.asarray(p.normal, float), point=np.asarray(p.point, float))
                     for p in mdl.planes]
        obstacles += [dict(name=m.name, kind="mesh", vertices=np.asarray(m.vertices, float), faces=np.asarray(m.faces))
                      for m in mdl.mesh_obstacles]
        return Trajectory(times=np.array(ts), positions=np.array(qs), velocities=np.array(vs), tets=mdl.tets.copy(),
                          surface_faces=mdl.faces.copy(), body_names=list(mdl.body_names),
                          body_vertex_ranges=list(mdl.body_vertex_ranges), vertex_masses=self.lumped.numpy().copy(),
                          diagnostics=dg, obstacles=obstacles, metadata={})
