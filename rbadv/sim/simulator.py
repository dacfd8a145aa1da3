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

from rbadv.runtime.errors import SimulationError
from rbadv.recording.trajectory import Trajectory
from rbadv.sim.forward.collisions import CollisionQueries
from rbadv.sim.forward.initial_guess import InitialGuess
from rbadv.sim.integrator import BDFStep
from rbadv.sim.linear import make_solver
from rbadv.sim.material import Material
from rbadv.sim.model import Model
from rbadv.sim.forward.newton import NewtonSolve
from rbadv.sim.forward.potential import IncrementalPotential
from rbadv.sim.forward.stepping import StepPlan
from rbadv.sim.state import PHASES, State, StepResult, StepTape


class Simulator:
    """Steps a model with one material field, composed of its parts: ``potential`` (the
    incremental potential, ``rbadv.sim.forward.potential``), ``newton`` (the solve,
    ``forward.newton``), ``start`` (Newton's start and the motion checks, ``forward.initial_guess``),
    ``collisions`` (the pairs within dhat, ``forward.collisions``) and ``plan`` (the internal
    steps of an output step, ``forward.stepping``)."""

    def __init__(self, model: Model, material: Material):
        material.validate(model.num_tets)
        self.model = model
        self.material = material
        self.opts = model.options
        self.collisions = CollisionQueries(model.contact)
        self.potential = IncrementalPotential(model, material, self.collisions)
        self.solver = make_solver(self.opts.linear_solver)
        self.newton = NewtonSolve(self.potential, self.solver)
        self.start = InitialGuess(model, self.potential.lumped.numpy(), self.potential.k_dmi)
        self._snapshot = None
        self.plan = StepPlan(self)

    # the potential's quantities that the step plan, the adjoint and the diagnostics read
    @property
    def g(self):
        """gravity (3,) [m/s^2] as a torch tensor (None without gravity)"""
        return self.potential.g

    @property
    def lumped(self):
        """lumped vertex masses (N,) [kg], a torch tensor"""
        return self.potential.lumped

    @property
    def iterate_hook(self):
        """optional callable(q (N, 3), collision vertices or None) run on every accepted Newton iterate"""
        return self.newton.iterate_hook

    @iterate_hook.setter
    def iterate_hook(self, hook) -> None:
        self.newton.iterate_hook = hook

    def kinetic_energy(self, v: np.ndarray) -> float:
        """1/2 v^T M v [J] (consistent mass)."""
        return self.potential.kinetic_energy(v)

    def mechanical_energy(self, q: np.ndarray, v: np.ndarray) -> float:
        """kinetic + strain + gravitational potential (relative to z = 0) [J]."""
        return self.potential.mechanical_energy(q, v)

    def min_det_F(self, q: np.ndarray) -> float:
        """The smallest det F over the tets (negative: an inverted tet)."""
        return self.potential.min_det_F(q)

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
        mdl, o, pot = self.model, self.opts, self.potential
        t_start = time.perf_counter()
        timer = {k: 0.0 for k in PHASES}
        bdf = self.bdf_for(st, h)
        t1 = st.t + h
        q_tilde = bdf.predictor(st.q, st.v, st.q_prev, st.v_prev)
        c = mdl.contact
        obstacle = self.start.move_obstacles(st, t1) if c is not None else st.obstacle
        q = self.start.guess(st, q_tilde, t1, obstacle, approach)
        if o.inversion_barrier > 0 and pot.min_det_F(q) <= 0:
            q = self.start.uninverted(st, q)
        ctx = dict(q_tilde=q_tilde, q_n=st.q, q_prev=st.q_prev, bdf=bdf, pot=None, fric=None, obstacle=obstacle,
                   kappa_ip=0.0, kappa_max_ip=np.inf, damp=pot.damping_history(bdf, st.q, st.q_prev))
        kappa_phys = None
        if c is not None:
            tc0 = time.perf_counter()
            kappa_phys = pot.step_kappa(st, q, ctx)
            ctx["kappa_ip"] = bdf.weight * kappa_phys
            ctx["kappa_max_ip"] = bdf.weight * pot.kappa_max
            ctx["cdamp"] = pot.contact_damping_history(bdf, st.q, st.q_prev, st.obstacle)
            ctx["pot"] = pot.contact_pot(ctx)
            q_lag = st.q
            if o.friction > 0:
                ctx["fric"] = pot.lagged_friction(q_lag, obstacle, c.barrier(ctx["kappa_ip"]), h)
            timer["contact"] += time.perf_counter() - tc0
        rec = {} if record else None
        q, info = self.newton.solve(st, q, ctx, timer, rec)
        lag_tape = None
        if c is not None and o.friction > 0 and ctx["fric"] is None and info["min_distance_m"] < o.dhat:
            # contact began inside the step: lag the friction at the frictionless solution, solve again
            fric = pot.lagged_friction(q, obstacle, c.barrier(ctx["kappa_ip"]), h)
            if fric is not None:
                if record:
                    lag_tape = self._tape(st, q, bdf, ctx, rec, keep_factor, info)
                q_lag = q
                ctx = dict(ctx, fric=fric)
                ctx["pot"] = pot.contact_pot(ctx)
                rec = {} if record else None
                q, info2 = self.newton.solve(st, q, ctx, timer, rec)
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
        diag = dict(info, min_det_F=pot.min_det_F(q), energy_J=pot.mechanical_energy(q, v_new),
                    dissipated_J=pot.damping_work(q, st.q, ctx["damp"]) + self._contact_work(q, st.q, ctx, obstacle),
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

    def _contact_work(self, q, q_n, ctx, obstacle) -> float:
        if ctx.get("cdamp") is None:
            return 0.0
        V, col = self.collisions.at(q, obstacle)
        return self.potential.contact_damping_work(q, ctx, col, V)

    def _tape(self, st, q, bdf, ctx, rec, keep_factor, diag) -> StepTape:
        tape = StepTape(bdf=bdf, q_new=q, v_new=bdf.velocity(q, st.q, st.q_prev), q_n=st.q, v_n=st.v,
                        q_prev=st.q_prev if bdf.order == 2 else None, v_prev=st.v_prev if bdf.order == 2 else None,
                        pot=rec.get("pot"), fric=ctx["fric"], pot_lag=ctx["fric"][2] if ctx["fric"] else None,
                        q_lag=st.q, obstacle=ctx["obstacle"], t=st.t, newton=diag, kappa_ip=ctx["kappa_ip"],
                        contact_damping=None if ctx.get("cdamp") is None else (ctx["kappa_ip"], self.opts.contact_damping))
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
                schedule: list | None = None, reads: list[str] | None = None) -> Trajectory:
        """Simulate ``steps`` output steps; on failure raise SimulationError carrying the trajectory
        so far. schedule: per output step, the internal step sizes to replay (an earlier run's
        ``Trajectory.metadata["schedule"]``). reads: the bodies the caller reads; once all of them
        are provably in free flight to the end (``rbadv.sim.forward.settle``), the rest of the
        samples are the bodies' rigid motion and ``metadata["ended_s"]`` says when the FEM stopped
        (None: never ended early)."""
        st = state or self.initial_state()
        if schedule is not None and len(schedule) < steps:
            raise ValueError(f"schedule: {len(schedule)} output steps given, {steps} needed")
        early = None
        if reads:
            from rbadv.sim.forward.settle import EarlyEnd

            early = EarlyEnd(self, reads, st.t, st.t + steps * self.opts.h)
        ended = None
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
            if early is not None and k + 1 < steps and early.free_until_end(st.q, st.v, k + 1):
                ended = st.t
                st = self._rigid_rest(early, st, steps - k - 1, qs, vs, ts, diags)
                break
        self.final_state = st
        tr = self._trajectory(ts, qs, vs, diags)
        tr.metadata["schedule"] = [d["schedule"] for d in diags]
        if early is not None:
            tr.metadata["ended_s"] = ended
        return tr

    def _rigid_rest(self, early, st: State, rest: int, qs, vs, ts, diags) -> State:
        """The remaining ``rest`` samples after st as the bodies' rigid motion (appended)."""
        t0 = time.perf_counter()
        H = self.opts.h
        times = st.t + H * np.arange(1, rest + 1)
        Q, V = early.rigid_samples(st.q, st.v, st.t, times)
        min_det = self.min_det_F(st.q)
        wall = (time.perf_counter() - t0) / rest
        for k in range(rest):
            qs.append(Q[k])
            vs.append(V[k])
            ts.append(float(times[k]))
            diags.append(dict(newton_iterations=0, residual=0.0, min_distance_m=float("inf"), min_det_F=min_det,
                              energy_J=self.mechanical_energy(Q[k], V[k]), dissipated_J=0.0, wall_s=wall,
                              kappa=st.kappa or 0.0, substeps=0, rejected=0, retries=0, h_min=H,
                              factorizations=0, cg_iterations=0, time_split={p: 0.0 for p in PHASES},
                              schedule=[H], rigid_rest=True))
        prev = (Q[-2], V[-2]) if rest >= 2 else (st.q, st.v)
        return State(float(times[-1]), Q[-1].copy(), V[-1].copy(), prev[0].copy(), prev[1].copy(), H, None,
                     st.kappa, st.obstacle, st.step + rest)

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
