"""The forward simulator: one internal step = one projected-Newton solve of the incremental potential.

    E(q) = 1/2 (q - q~)^T M (q - q~) + w (Psi(q) - g^T M (q - q_n) + kappa B(q)) + D(q) / c_v

with w the BDF weight of the step (``integrator.BDFStep``), kappa the barrier stiffness in
physical units and B ipctk's barrier over active pairs, and D the lagged friction
potential on U = h v(q) (c_v = dU/dq). Newton: per-element PSD projection, sparse
Cholesky (symbolic analysis reused while the pattern is unchanged), CCD-bounded
backtracking line search (Armijo). Converged when max |dq| / h < newton_tol [m/s] on the
free DOFs. Pinned (Dirichlet) DOFs move to their prescribed positions along a CCD-checked
path first and are eliminated from the system.

``Simulator.step`` advances one output step h through ``stepping.StepPlan`` (adaptive
internal steps while a contact is resolved); ``solve_step`` is one internal step.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import SimulationError
from .material import stable_neo_hookean_params, validate_material_arrays
from ..trajectory import Trajectory
from .energies import inertia, nh_kernels
from .integrator import BDFStep
from .linear import make_solver
from .model import Model
from .state import State
from .tape import StepTape, snapshot_solve

PHASES = ("assembly", "factorization", "solve", "contact", "ccd", "line_search", "other")
ROUNDOFF = 64 * np.finfo(np.float64).eps
"""a Newton step below this times the positions' scale is round-off: converged"""


class StepTooLarge(SimulationError):
    """A step of this size cannot start: a prescribed motion (handle, kinematic obstacle)
    would pass through a body, or (approach limit) a body would reach contact well inside
    it. ``fraction`` is the part of the step that is safe (the step controller retries)."""

    def __init__(self, message: str, fraction: float, *, cause: str, diagnostics: dict | None = None):
        super().__init__(message, diagnostics=dict(diagnostics or {}, cause=cause, fraction=fraction))
        self.fraction = float(fraction)
        self.cause = cause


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


@dataclass
class StepResult:
    """One internal step: the new state, its diagnostics and (when recorded) its tape."""

    state: State
    diagnostics: dict
    tape: StepTape | None = None


def backtracking_line_search(trial, e0: float, slope: float, e_round: float, alpha: float = 1.0,
                             slope_at=None, max_halvings: int = 40):
    """Armijo backtracking (c = 1e-4, halving) along a descent direction.

    ``trial(alpha)`` -> (energy, payload); ``slope`` the directional derivative at alpha = 0
    (< 0); ``e_round`` the energy's round-off level [J]. A trial with a strict Armijo decrease
    is taken. One that passes only within ``e_round`` (the energies cannot tell) is taken if
    ``slope_at(alpha, payload)``, the directional derivative there, shows that it did not
    overshoot the line minimum: slope_at <= 0.8 |slope| (approximate Wolfe, Hager & Zhang
    2005, delta = 0.1); without ``slope_at`` at once. Taking such a trial unconditionally lets
    Newton cycle between two iterates of equal energy on both sides of the line minimum.
    Returns (alpha, payload), or None when no trial passes.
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
        self.g = None if self.opts.gravity is None else torch.tensor(self.opts.gravity, dtype=torch.float64)
        with torch.no_grad():
            self._set_material(material)
        self.solver = make_solver(self.opts.linear_solver)
        self.iterate_hook = None
        """optional callable(q (N, 3), collision vertices or None) run on every accepted Newton iterate"""
        self._project = True
        self._kappa_max = float("inf")
        from .stepping import StepPlan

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

    # ---------------------------------------------------------------- energies
    def _elastic_energy(self, q: np.ndarray) -> float:
        return float(nh_kernels.energy(q, self.model.tets, self._k_dmi, self._k_scale, self._k_mu, self._k_lam))

    def _gravity_energy(self, q: np.ndarray) -> float:
        """-sum_i m_i g . q_i [J] (0 without gravity)."""
        return 0.0 if self._gravity_force is None else -float((self._gravity_force * q).sum())

    def mass_times(self, x: np.ndarray) -> np.ndarray:
        """M x for a vertex field x (N, 3) (consistent mass)."""
        return self.M @ x

    def kinetic_energy(self, v: np.ndarray) -> float:
        return 0.5 * float((v * (self.M @ v)).sum())

    def mechanical_energy(self, q: np.ndarray, v: np.ndarray) -> float:
        """kinetic + strain + gravitational potential (relative to z = 0) [J]."""
        return self.kinetic_energy(v) + self._elastic_energy(q) + self._gravity_energy(q)

    def min_det_F(self, q: np.ndarray) -> float:
        """The smallest det F over the tets (negative: an inverted tet)."""
        return float(nh_kernels.min_det(q, self.model.tets, self._k_dmi))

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
        c = self.model.contact
        V = c.collision_vertices(q, obstacle)
        return c.touching_pairs(c.collisions(c.candidates(V), V), V)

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
        ctx = dict(q_tilde=q_tilde, q_n=st.q, q_prev=st.q_prev, bdf=bdf, pot=None, fric=None, obstacle=obstacle,
                   kappa_ip=0.0, kappa_max_ip=np.inf)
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
                info2["newton_iterations"] += info["newton_iterations"]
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

    def _tape(self, st, q, bdf, ctx, rec, keep_factor, diag) -> StepTape:
        tape = StepTape(bdf=bdf, q_new=q, v_new=bdf.velocity(q, st.q, st.q_prev), q_n=st.q, v_n=st.v,
                        q_prev=st.q_prev if bdf.order == 2 else None, v_prev=st.v_prev if bdf.order == 2 else None,
                        pot=rec.get("pot"), fric=ctx["fric"], pot_lag=ctx["fric"][2] if ctx["fric"] else None,
                        q_lag=st.q, obstacle=ctx["obstacle"], t=st.t, newton=diag)
        if ctx["fric"] is not None:
            tape.fric = ctx["fric"][:2]
        if keep_factor:
            tape.col, tape.V = rec.get("col"), rec.get("V")
            tape.precond = snapshot_solve(self.solver)
        return tape

    def _lagged_friction(self, q_lag, obstacle, pot, h: float):
        """(FrictionPotential, TangentialCollisions, barrier) lagged at q_lag for a step of h (the
        potential is on displacements U = h v: it mollifies at |U| = eps_v h), or None without pairs."""
        c, o = self.model.contact, self.opts
        V_lag = c.collision_vertices(q_lag, obstacle)
        col_lag = c.collisions(c.candidates(V_lag), V_lag)
        if col_lag.empty():
            return None
        tcol = c.friction_collisions(col_lag, V_lag, pot, o.friction)
        if tcol.empty():
            return None
        return (c.ipctk.FrictionPotential(o.eps_v * h), tcol, pot)

    def _step_kappa(self, st: State, q: np.ndarray, ctx: dict) -> float:
        """The step's barrier stiffness in physical units. Fixed: the scene's. Adaptive: IPC's
        balance (ipctk.initial_barrier_stiffness) evaluated at the weight of a step of the output
        h, at steps that begin with no pair inside dhat (changing kappa then changes no energy);
        otherwise the carried value, so the physical stiffness never jumps with h or order."""
        mdl, o, c = self.model, self.opts, self.model.contact
        if o.kappa != "adaptive":
            self._kappa_max = float(o.kappa)
            return float(o.kappa)
        V = c.collision_vertices(q, ctx["obstacle"])
        col = c.collisions(c.candidates(V), V)
        if st.kappa is not None and (not col.empty() or bool(self._touching(st.q, st.obstacle))):
            return st.kappa  # a pair at the step's start or at its initial guess: carried
        w = ctx["bdf"].weight
        w_ref = BDFStep(o.bdf_order, o.h).weight
        g_e = self._smooth_gradient(q, ctx["q_tilde"], st.q, w) * (w_ref / w)
        k0, kmax = c.initial_kappa(c.barrier(1.0), col, V, g_e, self.avg_mass, mdl.bbox_diagonal)
        kappa = k0 / w_ref if (st.kappa is None or col.empty()) else st.kappa
        self._kappa_max = max(kmax / w_ref, kappa)
        return kappa

    # ---------------------------------------------------------------- Newton
    def _newton(self, st: State, q: np.ndarray, ctx: dict, timer: dict, rec: dict | None):
        """Projected Newton from q; returns (q, info). rec (when recording) receives the final
        iterate's barrier, collisions and collision vertices (the solver then holds the factor
        of exactly that iterate's matrix)."""
        mdl, o = self.model, self.opts
        c = mdl.contact
        bdf = ctx["bdf"]
        h, wgt = bdf.h, bdf.weight
        free = mdl.free_index >= 0
        it, res, min_d, prev_min_d = 0, np.inf, np.inf, np.inf
        alphas = []
        converged = False
        col = V = None
        q_scale = float(np.abs(q).max()) + mdl.bbox_diagonal
        for it in range(1, o.max_newton_iterations + 1):
            tc0 = time.perf_counter()
            if c is not None:
                V = c.collision_vertices(q, ctx["obstacle"])
                col = c.collisions(c.candidates(V), V)
                min_d = c.min_distance(col, V)
            timer["contact"] += time.perf_counter() - tc0
            grad, Hdata = self._grad_hess(q, ctx, col, V, timer)
            tc0 = time.perf_counter()
            A = mdl.pattern.matrix(Hdata)
            try:
                self.solver.factorize(A, mdl.pattern.version)
            except Exception as exc:  # not SPD: should not happen with the PSD policy
                raise SimulationError(f"step {st.step}: factorisation failed: {exc}",
                                      diagnostics=dict(iteration=it, cause="factorisation")) from exc
            timer["factorization"] += time.perf_counter() - tc0
            tc0 = time.perf_counter()
            dq_free = -self.solver.solve(grad.reshape(-1)[free])
            timer["solve"] += time.perf_counter() - tc0
            if not np.isfinite(dq_free).all():
                raise SimulationError(f"step {st.step}: Newton direction is not finite (NaN/Inf)",
                                      diagnostics=dict(iteration=it, cause="nan"))
            step_inf = float(np.abs(dq_free).max())
            res = step_inf / h
            # converged: the step's velocity change below newton_tol, or the step below the
            # round-off of the positions themselves (tiny internal steps, tight tolerances)
            if res < o.newton_tol or step_inf <= ROUNDOFF * q_scale:
                converged = True
                break
            dq = np.zeros(3 * mdl.num_vertices)
            dq[free] = dq_free
            dq = dq.reshape(-1, 3)
            alpha = 1.0
            sweep = None
            if c is not None:  # CCD bound
                tc0 = time.perf_counter()
                V1 = c.collision_vertices(q + dq, ctx["obstacle"])
                sweep = c.candidates(V, V1)
                alpha = min(1.0, c.max_step(sweep, V, V1))
                timer["ccd"] += time.perf_counter() - tc0
                if alpha <= 0:
                    raise SimulationError(f"step {st.step}: CCD allows no motion (stuck at contact)",
                                          diagnostics=dict(iteration=it, min_distance_m=min_d, cause="ccd"))
            tc0 = time.perf_counter()
            e0 = self._energy(q, ctx, col, V)
            slope = float((grad * dq).sum())
            # energy differences below this are round-off (the strain energy is a sum of O(mu V) terms)
            e_round = 1e-13 * (abs(e0) + wgt * self._strain_scale)

            def trial(a):
                qa = q + a * dq
                if c is not None:
                    Va = c.collision_vertices(qa, ctx["obstacle"])
                    cola = c.collisions(sweep, Va)
                else:
                    Va = cola = None
                return self._energy(qa, ctx, cola, Va), (qa, Va, cola)

            def slope_at(a, payload):
                qa, Va, cola = payload
                return float((self._gradient(qa, ctx, cola, Va) * dq).sum())

            found = backtracking_line_search(trial, e0, slope, e_round, alpha, slope_at)
            timer["line_search"] += time.perf_counter() - tc0
            if found is None:
                raise SimulationError(f"step {st.step}: line search failed (no decrease along the Newton direction;"
                                      f" residual {res:.3g} m/s)",
                                      diagnostics=dict(iteration=it, residual=res, min_distance_m=min_d,
                                                       cause="line_search", **self._stall_report(q, ctx, col, V, dq)))
            alpha, (q, Vt, colt) = found
            alphas.append(alpha)
            if self.iterate_hook is not None:
                self.iterate_hook(q, Vt)
            if c is not None and self.opts.kappa == "adaptive":
                d_new = c.min_distance(colt, Vt)
                if np.isfinite(d_new) and np.isfinite(prev_min_d):
                    # ipctk takes squared distances (it compares them with (1e-9 bbox)^2)
                    k_new = c.ipctk.update_barrier_stiffness(prev_min_d**2, d_new**2, ctx["kappa_max_ip"],
                                                             ctx["kappa_ip"], mdl.bbox_diagonal)
                    if k_new != ctx["kappa_ip"]:
                        ctx["kappa_ip"] = k_new
                        ctx["pot"] = c.barrier(k_new)
                prev_min_d = d_new
        info = dict(newton_iterations=it, residual=res, min_distance_m=min_d, converged=converged, alphas=alphas)
        if not converged:
            raise SimulationError(f"step {st.step} (t = {st.t + h:.4g} s, h = {h:.3g} s): Newton did not converge in"
                                  f" {o.max_newton_iterations} iterations (residual {res:.3g} m/s, tol {o.newton_tol:g})",
                                  diagnostics=dict(info, cause="newton", **self._stall_report(q, ctx, col, V, None)))
        if rec is not None:
            rec.update(pot=ctx["pot"], col=col, V=V)
        return q, info

    def _stall_report(self, q, ctx, col, V, dq) -> dict:
        """Where a failed solve stalls: the vertex with the largest residual force, its body, and
        the size of each term's gradient there (inertia, strain+gravity, barrier, friction) [kg m]."""
        mdl, c = self.model, self.model.contact
        w = ctx["bdf"].weight
        g_in = self.M @ (q - ctx["q_tilde"])
        g_el = self._smooth_gradient(q, ctx["q_tilde"], ctx["q_n"], w) - g_in
        g_b = np.zeros_like(q) if c is None or col is None or col.empty() else c.barrier_grad(ctx["pot"], col, V)
        g_f = np.zeros_like(q)
        if c is not None and ctx["fric"] is not None:
            fp, tcol = ctx["fric"][:2]
            g_f = c.to_full_grad(fp.gradient(tcol, c.mesh, self._friction_U(q, ctx)))
        total = g_in + g_el + g_b + g_f
        total[mdl.free_index.reshape(-1, 3)[:, 0] < 0] = 0.0
        i = int(np.argmax(np.abs(total).max(1)))
        body = next(k for k, (s, e) in enumerate(mdl.body_vertex_ranges) if s <= i < e)
        terms = {k: float(np.abs(g[i]).max()) for k, g in (("inertia", g_in), ("strain_gravity", g_el),
                                                          ("barrier", g_b), ("friction", g_f))}
        return dict(stall_vertex=i, stall_body=mdl.body_names[body], stall_terms=terms,
                    stall_dominant=max(terms, key=terms.get),
                    contact_pairs=0 if col is None else len(col))

    # ---------------------------------------------------------------- initial guess
    def _rigid_fit(self, q_n: np.ndarray, q_tilde: np.ndarray, handles) -> np.ndarray:
        """Each body moved by the rigid motion that best fits its BDF predictor q~ (mass-weighted
        shape matching), or for a handle-driven body the one that best maps its handle vertices
        onto their prescribed positions; each keeps its current deformation."""
        mdl = self.model
        q0 = q_n.copy()
        m = self.lumped.numpy()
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
        return q0

    def _initial_guess(self, st: State, q_tilde: np.ndarray, t1: float, obstacle, approach: set | None) -> np.ndarray:
        """Newton's start: the rigid fit (``_rigid_fit``; a stiff body then starts on its rigid
        manifold, where a linear start makes Newton crawl). Contact scenes move the
        handle-driven bodies first, then the free ones, each along a CCD-checked path: a free
        body's move is cut back by CCD; a driven body whose rigid move collides moves only its
        handle vertices, and if even that collides the step raises ``StepTooLarge``."""
        mdl = self.model
        handles = [(ids, motion(t1, mdl.rest[ids])) for ids, motion in mdl.handles]
        q_fit = self._rigid_fit(st.q, q_tilde, handles)
        for ids, tgt in handles:
            q_fit[ids] = tgt
        c = mdl.contact
        if c is None:
            return q_fit
        if approach is not None:
            self._check_approach(st, q_fit, obstacle, approach)
        driven = np.zeros(mdl.num_vertices, bool)
        for s, e in mdl.body_vertex_ranges:
            if any(s <= ids[0] < e for ids, _ in handles):
                driven[s:e] = True
        start = st.q
        for group in (driven, ~driven):
            if not group.any():
                continue
            target = start.copy()
            target[group] = q_fit[group]
            V0 = c.collision_vertices(start, obstacle)
            a = c.max_step(c.candidates(V0, c.collision_vertices(target, obstacle)), V0,
                           c.collision_vertices(target, obstacle))
            if a < 1.0 and group is driven:
                target = start.copy()
                for ids, tgt in handles:
                    target[ids] = tgt
                V1 = c.collision_vertices(target, obstacle)
                a = c.max_step(c.candidates(V0, V1), V0, V1)
                if a < 1.0:
                    raise StepTooLarge(f"step {st.step}: the handles' prescribed motion would pass through a body"
                                       f" within h = {t1 - st.t:.3g} s", a, cause="handle_motion")
            elif a < 1.0:
                target = start + 0.5 * a * (target - start)
            start = target
        return start

    def _check_approach(self, st: State, q_fit: np.ndarray, obstacle, touching: set) -> None:
        """The approach limit: bodies that touch nothing follow their rigid fit, the others stay;
        if that path reaches contact inside the step (CCD fraction a < 1), raise ``StepTooLarge``
        with half of it, so that the step closes at most half the gap and a stiff impact
        starts from a step that can resolve it."""
        mdl, c = self.model, self.model.contact
        busy = {b for pair in touching for b in pair if b >= 0}
        target = st.q.copy()
        moved = False
        for k, (s, e) in enumerate(mdl.body_vertex_ranges):
            if k not in busy:
                target[s:e] = q_fit[s:e]
                moved = True
        if not moved:
            return
        V0 = c.collision_vertices(st.q, st.obstacle)
        V1 = c.collision_vertices(target, obstacle)
        a = c.max_step(c.candidates(V0, V1), V0, V1)
        if a < 1.0:
            raise StepTooLarge(f"step {st.step}: contact begins inside the step", 0.5 * a, cause="approach")

    def _move_obstacles(self, st: State, t1: float):
        mdl = self.model
        if not any(ob.motion is not None for ob in mdl.mesh_obstacles):
            return st.obstacle
        new = np.concatenate([np.asarray(ob.motion(t1), float) if ob.motion is not None else np.asarray(ob.vertices, float)
                              for ob in mdl.mesh_obstacles])
        c = mdl.contact
        V0 = c.collision_vertices(st.q, st.obstacle)
        V1 = c.collision_vertices(st.q, new)
        a = c.max_step(c.candidates(V0, V1), V0, V1)
        if a < 1.0:
            raise StepTooLarge(f"step {st.step}: a kinematic obstacle's prescribed motion would pass through a body"
                               f" within h = {t1 - st.t:.3g} s", a, cause="obstacle_motion")
        return new

    # ---------------------------------------------------------------- energy, gradient, Hessian
    def _smooth_gradient(self, q, q_tilde, q_n, wgt) -> np.ndarray:
        """Gradient of inertia + w (strain + gravity) (no contact), (N, 3)."""
        gs = np.zeros_like(q)
        nh_kernels.gradient(q, self.model.tets, self._k_dmi, self._k_scale, self._k_mu, self._k_lam, gs)
        if self._gravity_force is not None:
            gs -= self._gravity_force
        return self.M @ (q - q_tilde) + wgt * gs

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
        pat = mdl.pattern
        gs = np.zeros_like(q)
        data = np.zeros(pat.nnz + 1)
        nh_kernels.gradient_and_hessian(q, mdl.tets, self._k_dmi, self._k_scale, self._k_mu, self._k_lam, wgt,
                                        pat.block_pos.reshape(-1, 144), gs, data, self._project)
        if self._gravity_force is not None:
            gs -= self._gravity_force
        grad = self.M @ (q - ctx["q_tilde"]) + wgt * gs
        data = data[:pat.nnz] + self._mass_data()
        timer["assembly"] += time.perf_counter() - tc0
        c = mdl.contact
        active = c is not None and col is not None and not col.empty()
        if active or ctx["fric"] is not None:
            # the lagged friction term belongs to the whole step, whether or not the current
            # iterate has pairs inside dhat (gating it would make the energy jump mid line search)
            tc0 = time.perf_counter()
            Hc = None
            if active:
                grad = grad + c.barrier_grad(ctx["pot"], col, V)
                Hc = c.barrier_hess(ctx["pot"], col, V)
            if ctx["fric"] is not None:
                fp, tcol = ctx["fric"][:2]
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
            fp, tcol = ctx["fric"][:2]
            grad = grad + c.to_full_grad(fp.gradient(tcol, c.mesh, self._friction_U(q, ctx)))
        return grad

    def _restrict(self, H):
        free = np.flatnonzero(self.model.free_index >= 0)
        if len(free) == H.shape[0]:
            return H
        return H[free][:, free]

    def _energy(self, q, ctx, col, V) -> float:
        mdl = self.model
        bdf = ctx["bdf"]
        d = q - ctx["q_tilde"]
        e = 0.5 * float((d * (self.M @ d)).sum())
        e += bdf.weight * (self._elastic_energy(q) + self._gravity_energy(q - ctx["q_n"]))
        c = mdl.contact
        if c is not None and col is not None and not col.empty():
            e += c.barrier_value(ctx["pot"], col, V)
        if c is not None and ctx["fric"] is not None:
            fp, tcol = ctx["fric"][:2]
            e += float(fp(tcol, c.mesh, self._friction_U(q, ctx))) / bdf.velocity_gain
        return e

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
        keys = ("newton_iterations", "residual", "min_distance_m", "min_det_F", "energy_J", "wall_s", "kappa",
                "substeps", "rejected", "retries", "h_min")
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
