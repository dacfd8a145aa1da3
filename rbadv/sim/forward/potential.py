"""The incremental potential of one internal step, its gradient and Hessian (``Simulator``'s part).

    E(q) = 1/2 (q - q~)^T M (q - q~) + w (Psi(q) + R(q) - g^T M (q - q_n) + kappa B(q)) + D(q) / c_v

with w the BDF weight, Psi the strain energy (compiled kernels ``energies.nh_kernels``), R the
material damping's pseudo-potential on the Green strain rate (``energies.damping``; absent for an
undamped material), kappa the barrier stiffness in physical units and B ipctk's barrier over the
active pairs (``contact``), D the friction potential lagged at the step's start on U = h v(q)
(c_v = dU/dq).
Per-element PSD projection of the strain Hessian; the step's barrier stiffness (fixed, or IPC's
adaptive balance); the mechanical energy the diagnostics report.
"""
from __future__ import annotations

import time

import numpy as np

from rbadv.sim.energies import damping, nh_kernels
from rbadv.sim.integrator import BDFStep
from rbadv.sim.state import State


class IncrementalPotential:
    """Energy terms of a step: mixed into ``rbadv.sim.simulator.Simulator`` (uses its model,
    options, material arrays and mass matrix)."""

    def _elastic_energy(self, q: np.ndarray) -> float:
        return float(nh_kernels.energy(q, self.model.tets, self._k_dmi, self._k_scale, self._k_mu, self._k_lam,
                                       self.opts.inversion_barrier, self._k_bmod))

    def _damping_history(self, bdf, q_n, q_prev):
        """The damping's (B, k) of a step from q_n (``damping.history``), None when undamped."""
        if self._k_visc is None:
            return None
        return damping.history(q_n, q_prev, self.model.tets, self._k_dmi, bdf.coefficients, bdf.h)

    def damping_work(self, q: np.ndarray, q_n: np.ndarray, damp) -> float:
        """What the material damping dissipated over a step q_n -> q [J]: the viscous stress's work
        on the strain increment (``damping.work``; 0 when undamped)."""
        if damp is None:
            return 0.0
        return float(damping.work(q, q_n, self.model.tets, self._k_dmi, self._k_visc, damp[0], damp[1]))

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

    def _lagged_friction(self, q_lag, obstacle, pot, h: float):
        """(FrictionPotential, TangentialCollisions, barrier) lagged at q_lag for a step of h (the
        potential is on displacements U = h v: it mollifies at |U| = eps_v h), or None without pairs."""
        c, o = self.model.contact, self.opts
        V_lag, col_lag = self._collisions_at(q_lag, obstacle)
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
        V, col = self._collisions_at(q, ctx["obstacle"])
        if st.kappa is not None and (not col.empty() or bool(self._touching(st.q, st.obstacle))):
            return st.kappa  # a pair at the step's start or at its initial guess: carried
        w = ctx["bdf"].weight
        w_ref = BDFStep(o.bdf_order, o.h).weight
        g_e = self._smooth_gradient(q, ctx["q_tilde"], st.q, w, ctx.get("damp")) * (w_ref / w)
        k0, kmax = c.initial_kappa(c.barrier(1.0), col, V, g_e, self.avg_mass, mdl.bbox_diagonal)
        kappa = k0 / w_ref if (st.kappa is None or col.empty()) else st.kappa
        self._kappa_max = max(kmax / w_ref, kappa)
        return kappa

    def _smooth_gradient(self, q, q_tilde, q_n, wgt, damp=None) -> np.ndarray:
        """Gradient of inertia + w (strain + damping + gravity) (no contact), (N, 3)."""
        gs = np.zeros_like(q)
        nh_kernels.gradient(q, self.model.tets, self._k_dmi, self._k_scale, self._k_mu, self._k_lam, gs,
                            self.opts.inversion_barrier, self._k_bmod)
        if damp is not None:
            damping.gradient(q, self.model.tets, self._k_dmi, self._k_visc, damp[0], damp[1], gs)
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
                                        pat.block_pos.reshape(-1, 144), gs, data, self._project,
                                        self.opts.inversion_barrier, self._k_bmod)
        damp = ctx.get("damp")
        if damp is not None:
            damping.gradient_and_hessian(q, mdl.tets, self._k_dmi, self._k_visc, damp[0], damp[1], wgt,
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
        grad = self._smooth_gradient(q, ctx["q_tilde"], ctx["q_n"], ctx["bdf"].weight, ctx.get("damp"))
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
        damp = ctx.get("damp")
        if damp is not None:
            e += bdf.weight * float(damping.energy(q, mdl.tets, self._k_dmi, self._k_visc, damp[0], damp[1]))
        c = mdl.contact
        if c is not None and col is not None and not col.empty():
            e += c.barrier_value(ctx["pot"], col, V)
        if c is not None and ctx["fric"] is not None:
            fp, tcol = ctx["fric"][:2]
            e += float(fp(tcol, c.mesh, self._friction_U(q, ctx))) / bdf.velocity_gain
        return e
