"""The forward simulator: one BDF step = one projected-Newton solve of the incremental potential.

    E(q) = 1/2 (q - q~)^T M (q - q~) + w (Psi(q) - g^T M (q - q_n)) + kappa B(q) + D(q) / c_v

with w the BDF weight (``integrator.BDFStep``), B ipctk's barrier over active pairs, and D
the lagged friction potential on U = h v(q) (c_v = dU/dq). Newton: per-element PSD
projection, sparse Cholesky (symbolic analysis reused while the pattern is unchanged),
CCD-bounded backtracking line search (Armijo). Converged when max |dq| / h < newton_tol
[m/s] on the free DOFs. Pinned (Dirichlet) DOFs are set to their prescribed positions
first and eliminated from the system.
"""
from __future__ import annotations

import dataclasses

import time
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import SimulationError
from ..materials import stable_neo_hookean_params, validate_material_arrays
from ..trajectory import Trajectory
from .energies import gravity as grav
from .energies import inertia, neo_hookean
from .integrator import BDFStep
from .linear import make_solver
from .model import Model
from .state import State

PHASES = ("assembly", "factorization", "solve", "contact", "ccd", "line_search", "other")


@dataclass
class Material:
    """Per-tet material tensors (float64, shape (T,)); may require grad (the adjoint)."""

    E: torch.Tensor
    """Young's modulus [Pa]"""
    nu: torch.Tensor
    """Poisson ratio"""
    rho: torch.Tensor
    """density [kg/m^3]"""
    alpha: torch.Tensor
    """occupancy in (0, 1]: stiffness x alpha^3, density x alpha"""

    @staticmethod
    def uniform(num_tets: int, E: float, nu: float, rho: float, alpha: float = 1.0) -> "Material":
        f = lambda x: torch.full((num_tets,), float(x), dtype=torch.float64)  # noqa: E731
        return Material(f(E), f(nu), f(rho), f(alpha))

    def validate(self, num_tets: int) -> None:
        validate_material_arrays(self.E, self.nu, self.rho, self.alpha, num_tets)


def backtracking_line_search(trial, e0: float, slope: float, e_round: float, alpha: float = 1.0,
                             slope_at=None, max_halvings: int = 40):
    """Armijo backtracking (c = 1e-4, halving) along a descent direction.

    ``trial(alpha)`` -> (energy, payload); ``slope`` the directional derivative at alpha = 0
    (< 0); ``e_round`` the energy's round-off level [J]. A trial with a strict Armijo decrease
    is taken. One that passes only within ``e_round`` (the energies cannot tell) is taken if
    ``slope_at(alpha, payload)``, the directional derivative there, shows that it did not
    overshoot the line minimum: slope_at <= 0.8 |slope| (the approximate Wolfe condition of
    Hager & Zhang 2005 with delta = 0.1); without ``slope_at`` at once. Returns (alpha,
    payload), or None when no trial passes.

    Taking a within-round-off trial at once let Newton cycle between two iterates of equal
    energy on both sides of the line minimum (cubes stiff demo, steps 13 and 131: the full
    step overshot it 4x, alpha = 1/2 had slope +|slope| every iteration and the residual stayed
    at 0.04-0.07 m/s for 300 iterations), where alpha = 1/4 lands on it.
    """
    for _ in range(max_halvings):
        et, payload = trial(alpha)
        if np.isfinite(et):
            if et <= e0 + 1e-4 * alpha * slope:
                return alpha, payload
            if et <= e0 + 1e-4 * alpha * slope + e_round and (
                    slope_at is None or slope_at(alpha, payload) <= 0.8 * abs(slope)):
                return alpha, payload
        alpha *= 0.5
    return None


class Simulator:
    """Steps a model with one material field."""

    def __init__(self, model: Model, material: Material):
        material.validate(model.num_tets)
        self.model = model
        self.material = material
        self.opts = model.options
        with torch.no_grad():
            self._set_material(material)
        self.solver = make_solver(self.opts.linear_solver)
        self.g = None if self.opts.gravity is None else torch.tensor(self.opts.gravity, dtype=torch.float64)
        self.iterate_hook = None
        self._project = True
        self._kappa_max = float("inf")
        """optional callable(q (N, 3), collision vertices or None) run on every accepted Newton iterate"""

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

    # ---------------------------------------------------------------- energies
    def _elastic_energy(self, q: np.ndarray) -> float:
        m = self.model
        return float(neo_hookean.energy(torch.from_numpy(q), m.tets_t, m.dm_inv, m.volumes, self.mu, self.lam, self.a3))

    def kinetic_energy(self, v: np.ndarray) -> float:
        Mv = inertia.mass_times(torch.from_numpy(v), self.model.tets_t, self.w).numpy()
        return 0.5 * float((v * Mv).sum())

    def mechanical_energy(self, q: np.ndarray, v: np.ndarray) -> float:
        """kinetic + strain + gravitational potential (relative to z = 0) [J]."""
        e = self.kinetic_energy(v) + self._elastic_energy(q)
        if self.g is not None:
            e += float(grav.gravity_energy(torch.from_numpy(q), self.lumped, self.g))
        return e

    # ---------------------------------------------------------------- one step
    def step(self, st: State) -> tuple[State, dict]:
        """One step of h from ``st``: (new state, diagnostics). With
        ``SimOptions.impact_substeps`` > 1 a step in which contact begins between two things
        (two bodies, a body and a plane or a mesh obstacle) that had no pair within dhat at
        its start is redone in sub-steps, also when other things are in contact."""
        if self.opts.impact_substeps > 1 and self.model.contact is not None:
            return self._step_resolving_impact(st)
        return self._step(st)

    def _no_active_pair(self, q, obstacle) -> bool:
        c = self.model.contact
        V = c.collision_vertices(q, obstacle)
        return c.collisions(c.candidates(V), V).empty()

    def _touching(self, q, obstacle) -> set:
        """The pairs of things (bodies, planes, mesh obstacles) with a pair within dhat at q
        (``ContactSystem.touching_pairs``)."""
        c = self.model.contact
        V = c.collision_vertices(q, obstacle)
        return c.touching_pairs(c.collisions(c.candidates(V), V), V)

    def _contact_began(self, touching_before: set, new: State, min_distance: float) -> bool:
        """Whether a step that started with ``touching_before`` and ended in ``new`` (its
        min distance ``min_distance``) brought two things into contact that were not."""
        if not min_distance < self.opts.dhat:
            return False
        return bool(self._touching(new.q, new.obstacle) - touching_before)

    def _failed_step_is_impact(self, touching_before: set, exc: SimulationError) -> bool:
        """Whether a plain step that raised ``exc`` is taken for an impact (and sub-stepped):
        it started contact-free (``touching_before`` empty) and its last iterate had a pair
        within dhat (seen: a heterogeneous bunny's 10 ms impact step, 300 Newton iterations).
        Any other failure is the caller's to raise."""
        return not touching_before and exc.diagnostics.get("min_distance_m", np.inf) < self.opts.dhat

    def _continues_impact(self, st: State) -> bool:
        """True when ``st`` ends a sub-stepped impact step with a pair still within dhat and the
        impact window (``SimOptions.impact_window``) has steps left: the next step is sub-stepped
        without a trial step."""
        return 0 < st.impact_steps < self.opts.impact_window and not self._no_active_pair(st.q, st.obstacle)

    def _substep_start(self, st: State, h_sub: float, touching: set | None = None) -> State:
        """The first sub-step's state: BDF restarted; kappa re-initialised when nothing touches
        at st, else carried at its physical value kappa / weight (a continued impact, or a new
        contact among things already touching: re-balancing kappa with pairs inside dhat would
        inject their barrier energy). The weights: the plain step's, and the sub-steps' after
        their BDF-1 start (the one _state_after_substeps converts back from). ``touching``: the
        caller's ``_touching`` at st when it has it (None: computed here if needed)."""
        kappa = None
        if st.kappa is not None and (st.impact_steps > 0 or
                                     (self._touching(st.q, st.obstacle) if touching is None else touching)):
            order = 1 if (st.q_prev is None or self.opts.bdf_order == 1) else 2
            kappa = st.kappa * BDFStep(self.opts.bdf_order, h_sub).weight / BDFStep(order, self.opts.h).weight
        return State(st.t, st.q.copy(), st.v.copy(), None, None, kappa, st.obstacle, st.step, st.impact_steps)

    def _step_resolving_impact(self, st: State) -> tuple[State, dict]:
        o = self.opts
        if self._continues_impact(st):
            return self._substep(st, dict(newton_iterations=0, wall_s=0.0, time_split={k: 0.0 for k in PHASES}), None)
        before = self._touching(st.q, st.obstacle)
        try:
            new, diag = self._step(st)
        except SimulationError as exc:
            if not self._failed_step_is_impact(before, exc):
                raise
            failed, dx = str(exc), exc.diagnostics
            diag = dict(newton_iterations=int(dx.get("newton_iterations", dx.get("iteration", 0))),
                        wall_s=float(dx.get("wall_s", 0.0)),
                        time_split=dx.get("time_split") or {k: 0.0 for k in PHASES})
        else:
            failed = None
            if not self._contact_began(before, new, diag["min_distance_m"]):
                diag["substeps"] = 1
                return new, diag
        return self._substep(dataclasses.replace(st, impact_steps=0), diag, failed, before)

    def _substep(self, st: State, diag: dict, failed: str | None, touching: set | None = None) -> tuple[State, dict]:
        """Step h as impact_substeps sub-steps from st (``diag``: the discarded trial step's;
        ``touching``: ``_touching`` at st if known)."""
        o = self.opts
        n = int(o.impact_substeps)
        sub_opts = dataclasses.replace(o, h=o.h / n, impact_substeps=1, contact_window=False)
        sub = self._substep_start(st, sub_opts.h, touching)
        diags = []
        self.opts = sub_opts
        try:
            for _ in range(n):
                sub, d = self._step(sub)
                diags.append(d)
        finally:
            self.opts = o
        last = diags[-1]
        out = self._state_after_substeps(st, sub, int(last["bdf_order"]), o.h, sub_opts.h)
        split = {k: diag["time_split"][k] + sum(d["time_split"][k] for d in diags) for k in diag["time_split"]}
        merged = dict(
            newton_iterations=diag["newton_iterations"] + sum(d["newton_iterations"] for d in diags),
            residual=max(d["residual"] for d in diags),
            min_distance_m=min(d["min_distance_m"] for d in diags),
            min_det_F=min(d["min_det_F"] for d in diags),
            energy_J=last["energy_J"], kappa=last["kappa"], bdf_order=last["bdf_order"],
            converged=all(d["converged"] for d in diags), alphas=[a for d in diags for a in d.get("alphas", [])],
            wall_s=diag["wall_s"] + sum(d["wall_s"] for d in diags), time_split=split, substeps=n)
        if failed is not None:
            merged["plain_step_failed"] = failed
        return out, merged

    @staticmethod
    def _state_after_substeps(st0: State, last: State, last_order: int, h: float, h_sub: float) -> State:
        """The state at st0.t + h after an impact step's sub-steps (``last``): the next step
        restarts BDF (BDF-1, no history: a BDF-2 history across the impact is what makes the
        one-step bounce wrong), and kappa keeps the barrier's physical stiffness kappa / weight
        for that step's weight h^2."""
        kappa = None if last.kappa is None else last.kappa * h**2 / BDFStep(last_order, h_sub).weight
        return State(st0.t + h, last.q, last.v, None, None, kappa, last.obstacle, st0.step + 1, st0.impact_steps + 1)

    def _step(self, st: State) -> tuple[State, dict]:
        mdl, o = self.model, self.opts
        if o.contact_window and not mdl.handles:
            rigid = self._rigid_step(st)
            if rigid is not None:
                return rigid
        order = 1 if (st.q_prev is None or o.bdf_order == 1) else 2
        bdf = BDFStep(order, o.h)
        wgt = bdf.weight
        t1 = st.t + o.h
        timer = {k: 0.0 for k in PHASES}
        t_start = time.perf_counter()
        q_tilde = bdf.predictor(st.q, st.v, st.q_prev, st.v_prev)
        c = mdl.contact
        obstacle = st.obstacle
        kappa = st.kappa
        if c is not None:
            obstacle = self._move_obstacles(st, t1)
        self._obstacle_now = obstacle
        q = self._initial_guess(st.q, q_tilde, t1)
        fric = None
        if c is not None:
            tc0 = time.perf_counter()
            V = c.collision_vertices(q, obstacle)
            cands = c.candidates(V)
            col = c.collisions(cands, V)
            if o.kappa == "adaptive":
                g_e = self._smooth_gradient(q, q_tilde, st.q, wgt)
                # never re-balance while pairs are active: a jump in kappa with a pair inside
                # dhat injects its barrier energy (seen: a bunny rebounding faster than it hit)
                if col.empty() or kappa is None:
                    k0, kmax = c.initial_kappa(c.barrier(1.0), col, V, g_e, self.avg_mass, mdl.bbox_diagonal)
                    kappa = k0 if kappa is None or col.empty() else kappa
                    self._kappa_max = max(kmax, kappa)
            else:
                kappa = float(o.kappa)
                self._kappa_max = kappa
            pot = c.barrier(kappa)
            if o.friction > 0 and not col.empty():
                V_lag = c.collision_vertices(st.q, obstacle)
                col_lag = c.collisions(c.candidates(V_lag), V_lag)
                tcol = c.friction_collisions(col_lag, V_lag, pot, o.friction)
                if not tcol.empty():
                    fric = (c.ipctk.FrictionPotential(o.eps_v * o.h), tcol)
            timer["contact"] += time.perf_counter() - tc0
        else:
            pot = None
        ctx = dict(q_tilde=q_tilde, q_n=st.q, q_prev=st.q_prev, bdf=bdf, pot=pot, fric=fric, obstacle=obstacle)
        free = mdl.free_index >= 0
        it, res, min_d, prev_min_d = 0, np.inf, np.inf, np.inf
        alphas = []
        converged = False
        for it in range(1, o.max_newton_iterations + 1):
            tc0 = time.perf_counter()
            if c is not None:
                V = c.collision_vertices(q, obstacle)
                cands = c.candidates(V)
                col = c.collisions(cands, V)
                min_d = c.min_distance(col, V)
            else:
                V = col = None
            timer["contact"] += time.perf_counter() - tc0
            grad, Hdata = self._grad_hess(q, ctx, col, V, timer)
            tc0 = time.perf_counter()
            A = mdl.pattern.matrix(Hdata)
            try:
                self.solver.factorize(A, mdl.pattern.version)
            except Exception as exc:  # not SPD: should not happen with the PSD policy
                raise SimulationError(f"step {st.step}: factorisation failed: {exc}",
                                      diagnostics=dict(iteration=it)) from exc
            timer["factorization"] += time.perf_counter() - tc0
            tc0 = time.perf_counter()
            gf = grad.reshape(-1)[free]
            dq_free = -self.solver.solve(gf)
            timer["solve"] += time.perf_counter() - tc0
            if not np.isfinite(dq_free).all():
                raise SimulationError(f"step {st.step}: Newton direction is not finite (NaN/Inf)",
                                      diagnostics=dict(iteration=it))
            res = float(np.abs(dq_free).max()) / o.h
            if res < o.newton_tol:
                converged = True
                break
            dq = np.zeros(3 * mdl.num_vertices)
            dq[free] = dq_free
            dq = dq.reshape(-1, 3)
            # CCD bound
            alpha = 1.0
            if c is not None:
                tc0 = time.perf_counter()
                V1 = c.collision_vertices(q + dq, obstacle)
                sweep = c.candidates(V, V1)
                alpha = min(1.0, c.max_step(sweep, V, V1))
                timer["ccd"] += time.perf_counter() - tc0
                if alpha <= 0:
                    raise SimulationError(f"step {st.step}: CCD allows no motion (stuck at contact)",
                                          diagnostics=dict(iteration=it, min_distance_m=min_d))
            else:
                sweep = None
            tc0 = time.perf_counter()
            e0 = self._energy(q, ctx, col, V)
            slope = float((grad * dq).sum())
            # energy differences below this are round-off (the strain energy is a sum of O(mu V) terms)
            e_round = 1e-13 * (abs(e0) + wgt * self._strain_scale)
            def trial(a):
                qa = q + a * dq
                if c is not None:
                    Va = c.collision_vertices(qa, obstacle)
                    cola = c.collisions(sweep, Va)
                else:
                    Va = cola = None
                return self._energy(qa, ctx, cola, Va), (qa, Va, cola)

            def slope_at(a, payload):
                qa, Va, cola = payload
                return float((self._gradient(qa, ctx, cola, Va) * dq).sum())

            found = backtracking_line_search(trial, e0, slope, e_round, alpha, slope_at)
            accepted = found is not None
            if accepted:
                alpha, (qt, Vt, colt) = found
            timer["line_search"] += time.perf_counter() - tc0
            if not accepted:
                raise SimulationError(f"step {st.step}: line search failed (no decrease along the Newton direction;"
                                      f" residual {res:.3g} m/s)", diagnostics=dict(iteration=it, residual=res,
                                                                                    min_distance_m=min_d))
            q = qt
            alphas.append(alpha)
            if self.iterate_hook is not None:
                self.iterate_hook(q, Vt)
            if c is not None and o.kappa == "adaptive":
                d_new = c.min_distance(colt, Vt)
                if np.isfinite(d_new) and np.isfinite(prev_min_d):
                    # ipctk takes squared distances (it compares them with (1e-9 bbox)^2); the
                    # distances themselves made the doubling test d < 5e-19 m, i.e. never
                    kappa_new = c.ipctk.update_barrier_stiffness(prev_min_d**2, d_new**2, self._kappa_max, kappa,
                                                                 mdl.bbox_diagonal)
                    if kappa_new != kappa:
                        kappa = kappa_new
                        ctx["pot"] = c.barrier(kappa)
                prev_min_d = d_new
        v_new = bdf.velocity(q, st.q, st.q_prev)
        with torch.no_grad():
            F = neo_hookean.deformation_gradient(torch.from_numpy(q), mdl.tets_t, mdl.dm_inv)
            min_det = float(neo_hookean.det3(F).min())
        diag = dict(newton_iterations=it, residual=res, min_distance_m=min_d, min_det_F=min_det,
                    energy_J=self.mechanical_energy(q, v_new), kappa=kappa if kappa is not None else 0.0,
                    bdf_order=order, converged=converged, alphas=alphas)
        if c is not None:
            Vf = c.collision_vertices(q, obstacle)
            diag["min_distance_m"] = c.min_distance(c.collisions(c.candidates(Vf), Vf), Vf)
        total = time.perf_counter() - t_start
        timer["other"] = max(0.0, total - sum(timer[k] for k in PHASES if k != "other"))
        diag["wall_s"] = total
        diag["time_split"] = timer
        if not converged:
            raise SimulationError(f"step {st.step} (t = {t1:.4g} s): Newton did not converge in"
                                  f" {o.max_newton_iterations} iterations (residual {res:.3g} m/s, tol {o.newton_tol:g})",
                                  diagnostics=diag)
        if not (np.isfinite(q).all() and np.isfinite(v_new).all()):
            raise SimulationError(f"step {st.step}: NaN or Inf in the state", diagnostics=diag)
        new = State(t1, q, v_new, st.q.copy(), st.v.copy(), kappa, obstacle, st.step + 1)
        return new, diag

    def _rigid_step(self, st: State):
        """Contact window: advance every body by the rigid motion it carries (centre of
        mass under gravity, torque-free rotation with its current inertia), keeping its
        deformation, if the swept path keeps ``contact_window_safety`` from everything
        (ipctk broad phase over the sweep, inflated by that distance). None otherwise."""
        mdl, o = self.model, self.opts
        t0 = time.perf_counter()
        h = o.h
        m = self.lumped.numpy()
        g = np.zeros(3) if self.g is None else self.g.numpy()
        q1 = st.q.copy()
        v1 = st.v.copy()
        bdf = BDFStep(1 if (st.q_prev is None or o.bdf_order == 1) else 2, h)
        from scipy.spatial.transform import Rotation

        for s, e in mdl.body_vertex_ranges:
            w = m[s:e]
            x = st.q[s:e]
            c = w @ x / w.sum()
            # the centre of mass follows the integrator's own free-flight recursion (as the
            # FEM's would: internal forces cancel); BDF-2's velocity settles to (3 v_n - v_{n-1}) / 2
            if bdf.order == 2:
                cp = w @ st.q_prev[s:e] / w.sum()
                vp = w @ st.v_prev[s:e] / w.sum()
                # handing over from the FEM, its BDF-2 velocity lags; after a rigid step v is the
                # rigid motion itself (extrapolating it again grew |L| 0.7 % a step: the bunny)
                v_eff = st.v[s:e] if st.rigid_window else 1.5 * st.v[s:e] - 0.5 * st.v_prev[s:e]
            else:
                cp = vp = None
                v_eff = st.v[s:e]
            vc = w @ st.v[s:e] / w.sum()
            c1 = bdf.predictor(c, vc, cp, vp) + bdf.weight * g
            vc1 = bdf.velocity(c1, c, cp)
            r = x - c
            ve = w @ v_eff / w.sum()
            L = (w[:, None] * np.cross(r, v_eff - ve)).sum(0)
            I = (w * (r * r).sum(1)).sum() * np.eye(3) - (w[:, None] * r).T @ r
            omega = np.linalg.solve(I, L)
            # torque-free rotation (L fixed) with the midpoint angular velocity
            R_half = Rotation.from_rotvec(omega * h / 2).as_matrix()
            R = Rotation.from_rotvec(np.linalg.solve(R_half @ I @ R_half.T, L) * h).as_matrix()
            r1 = r @ R.T
            q1[s:e] = c1 + r1
            v1[s:e] = vc1 + np.cross(np.linalg.solve(R @ I @ R.T, L), r1)
        c = mdl.contact
        if c is not None:
            safety = o.contact_window_safety
            for p in mdl.planes:  # ipctk's swept candidates do not report plane pairs: check them here
                n = np.asarray(p.normal, float) / np.linalg.norm(p.normal)
                pt = np.asarray(p.point, float)
                if min(((st.q - pt) @ n).min(), ((q1 - pt) @ n).min()) <= safety:
                    return None
            V0 = c.collision_vertices(st.q, st.obstacle)
            V1 = c.collision_vertices(q1, st.obstacle)
            cands = self.model.contact.ipctk.Candidates()
            cands.build(c.mesh, V0, V1, o.contact_window_safety, broad_phase=c.broad_phase or c.ipctk.LBVH())
            # plane candidates of static mesh-obstacle vertices (the bin's underside, 5 mm above
            # the ground) never move: only the others block the window
            static_pv = sum(1 for x in cands.pv_candidates if x.vertex_id >= c.n_dyn)
            if len(cands) > static_pv:
                return None
        wall = time.perf_counter() - t0
        timer = {k: 0.0 for k in PHASES}
        timer["other"] = wall
        diag = dict(newton_iterations=0, residual=0.0, min_distance_m=float("inf"), min_det_F=float("nan"),
                    energy_J=self.mechanical_energy(q1, v1), kappa=st.kappa or 0.0, bdf_order=0, converged=True,
                    alphas=[], wall_s=wall, time_split=timer, rigid_window=True)
        with torch.no_grad():
            F = neo_hookean.deformation_gradient(torch.from_numpy(q1), mdl.tets_t, mdl.dm_inv)
            diag["min_det_F"] = float(neo_hookean.det3(F).min())
        return State(st.t + h, q1, v1, st.q.copy(), st.v.copy(), st.kappa, st.obstacle, st.step + 1,
                     rigid_window=True), diag

    def _initial_guess(self, q_n: np.ndarray, q_tilde: np.ndarray, t1: float) -> np.ndarray:
        """Newton's start: each body moved by a rigid motion, keeping its current
        deformation. Free bodies use the rigid motion that best fits their BDF predictor
        q~ (mass-weighted shape matching); bodies with Dirichlet handles the one that best
        maps their handle vertices onto the handles' prescribed positions. Stiff bodies
        then start on their rigid manifold; a linear start (q_n) makes Newton crawl (tens
        of iterations) through the stiff stretching a linearised rotation causes. Contact
        scenes keep the CCD-safe part of the move."""
        mdl = self.model
        q0 = q_n.copy()
        m = self.lumped.numpy()
        handles = [(ids, motion(t1, mdl.rest[ids])) for ids, motion in mdl.handles]
        for s, e in mdl.body_vertex_ranges:
            own = [(ids, tgt) for ids, tgt in handles if s <= ids[0] < e]
            if own:
                ids = np.concatenate([i for i, _ in own])
                src, dst, w = q_n[ids], np.concatenate([t for _, t in own]), np.ones((len(ids), 1))
            else:
                src, dst, w = q_n[s:e], q_tilde[s:e], m[s:e, None]
            cs = (w * src).sum(0) / w.sum()
            cd = (w * dst).sum(0) / w.sum()
            U, _, Vt = np.linalg.svd(((dst - cd) * w).T @ (src - cs))
            R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
            q0[s:e] = (q_n[s:e] - cs) @ R.T + cd
        c = mdl.contact
        if c is not None:  # handle-driven bodies move first, then the free ones, each cut by CCD
            driven = np.zeros(mdl.num_vertices, bool)
            for s, e in mdl.body_vertex_ranges:
                if any(s <= ids[0] < e for ids, _ in handles):
                    driven[s:e] = True
            start = q_n
            for group in (driven, ~driven):
                if not group.any():
                    continue
                target = start.copy()
                target[group] = q0[group]
                V0 = c.collision_vertices(start, self._obstacle_now)
                V1 = c.collision_vertices(target, self._obstacle_now)
                a = c.max_step(c.candidates(V0, V1), V0, V1)
                if a < 1.0:
                    target = start + 0.5 * a * (target - start)
                start = target
            q0 = start
        for ids, tgt in handles:
            q0[ids] = tgt
        return q0

    def _move_obstacles(self, st: State, t1: float):
        mdl = self.model
        if not any(ob.motion is not None for ob in mdl.mesh_obstacles):
            return st.obstacle
        new = []
        for ob in mdl.mesh_obstacles:
            new.append(np.asarray(ob.motion(t1), float) if ob.motion is not None else np.asarray(ob.vertices, float))
        new = np.concatenate(new)
        c = mdl.contact
        V0 = c.collision_vertices(st.q, st.obstacle)
        V1 = c.collision_vertices(st.q, new)
        if c.max_step(c.candidates(V0, V1), V0, V1) < 1.0:
            raise SimulationError(f"step {st.step}: a kinematic obstacle's prescribed motion would pass through a body"
                                  " within one step; reduce h")
        return new

    def _smooth_gradient(self, q, q_tilde, q_n, wgt) -> np.ndarray:
        """Gradient of inertia + w (strain + gravity) (no contact), (N, 3)."""
        mdl = self.model
        qt = torch.from_numpy(q)
        g = inertia.mass_times(qt - torch.from_numpy(q_tilde), mdl.tets_t, self.w)
        g = g + wgt * neo_hookean.gradient(qt, mdl.tets_t, mdl.dm_inv, mdl.volumes, self.mu, self.lam, self.a3, mdl.num_vertices)
        if self.g is not None:
            g = g + wgt * grav.gravity_gradient(self.lumped, self.g)
        return g.numpy()

    def _friction_U(self, q, ctx):
        """The step's displacements on the collision mesh (velocity x h; kinematic obstacle
        vertices do not slide against themselves: zero), what the lagged friction is a function of."""
        bdf = ctx["bdf"]
        obs = ctx["obstacle"]
        return self.model.contact.collision_vertices(bdf.velocity(q, ctx["q_n"], ctx["q_prev"]) * bdf.h,
                                                     None if obs is None else np.zeros_like(obs))

    def _grad_hess(self, q, ctx, col, V, timer):
        mdl = self.model
        tc0 = time.perf_counter()
        wgt = ctx["bdf"].weight
        grad = self._smooth_gradient(q, ctx["q_tilde"], ctx["q_n"], wgt)
        H12 = neo_hookean.hessian_blocks(torch.from_numpy(q), mdl.tets_t, mdl.dm_inv, mdl.volumes, self.mu, self.lam,
                                         self.a3, project_psd=self._project)
        data = self._mass_data() + wgt * mdl.pattern.scatter_blocks(H12.numpy())
        timer["assembly"] += time.perf_counter() - tc0
        c = mdl.contact
        active = c is not None and col is not None and not col.empty()
        if active or ctx["fric"] is not None:
            # the lagged friction term belongs to the whole step, whether or not the current
            # iterate has pairs inside dhat (gating it made the energy jump mid line search)
            tc0 = time.perf_counter()
            Hc = None
            if active:
                pot = ctx["pot"]
                grad = grad + c.barrier_grad(pot, col, V)
                Hc = c.barrier_hess(pot, col, V)
            if ctx["fric"] is not None:
                fp, tcol = ctx["fric"]
                cv = ctx["bdf"].velocity_gain
                U = self._friction_U(q, ctx)
                grad = grad + c.to_full_grad(fp.gradient(tcol, c.mesh, U))
                Hf = cv * c.to_full_hess(fp.hessian(tcol, c.mesh, U, c.ipctk.PSDProjectionMethod.CLAMP))
                Hc = Hf if Hc is None else Hc + Hf
            Hc = self._restrict(Hc)
            data = mdl.pattern.add_sparse(data, Hc)
            timer["contact"] += time.perf_counter() - tc0
        return grad, data

    def _gradient(self, q, ctx, col, V) -> np.ndarray:
        """The gradient of the step's energy at q (N, 3), as ``_grad_hess`` computes it."""
        c = self.model.contact
        grad = self._smooth_gradient(q, ctx["q_tilde"], ctx["q_n"], ctx["bdf"].weight)
        if c is not None and col is not None and not col.empty():
            grad = grad + c.barrier_grad(ctx["pot"], col, V)
        if c is not None and ctx["fric"] is not None:
            fp, tcol = ctx["fric"]
            U = self._friction_U(q, ctx)
            grad = grad + c.to_full_grad(fp.gradient(tcol, c.mesh, U))
        return grad

    def _restrict(self, H):
        free = np.flatnonzero(self.model.free_index >= 0)
        if len(free) == H.shape[0]:
            return H
        return H[free][:, free]

    def _energy(self, q, ctx, col, V) -> float:
        mdl = self.model
        bdf = ctx["bdf"]
        qt = torch.from_numpy(q)
        d = qt - torch.from_numpy(ctx["q_tilde"])
        e = 0.5 * float((d * inertia.mass_times(d, mdl.tets_t, self.w)).sum())
        es = self._elastic_energy(q)
        if self.g is not None:
            es += float(grav.gravity_energy(qt - torch.from_numpy(ctx["q_n"]), self.lumped, self.g))
        e += bdf.weight * es
        c = mdl.contact
        if c is not None and col is not None and not col.empty():
            e += c.barrier_value(ctx["pot"], col, V)
        if c is not None:
            if ctx["fric"] is not None:
                fp, tcol = ctx["fric"]
                U = self._friction_U(q, ctx)
                e += float(fp(tcol, c.mesh, U)) / bdf.velocity_gain
        return e

    # ---------------------------------------------------------------- rollout
    def rollout(self, steps: int, state: State | None = None, *, progress: bool = False, callback=None) -> Trajectory:
        """Simulate ``steps`` steps; on failure raise SimulationError carrying the trajectory so far."""
        st = state or self.initial_state()
        qs, vs, ts, diags = [st.q.copy()], [st.v.copy()], [st.t], []
        it = range(steps)
        if progress:
            from tqdm import tqdm

            it = tqdm(it, desc="simulate", unit="step", leave=False)
        for _ in it:
            try:
                st, d = self.step(st)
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
        return self._trajectory(ts, qs, vs, diags)

    def _trajectory(self, ts, qs, vs, diags) -> Trajectory:
        mdl = self.model
        keys = ("newton_iterations", "residual", "min_distance_m", "min_det_F", "energy_J", "wall_s", "kappa")
        dg = {k: np.array([d[k] for d in diags], float) for k in keys} if diags else {k: np.zeros(0) for k in keys}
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
