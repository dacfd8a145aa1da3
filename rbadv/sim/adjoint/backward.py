"""The linear algebra of one step's adjoint (used by ``rbadv.sim.adjoint.rollout``).

One internal step solves r(q; theta, history) = grad_q E = 0 for q_{n+1}, with

    r = M(w) (q - q~(q_n, v_n, q_{n-1}, v_{n-1})) + c (grad Psi(q; mu, lam, alpha^3) + grad R(q; q_n, q_{n-1}, alpha^3 eta)
        - m(w) g + kappa grad B(q) + kappa beta rate(grad B)) + grad_U D(U(q, q_n, q_{n-1}); lagged at q_lag)

(w = rho alpha V per tet, c the step's BDF weight, R the material damping on the strain rate of
q_{n-1}, q_n, q, U = h v(q) the friction displacement, beta the contact damping: the BDF rate of
grad B over q_{n-1}, q_n, q, whose history part enters through the barrier Hessians at q_n and q_{n-1}).
The backward solves H lambda = g with H the exact Hessian of E at the converged q_{n+1}:
conjugate gradients on H, assembled (the forward's compiled strain kernel unprojected, the mass
matrix and ipctk's unprojected contact Hessians), preconditioned by the forward's last
(PSD-projected) factor: the step's converged matrix (``SimOptions.step_end_factorization``),
which is H itself where the projection changed nothing (CG then stops after one or two
products), or an earlier iteration's. The inputs' gradients -lambda^T dr/dy of the smooth residual
are ``smooth_residual_vjp`` (compiled kernels and closed forms; ``smooth_residual`` is its
differentiable torch reference). Friction's dependence on the lagged positions goes through ipctk's
friction-force Jacobian.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch
from torch.autograd.function import once_differentiable

from rbadv.sim.material import stable_neo_hookean_params
from rbadv.sim.energies import gravity as grav
from rbadv.sim.energies import damping, inertia, neo_hookean, nh_kernels
from rbadv.sim.integrator import BDFStep
from rbadv.sim.model import Model
from rbadv.sim.state import StepTape


def smooth_residual(model: Model, bdf: BDFStep, gravity: torch.Tensor | None, q1, q_n, v_n, q_prev, v_prev,
                    E, nu, rho, alpha, viscosity=None) -> torch.Tensor:
    """Inertia + weighted (strain + damping + gravity) part of grad_q E, shape (N, 3) [kg m] (= N s^2).

    Differentiable in every argument (the strain part is ``CompiledStrainGradient`` when q1 does
    not require grad, the torch reference when it does): q1 (N, 3) [m] the new positions,
    q_n, v_n (N, 3) [m], [m/s] the current state, q_prev, v_prev the previous one (None
    for BDF-1), E [Pa], nu, rho [kg/m^3], alpha, viscosity [Pa s] per tet (T,) (viscosity None:
    undamped; zeros still give its gradient). Equals the simulator's ``_smooth_gradient`` (tested).
    """
    mu, lam = stable_neo_hookean_params(E, nu)
    w = rho * alpha * model.volumes
    q_tilde = bdf.predictor(q_n, v_n, q_prev, v_prev)
    r = inertia.mass_times(q1 - q_tilde, model.tets_t, w)
    kb = model.options.inversion_barrier_stiffness
    bmod = None if kb == 0 else kb / alpha**3
    if q1.requires_grad:  # the torch reference, differentiable in the positions too
        g_strain = neo_hookean.gradient(q1, model.tets_t, model.dm_inv, model.volumes, mu, lam, alpha**3,
                                        model.num_vertices, model.options.inversion_barrier, bmod)
    else:
        g_strain = CompiledStrainGradient.apply(q1, model, mu, lam, alpha**3, bmod)
    r = r + bdf.weight * g_strain
    if viscosity is not None:
        coef = model.volumes * alpha**3 * viscosity
        r = r + bdf.weight * damping.gradient_torch(q1, q_n, q_prev, bdf.coefficients, bdf.h, model.tets_t,
                                                    model.dm_inv, coef, model.num_vertices)
    if gravity is not None:
        r = r + bdf.weight * grav.gravity_gradient(inertia.lumped_masses(model.tets_t, w, model.num_vertices), gravity)
    return r


RESIDUAL_INPUTS = ("q_n", "v_n", "q_prev", "v_prev", "E", "nu", "rho", "alpha", "viscosity")


def smooth_residual_vjp(model: Model, potential, bdf: BDFStep, q1: np.ndarray, q_n, v_n, q_prev, v_prev,
                        material: tuple, y: np.ndarray, need: dict) -> dict:
    """y^T d(``smooth_residual``)/d(input) for the inputs ``need`` names (RESIDUAL_INPUTS), without
    autograd over the mesh: the inertia's and gravity's parts in closed form, the strain's through
    the compiled kernel's parameter VJP, the damping's through ``damping.gradient_history_vjp``;
    only the per-tet chain from (E, nu, rho, alpha, viscosity) to (mu, lam, alpha^3, mass, damping
    coefficient) is a torch graph (elementwise, T long). q1 ... v_prev: numpy (N, 3) (q_prev,
    v_prev None for BDF-1); material: the (T,) tensors (E, nu, rho, alpha, viscosity or None);
    potential: the simulator's ``IncrementalPotential`` of that material (its mass matrix and
    kernel arrays). Returns numpy arrays (state inputs) or tensors (material), None where not asked.
    Tested against the torch VJP of ``smooth_residual``."""
    a0, a1, a2 = bdf.coefficients
    h, W = bdf.h, bdf.weight
    order2 = bdf.order == 2
    out = dict.fromkeys(RESIDUAL_INPUTS)
    My = potential.M @ y
    if need.get("q_n"):
        out["q_n"] = (-a1 / a0) * My if order2 else -My
    if need.get("v_n"):
        out["v_n"] = (-h * a1 / a0**2) * My if order2 else -h * My
    if order2 and need.get("q_prev"):
        out["q_prev"] = (a2 / a0) * My
    if order2 and need.get("v_prev"):
        out["v_prev"] = (h * a2 / a0**2) * My
    eta = material[4]
    damped = eta is not None
    yw = W * y
    tets = model.tets
    gc = None  # y^T dr/d(damping coefficient) per tet, where alpha or the viscosity needs it
    if damped and (need.get("q_n") or need.get("q_prev") or need.get("viscosity") or need.get("alpha")):
        qp = q_prev if (order2 and a2 != 0.0) else q_n
        gn, gp, gc = np.zeros_like(q1), np.zeros_like(q1), np.zeros(model.num_tets)
        coef = potential.k_visc if potential.k_visc is not None else np.zeros(model.num_tets)
        damping.gradient_history_vjp(q1, q_n, qp, yw, tets, potential.k_dmi, coef, a0, a1, a2 if order2 else 0.0,
                                     h, gn, gp, gc)
        if need.get("q_n"):
            out["q_n"] = out["q_n"] + gn
        if order2 and need.get("q_prev"):
            out["q_prev"] = out["q_prev"] + gp
    mats = RESIDUAL_INPUTS[4:]
    if not any(need.get(k) for k in mats):
        return out
    # per-tet sensitivities of y^T r, then the elementwise chain to the material in torch
    q_tilde = bdf.predictor(q_n, v_n, q_prev, v_prev)
    d = (q1 - q_tilde)[tets]
    ys = y[tets]
    g_w = ((ys.sum(1) * d.sum(1)).sum(-1) + (ys * d).sum((1, 2))) / 20.0  # inertia: y^T M(w) (q1 - q~)
    if potential.g is not None:
        g_w = g_w - W * 0.25 * (ys @ potential.g.numpy()).sum(1)  # gravity: -W lumped(w) g
    kb = model.options.inversion_barrier_stiffness
    vol = model.volumes.numpy()
    g_mu, g_lam, g_st, g_bm = nh_kernels.gradient_parameter_vjp(
        q1, np.ascontiguousarray(yw), tets, potential.k_dmi, vol, potential.a3.numpy(), potential.k_mu,
        potential.k_lam, model.options.inversion_barrier, potential.k_bmod)
    leaves = [x.detach().requires_grad_(bool(need.get(k))) if x is not None else None
              for k, x in zip(mats, material)]
    names = [k for k, x in zip(mats, leaves) if need.get(k) and x is not None]
    with torch.enable_grad():
        E_, nu_, rho_, al_, eta_ = leaves
        mu, lam = stable_neo_hookean_params(E_, nu_)
        a3 = al_**3
        t = lambda x: torch.from_numpy(np.asarray(x))  # noqa: E731
        s = (mu * t(g_mu)).sum() + (lam * t(g_lam)).sum() + (a3 * t(g_st)).sum()
        s = s + (rho_ * al_ * model.volumes * t(g_w)).sum()
        if kb != 0:
            s = s + (kb / a3 * t(g_bm)).sum()
        if gc is not None:
            s = s + (model.volumes * a3 * eta_ * t(gc)).sum()
        grads = torch.autograd.grad(s, [leaves[mats.index(k)] for k in names], allow_unused=True) if names else []
    for k, g in zip(names, grads):
        out[k] = torch.zeros_like(material[mats.index(k)]) if g is None else g
    return out


class CompiledStrainGradient(torch.autograd.Function):
    """The strain gradient (N, 3) of ``neo_hookean.gradient`` at fixed positions, from the compiled
    kernel (``nh_kernels``), differentiable in mu, lam, stiff_scale and bmod (T,) through
    ``nh_kernels.gradient_parameter_vjp``; the backward's parameter VJP uses it (the positions'
    derivative there is the assembled Hessian)."""

    @staticmethod
    def forward(ctx, q, model, mu, lam, stiff_scale, bmod):
        jhat = model.options.inversion_barrier
        qn = q.detach().numpy()
        dmi = np.ascontiguousarray(model.dm_inv.numpy())
        vol = model.volumes.numpy()
        args = [x.detach().numpy() for x in (mu, lam, stiff_scale)]
        bm = None if bmod is None else bmod.detach().numpy()
        out = np.zeros_like(qn)
        nh_kernels.gradient(qn, model.tets, dmi, vol * args[2], args[0], args[1], out, jhat, bm)
        ctx.stash = (qn, model, dmi, vol, args, bm, jhat)
        return torch.from_numpy(out)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        qn, model, dmi, vol, (mu, lam, st), bm, jhat = ctx.stash
        g = nh_kernels.gradient_parameter_vjp(qn, np.ascontiguousarray(grad_out.numpy()), model.tets, dmi, vol, st,
                                              mu, lam, jhat, bm)
        g_mu, g_lam, g_st, g_bm = (torch.from_numpy(x) for x in g)
        return None, None, g_mu, g_lam, g_st, (g_bm if bm is not None else None)


class StepBackward:
    """Exact H products, the contact/friction pieces of r and their Jacobians for one tape."""

    def __init__(self, sim, tape: StepTape, friction_lag: str):
        self.sim, self.tape, self.model = sim, tape, sim.model
        self.free = self.model.free_index >= 0
        self.friction_lag = friction_lag
        c = self.model.contact
        if c is not None and tape.col is None:  # checkpoint mode: recompute the active set
            tape.V = c.collision_vertices(tape.q_new, tape.obstacle)
            tape.col = c.collisions(c.candidates(tape.V), tape.V)
        self.Hc = None  # exact contact Hessian over the free DOFs
        self.HD = None  # exact friction Hessian in collision-mesh DOFs (d^2 D / dU^2)
        self._cd = None  # the contact damping's history pieces (``_damping_history``), once asked for
        if c is not None:
            none = c.ipctk.PSDProjectionMethod.NONE
            H = None
            if not tape.col.empty():
                H = c.to_full_hess(tape.pot.hessian(tape.col, c.mesh, tape.V, none))
            if tape.fric is not None:
                fp, tcol = tape.fric
                self.U = self._friction_U()
                self.HD = fp.hessian(tcol, c.mesh, self.U, none)
                Hf = tape.bdf.velocity_gain * c.to_full_hess(self.HD)
                H = Hf if H is None else H + Hf
            if H is not None:
                idx = np.flatnonzero(self.free)
                self.Hc = sp.csr_matrix(H[idx][:, idx] if len(idx) != H.shape[0] else H)

    def _friction_U(self):
        t, c = self.tape, self.model.contact
        U = t.bdf.velocity(t.q_new, t.q_n, t.q_prev) * t.bdf.h
        return c.collision_vertices(U, np.zeros_like(t.obstacle) if t.obstacle is not None else None)

    def _damping_history(self):
        """The contact damping's history pieces [(coefficient, H_B at unit stiffness over the full
        DOFs, grad B at unit stiffness)] for q_n (and q_{n-1}): r gains kappa_ip sum c_i grad B(q_i)
        (``IncrementalPotential.contact_damping_history``); None without contact damping."""
        t, c = self.tape, self.model.contact
        if t.contact_damping is None:
            return None
        if self._cd is None:
            kappa_ip, beta = t.contact_damping
            _, a1, a2 = t.bdf.coefficients
            unit, none = c.barrier(1.0), c.ipctk.PSDProjectionMethod.NONE
            pieces = []
            for coef, q in ((-a1 * beta / t.bdf.h, t.q_n), (a2 * beta / t.bdf.h, t.q_prev)):
                if coef == 0.0 or q is None:
                    pieces.append(None)
                    continue
                V, col = self.sim.collisions.at(q, t.obstacle)
                H = None if col.empty() else c.to_full_hess(unit.hessian(col, c.mesh, V, none))
                pieces.append((kappa_ip * coef, H, c.barrier_grad(unit, col, V)))
            self._cd = pieces
        return self._cd

    def contact_damping_vjp(self, y: np.ndarray):
        """y^T d r_damping / d(q_n, q_prev) for y (N, 3): two arrays (N, 3) or None (kappa_ip
        c_i H_B(q_i) y, the barrier Hessians symmetric)."""
        cd = self._damping_history()
        if cd is None:
            return None, None
        out = []
        for p in cd:
            if p is None or p[1] is None:
                out.append(None)
                continue
            out.append(p[0] * np.asarray(p[1] @ y.reshape(-1)).reshape(y.shape))
        return out[0], out[1]

    def contact_gradient(self) -> np.ndarray:
        """Barrier + contact damping + friction part of r at q_{n+1}, (N, 3) (for the residual check)."""
        t, c = self.tape, self.model.contact
        g = np.zeros_like(t.q_new)
        if c is None:
            return g
        for p in self._damping_history() or ():
            if p is not None:
                g = g + p[0] * p[2]
        if not t.col.empty():
            g = g + c.barrier_grad(t.pot, t.col, t.V)
        if t.fric is not None:
            fp, tcol = t.fric
            g = g + c.to_full_grad(fp.gradient(tcol, c.mesh, self.U))
        return g

    def exact_matrix(self) -> sp.csc_matrix:
        """The exact Hessian of E at q_{n+1} over the free DOFs, assembled: mass + weight x the
        unprojected strain blocks (the forward's compiled kernel) + the exact contact/friction part."""
        sim, mdl, t = self.sim, self.model, self.tape
        pat = mdl.pattern
        data = np.zeros(pat.nnz + 1)
        nh_kernels.gradient_and_hessian(t.q_new, mdl.tets, sim.potential.k_dmi, sim.potential.k_scale, sim.potential.k_mu, sim.potential.k_lam,
                                        t.bdf.weight, pat.block_pos.reshape(-1, 144), np.zeros_like(t.q_new), data,
                                        False, mdl.options.inversion_barrier, sim.potential.k_bmod)
        damp = sim.potential.damping_history(t.bdf, t.q_n, t.q_prev)
        if damp is not None:
            damping.gradient_and_hessian(t.q_new, mdl.tets, sim.potential.k_dmi, sim.potential.k_visc, damp[0], damp[1], t.bdf.weight,
                                         pat.block_pos.reshape(-1, 144), np.zeros_like(t.q_new), data, False)
        data = data[:pat.nnz] + sim.potential.mass_data()
        if self.Hc is not None:
            data = pat.add_sparse(data, self.Hc)
        return pat.matrix(data)

    def projected_matrix(self, v_n, v_prev) -> sp.csc_matrix:
        """The forward's (PSD-projected) Newton matrix at q_{n+1} (fallback preconditioner)."""
        from rbadv.sim.state import PHASES

        t = self.tape
        ctx = dict(q_tilde=t.bdf.predictor(t.q_n, v_n, t.q_prev, v_prev), q_n=t.q_n, q_prev=t.q_prev, bdf=t.bdf,
                   pot=t.pot, fric=t.fric, obstacle=t.obstacle,
                   damp=self.sim.potential.damping_history(t.bdf, t.q_n, t.q_prev))
        _, data = self.sim.potential.grad_hess(t.q_new, ctx, t.col, t.V, {k: 0.0 for k in PHASES})
        return self.model.pattern.matrix(data)

    # ------------------------------------------------------------ the step size's derivative
    def lam_residual(self, lam: np.ndarray, r_smooth: np.ndarray):
        """f(h, h_prev) = lam . r(q_{n+1}) of this step had it been of size h after a step of h_prev,
        up to a constant: the forward's gradient (``IncrementalPotential.gradient``) with the BDF
        coefficients, weight, damping rates and friction mollifier eps_v h of that size, at the same
        positions, contact set, physical barrier stiffness and lagged friction (whose normal forces
        scale with the weight). What does not depend on h is dotted with lam once; r_smooth: the
        step's smooth residual (``IncrementalPotential.smooth_gradient``), which gives the strain
        and gravity part."""
        t, mdl, pot, c = self.tape, self.model, self.sim.potential, self.model.contact
        order2 = t.bdf.order == 2
        M_lam = pot.M @ lam  # M is symmetric: lam . M (q - q~) = const - (M lam) . q~
        # the damping force is linear in its strain rate (a0 E(q1) - a1 E(q_n) + a2 E(q_{n-1})) / h:
        # lam . (its gradient) = (a0 X1 - a1 Xn + a2 Xp) / h with X = 2 sum_t c_t <E_t, F1_t^T L_t>,
        # L the deformation gradient of lam
        X = np.zeros(3)
        if pot.k_visc is not None:
            F = lambda x: neo_hookean.deformation_gradient(torch.from_numpy(x), mdl.tets_t, mdl.dm_inv)  # noqa: E731
            G = (F(t.q_new).transpose(1, 2) @ F(lam)).numpy()
            for k, q in enumerate((t.q_new, t.q_n, t.q_prev if order2 else None)):
                if q is not None:
                    X[k] = 2.0 * np.einsum("t,tij,tij->", pot.k_visc, damping.green_strains(q, mdl.tets, pot.k_dmi), G)
        # strain and gravity, whose weight is all that depends on h: what r_smooth holds besides
        # the inertia and the damping at the step's own size
        a0, a1, a2 = t.bdf.coefficients
        q_tilde = t.bdf.predictor(t.q_n, t.v_n, t.q_prev, t.v_prev)
        static = (float((lam * r_smooth).sum()) - float((M_lam * (t.q_new - q_tilde)).sum())) / t.bdf.weight \
            - (a0 * X[0] - a1 * X[1] + a2 * X[2]) / t.bdf.h
        kappa = t.kappa_ip / t.bdf.weight  # physical
        beta = mdl.options.contact_damping if c is not None else 0.0
        l_b1 = 0.0 if c is None or t.col.empty() else float((lam * c.barrier_grad(c.barrier(1.0), t.col, t.V)).sum())
        l_hist = [0.0, 0.0]  # lam . grad B (unit) at q_n and q_{n-1}: the contact damping's history
        for k, piece in enumerate(self._damping_history() or ()):
            if piece is not None:
                l_hist[k] = float((lam * piece[2]).sum())
        zeros_obs = np.zeros_like(t.obstacle) if t.obstacle is not None else None

        def f(h: float, h_prev: float | None) -> float:
            bdf = BDFStep(t.bdf.order, h, h / h_prev if order2 else 1.0)
            a0, a1, a2 = bdf.coefficients
            w = bdf.weight
            val = -float((M_lam * bdf.predictor(t.q_n, t.v_n, t.q_prev, t.v_prev)).sum())
            val += w * (static + (a0 * X[0] - a1 * X[1] + a2 * X[2]) / h)
            if c is None:
                return val
            if beta > 0:
                val += w * kappa * ((1.0 + beta * a0 / h) * l_b1 + beta * (-a1 * l_hist[0] + a2 * l_hist[1]) / h)
            else:
                val += w * kappa * l_b1
            if t.fric is not None:
                fp = c.ipctk.FrictionPotential(mdl.options.eps_v * h)
                U = c.collision_vertices(bdf.velocity(t.q_new, t.q_n, t.q_prev) * h, zeros_obs)
                g = c.to_full_grad(fp.gradient(t.fric[1], c.mesh, U))
                val += (w / t.bdf.weight) * float((lam * g).sum())
            return val

        return f

    def step_size_vjp(self, lam: np.ndarray, gv: np.ndarray, r_smooth: np.ndarray,
                      rel_step: float = 1e-5) -> tuple[float, float | None]:
        """(dL/dh, dL/dh_prev) of this step (h_prev's None for a BDF-1 step), given the adjoint
        lam (N, 3) (zero on pinned DOFs), dL/dv_{n+1} gv (N, 3) and the step's smooth residual
        r_smooth (``lam_residual``): gv . dv/dh at fixed positions
        (exact, through the BDF coefficients) minus lam . dr/dh (a central difference of
        ``lam_residual`` with steps rel_step h: r is smooth in h at fixed positions)."""
        t = self.tape
        h = t.bdf.h
        order2 = t.bdf.order == 2
        hp = h / t.bdf.omega if order2 else None
        with torch.enable_grad():  # (called inside an autograd backward)
            ht = torch.tensor(h, dtype=torch.float64, requires_grad=True)
            hpt = torch.tensor(hp if order2 else 1.0, dtype=torch.float64, requires_grad=True)
            bdf_t = BDFStep(t.bdf.order, ht, ht / hpt if order2 else 1.0)
            qs = [None if x is None else torch.from_numpy(x) for x in (t.q_new, t.q_n, t.q_prev)]
            vdot = (torch.from_numpy(gv) * bdf_t.velocity(*qs)).sum()
            dv = torch.autograd.grad(vdot, [ht, hpt], allow_unused=True)
        dv = [0.0 if d is None else float(d) for d in dv]

        lam_dr = self.lam_residual(lam, r_smooth)

        d = rel_step * h
        g_h = dv[0] - (lam_dr(h + d, hp) - lam_dr(h - d, hp)) / (2.0 * d)
        if not order2:
            return g_h, None
        dp = rel_step * hp
        g_hp = dv[1] - (lam_dr(h, hp + dp) - lam_dr(h, hp - dp)) / (2.0 * dp)
        return g_h, g_hp

    def friction_vjp(self, y: np.ndarray):
        """y^T d r_friction / d(q_n, q_prev, q_lag) for y (N, 3): three arrays (N, 3) or None.

        Through U = a0 q_{n+1} - a1 q_n + a2 q_{n-1}: -a1 HD y and a2 HD y; through the lagged
        normal forces and tangent bases (``friction_lag="differentiate"``): -J^T y with J
        ipctk's friction-force Jacobian with respect to the lagged positions."""
        t, c = self.tape, self.model.contact
        if c is None or t.fric is None:
            return None, None, None
        fp, tcol = t.fric
        y_col = np.asarray(c.mesh.vertices(np.asfortranarray(
            np.concatenate([y, np.zeros((c.K, 3))]) if c.K else y))).reshape(-1)
        hy = self.HD @ y_col
        _, a1, a2 = t.bdf.coefficients
        g_qn = c.to_full_grad(-a1 * hy)
        g_qp = c.to_full_grad(a2 * hy) if t.bdf.order == 2 else None
        g_lag = None
        if self.friction_lag == "differentiate":
            V_lag = c.collision_vertices(t.q_lag, t.obstacle)
            rest = c.mesh.rest_positions
            J = fp.force_jacobian(tcol, c.mesh, rest, np.asfortranarray(V_lag - rest), self.U, t.pot_lag,
                                  fp.LAGGED_DISPLACEMENTS)
            g_lag = c.to_full_grad(-(J.T @ y_col))  # r_f = -force(x_lag, U)
        return g_qn, g_qp, g_lag


