"""Adjoint gradients through the simulator (DESIGN §5).

One BDF step solves r(q; theta, history) = grad_q E = 0 for q_{n+1}, with

    r = M(w) (q - q~(q_n, v_n, q_{n-1}, v_{n-1})) + c (grad Psi(q; mu, lam, alpha^3) - m(w) g)
        + kappa grad B(q) + grad_U D(U(q, q_n, q_{n-1}); lagged at q_n)

(w = rho alpha V per tet, c the BDF weight, U = h v(q) the friction displacement).
``StepFunction`` wraps a step as a ``torch.autograd.Function``: its forward runs the
simulator's Newton solve (no autograd graph through Newton); its backward takes
dL/dq_{n+1} and dL/dv_{n+1}, forms g = dL/dq + (c_v / h) dL/dv (v_{n+1} is the BDF
combination of q_{n+1} and the history), solves H lambda = g over the free DOFs with H
the exact Hessian of E at the converged q_{n+1}, and gives every input y the gradient
-lambda^T dr/dy: a torch vector-Jacobian product of the torch-written smooth residual
for the material fields and the history, sparse ipctk Jacobians for friction.

Exact Hessian, cheap: the forward's last Newton matrix is PSD-projected (strain tets and
contact pairs), so it is not H. Its Cholesky factor P is kept (default) and used as the
preconditioner of conjugate gradients on the exact H, whose products H x come from a
torch VJP of the same residual (strain, inertia) plus ipctk's unprojected contact
Hessians. Where the projection changed nothing, CG stops after one product; measured
iterations and P's relative residual are in the backward statistics.

What is held constant (not differentiated):
- the barrier stiffness kappa of each step (the adaptive policy picks it from the state
  and the masses, so rho and alpha lose its dependence: measured 1e-4 / 6e-5 relative
  gradient error on a ball bouncing on a plane; none with ``SimOptions(kappa=<number>)``);
- with ``friction_lag="frozen"``, the lagged friction data built from q_n: normal force
  magnitudes, tangent bases and closest-point coordinates. Measured on a sliding block:
  gradients off by 30 % to 8x (the lagged normal force is as sensitive to q_n as the
  stiff barrier). The default ``"differentiate"`` differentiates them through ipctk's
  friction-force Jacobian with respect to the lagged positions (agrees with FD to ~1e-6).
  Either way the friction's dependence on q_{n+1}, q_n, q_{n-1} through U is exact; the
  set of lagged pairs (those within dhat at q_n) is fixed, which is smooth: a pair's
  normal force vanishes as it reaches dhat.
- Pinned (Dirichlet) DOFs follow their prescribed motion: they are eliminated and get no
  gradient (their motion is not a parameter); kinematic obstacles likewise.
The adjoint linearises at the forward's converged state: its accuracy is that of the
forward's convergence (the residual force left is in the backward statistics).

Memory: by default each step keeps its factor P (CHOLMOD: copied after the step; ~20 MB
per step for the 9k-tet ball). ``checkpoint=True`` keeps only the states and the small
per-step contact sets; backward then assembles and factorises the exact Hessian of a
step, and keeps using that factor as the CG preconditioner for the earlier steps while CG
converges within CHECKPOINT_REUSE_ITERATIONS, refactorising when it does not.
"""
from __future__ import annotations

import dataclasses

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import torch
from torch.autograd.function import once_differentiable

from ..errors import SimulationError
from ..materials import stable_neo_hookean_params
from .energies import gravity as grav
from .energies import inertia, neo_hookean
from .integrator import BDFStep
from .linear import make_solver
from .model import Model
from .simulator import Material, Simulator
from .state import State

FRICTION_LAG_MODES = ("differentiate", "frozen")
CG_RTOL = 1e-10
"""CG stops when sqrt(r^T P^-1 r / g^T P^-1 g) is below this"""
CG_MAX_ITERATIONS = 200
CHECKPOINT_REUSE_ITERATIONS = 15
"""checkpoint mode: CG iterations allowed with a later step's factor before refactorising"""


# ------------------------------------------------------------------------------ residual
def smooth_residual(model: Model, bdf: BDFStep, gravity: torch.Tensor | None, q1, q_n, v_n, q_prev, v_prev,
                    E, nu, rho, alpha) -> torch.Tensor:
    """Inertia + weighted (strain + gravity) part of grad_q E, shape (N, 3) [kg m] (= N s^2).

    Torch throughout, differentiable in every argument: q1 (N, 3) [m] the new positions,
    q_n, v_n (N, 3) [m], [m/s] the current state, q_prev, v_prev the previous one (None
    for BDF-1), E [Pa], nu, rho [kg/m^3], alpha per tet (T,). Equals the simulator's
    ``_smooth_gradient`` (tested).
    """
    mu, lam = stable_neo_hookean_params(E, nu)
    w = rho * alpha * model.volumes
    q_tilde = bdf.predictor(q_n, v_n, q_prev, v_prev)
    r = inertia.mass_times(q1 - q_tilde, model.tets_t, w)
    r = r + bdf.weight * neo_hookean.gradient(q1, model.tets_t, model.dm_inv, model.volumes, mu, lam, alpha**3,
                                              model.num_vertices)
    if gravity is not None:
        r = r + bdf.weight * grav.gravity_gradient(inertia.lumped_masses(model.tets_t, w, model.num_vertices), gravity)
    return r


# ------------------------------------------------------------------------------ tape
@dataclass
class StepTape:
    """What one step's backward needs (the forward fills it)."""

    bdf: BDFStep
    q_new: np.ndarray
    """converged q_{n+1} [m], (N, 3)"""
    q_n: np.ndarray
    q_prev: np.ndarray | None
    pot: object = None
    """ipctk barrier with the step's final kappa (None without contact)"""
    fric: tuple | None = None
    """(FrictionPotential, TangentialCollisions built at q_n) or None"""
    pot_lag: object = None
    """barrier the lagged friction normal forces were computed with"""
    obstacle: np.ndarray | None = None
    """mesh-obstacle vertex positions at t_{n+1} [m] (None without mesh obstacles)"""
    col: object = None
    """active normal collisions at q_{n+1} (None in checkpoint mode until recomputed)"""
    V: np.ndarray | None = None
    """collision-mesh vertices at q_{n+1}"""
    precond: object = None
    """callable b -> P^-1 b of the forward's last Newton matrix (None: refactorise)"""
    step: int = 0
    """index of the step (0: the first)"""
    newton: dict = field(default_factory=dict)
    """the forward step's diagnostics"""


def _snapshot_solve(solver):
    """A solve with the solver's current factor that survives its next factorisation."""
    name = getattr(solver, "name", None)
    if name == "cholmod" and getattr(solver, "_factor", None) is not None:
        return solver._factor.copy()
    if name == "cholespy" and getattr(solver, "_s", None) is not None:
        s = solver._s

        def solve(b):
            x = np.zeros_like(b)
            s.solve(np.ascontiguousarray(b), x)
            return x

        return solve
    if name == "scipy" and getattr(solver, "_lu", None) is not None:
        return solver._lu.solve
    return None


class AdjointSimulator(Simulator):
    """The forward simulator, recording the converged step's contact sets and factor.

    It reuses ``Simulator.step`` unchanged: ``_grad_hess`` is called by Newton at every
    iterate, the last time at the returned (converged) q, with the step's context (q~,
    barrier, lagged friction) and active collisions; the solver then holds the factor of
    exactly that iterate's matrix.
    """

    def __init__(self, model: Model, material: Material):
        super().__init__(model, material)
        self._rec = None
        self._recording = False

    def _grad_hess(self, q, ctx, col, V, timer):
        grad, data = super()._grad_hess(q, ctx, col, V, timer)
        if self._recording:
            if self._rec is None:
                self._rec = dict(pot_lag=ctx.get("pot"))
            self._rec.update(q=q, pot=ctx.get("pot"), fric=ctx.get("fric"), obstacle=ctx.get("obstacle"), col=col, V=V)
        return grad, data

    def taped_step(self, st: State, *, keep_factor: bool = True) -> tuple[State, dict, StepTape]:
        """One forward step and its tape."""
        self._rec, self._recording = None, True
        try:
            new, diag = self.step(st)
        finally:
            self._recording = False
        rec, self._rec = self._rec, None
        if rec is None or not np.array_equal(rec["q"], new.q):
            raise SimulationError("adjoint: the simulator's last Newton iterate is not the returned state; the"
                                  " recorded Hessian would not belong to the solution (Simulator.step changed?)")
        o = self.opts
        order = 1 if (st.q_prev is None or o.bdf_order == 1) else 2
        tape = StepTape(bdf=BDFStep(order, o.h), q_new=new.q, q_n=st.q, q_prev=st.q_prev if order == 2 else None,
                        pot=rec["pot"], fric=rec["fric"], pot_lag=rec["pot_lag"], obstacle=rec["obstacle"],
                        step=st.step, newton=diag)
        if keep_factor:
            tape.col, tape.V = rec["col"], rec["V"]
            tape.precond = _snapshot_solve(self.solver)
        return new, diag, tape


# ------------------------------------------------------------------------------ backward pieces
class _StepBackward:
    """Linear algebra of one step's backward: exact H products, CG, friction Jacobians."""

    def __init__(self, sim: AdjointSimulator, tape: StepTape, friction_lag: str):
        self.sim, self.tape, self.model = sim, tape, sim.model
        self.free = self.model.free_index >= 0
        self.friction_lag = friction_lag
        c = self.model.contact
        if c is not None and tape.col is None:  # checkpoint mode: recompute the active set
            tape.V = c.collision_vertices(tape.q_new, tape.obstacle)
            tape.col = c.collisions(c.candidates(tape.V), tape.V)
        self.Hc = None  # exact contact Hessian over the free DOFs
        self.HD = None  # exact friction Hessian in collision-mesh DOFs (d^2 D / dU^2)
        if c is not None:
            ipctk = c.ipctk
            none = ipctk.PSDProjectionMethod.NONE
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

    def contact_gradient(self) -> np.ndarray:
        """Barrier + friction part of r at q_{n+1}, (N, 3) (for the residual check)."""
        t, c = self.tape, self.model.contact
        g = np.zeros_like(t.q_new)
        if c is None:
            return g
        if not t.col.empty():
            g = g + c.barrier_grad(t.pot, t.col, t.V)
        if t.fric is not None:
            fp, tcol = t.fric
            g = g + c.to_full_grad(fp.gradient(tcol, c.mesh, self.U))
        return g

    def exact_matrix(self) -> sp.csc_matrix:
        """The exact Hessian over the free DOFs, assembled (checkpoint mode)."""
        sim, mdl, t = self.sim, self.model, self.tape
        H12 = _exact_strain_blocks(torch.from_numpy(t.q_new), mdl, sim)
        pat = mdl.pattern
        data = pat.scatter_blocks(inertia.mass_blocks(sim.w.numpy())) + t.bdf.weight * pat.scatter_blocks(H12.numpy())
        if self.Hc is not None:
            data = pat.add_sparse(data, self.Hc)
        return pat.matrix(data)

    def friction_history_vjp(self, y: np.ndarray):
        """y^T d r_friction / d(q_n, q_prev) for y (N, 3): (g_qn, g_qprev) or (None, None)."""
        t, c = self.tape, self.model.contact
        if c is None or t.fric is None:
            return None, None
        fp, tcol = t.fric
        y_col = np.asarray(c.mesh.vertices(np.asfortranarray(
            np.concatenate([y, np.zeros((c.K, 3))]) if c.K else y))).reshape(-1)
        hy = self.HD @ y_col
        if t.bdf.order == 1:
            g_qn_col, g_qp = -hy, None
        else:
            g_qn_col, g_qp = -2.0 * hy, c.to_full_grad(0.5 * hy)
        if self.friction_lag == "differentiate":
            V_lag = c.collision_vertices(t.q_n, t.obstacle)
            rest = c.mesh.rest_positions
            J = fp.force_jacobian(tcol, c.mesh, rest, np.asfortranarray(V_lag - rest), self.U, t.pot_lag,
                                  fp.LAGGED_DISPLACEMENTS)
            g_qn_col = g_qn_col - J.T @ y_col  # r_f = -force(x_lag, U)
        return c.to_full_grad(g_qn_col), g_qp


def _exact_strain_blocks(q: torch.Tensor, mdl: Model, sim: Simulator) -> torch.Tensor:
    """Unprojected per-tet strain Hessians (T, 12, 12) (either signature of hessian_blocks)."""
    try:
        return neo_hookean.hessian_blocks(q, mdl.tets_t, mdl.dm_inv, mdl.volumes, sim.mu, sim.lam, sim.a3,
                                          project_psd=False)
    except TypeError:  # the first committed signature: psd_shift=None means exact, returns (H12, J)
        return neo_hookean.hessian_blocks(q, mdl.tets_t, mdl.dm_inv, mdl.volumes, sim.mu, sim.lam, sim.a3,
                                          psd_shift=None)[0]


def _pcg(b: np.ndarray, precond, matvec, rtol: float = CG_RTOL, max_iter: int = CG_MAX_ITERATIONS):
    """Preconditioned CG on the exact H; matvec(p) -> (H p, extra) and the solution's
    extra = sum_k alpha_k extra_k (the fused parameter VJPs) is returned with x.

    Returns (x, extra, iterations, rel_residual_after_one_iteration) or raises
    np.linalg.LinAlgError on negative curvature (H not SPD).
    """
    x = np.zeros_like(b)
    extra = None
    r = b.copy()
    z = precond(r)
    rz0 = rz = float(r @ z)
    if rz0 == 0.0:
        return x, None, 0, 0.0
    p = z.copy()
    first = None
    for k in range(1, max_iter + 1):
        Hp, ex = matvec(p)
        pHp = float(p @ Hp)
        if not (pHp > 0):
            raise np.linalg.LinAlgError(f"CG: non-positive curvature p^T H p = {pHp:.3g}")
        a = rz / pHp
        x += a * p
        extra = [a * e for e in ex] if extra is None else [acc + a * e for acc, e in zip(extra, ex)]
        r -= a * Hp
        z = precond(r)
        rz_new = float(r @ z)
        rel = np.sqrt(max(rz_new, 0.0) / rz0)
        if first is None:
            first = rel
        if rel < rtol:
            return x, extra, k, first
        p = z + (rz_new / rz) * p
        rz = rz_new
    raise np.linalg.LinAlgError(f"CG: no convergence in {max_iter} iterations (relative residual {rel:.3g})")


# ------------------------------------------------------------------------------ the autograd Function
class _Runner:
    """Carries the non-tensor state (time, kappa, obstacles, step count) between steps."""

    def __init__(self, sim: AdjointSimulator, state: State, checkpoint: bool, friction_lag: str):
        self.sim, self.state, self.checkpoint, self.friction_lag = sim, state, checkpoint, friction_lag
        self.forward_stats: list[dict] = []
        self.backward_stats: list[dict] = []
        self.reuse = None
        """checkpoint mode: solve with the last exact factor (a preconditioner for earlier steps)"""
        self._bwd_solver = None

    def bwd_solver(self):
        """The checkpoint-mode solver (symbolic analysis kept; its factor is ``reuse``'s)."""
        if self._bwd_solver is None:
            self._bwd_solver = make_solver(self.sim.opts.linear_solver)
        return self._bwd_solver


def _np(x):
    return None if x is None else x.detach().cpu().numpy().astype(np.float64, copy=True)


class StepFunction(torch.autograd.Function):
    """(q_n, v_n, q_prev, v_prev, E, nu, rho, alpha) -> (q_{n+1}, v_{n+1}) through one Newton step."""

    @staticmethod
    def forward(ctx, runner: _Runner, q_n, v_n, q_prev, v_prev, E, nu, rho, alpha):
        st0 = runner.state
        st = State(st0.t, _np(q_n), _np(v_n), _np(q_prev), _np(v_prev), st0.kappa, st0.obstacle, st0.step)
        t0 = time.perf_counter()
        new, diag, tape = runner.sim.taped_step(st, keep_factor=not runner.checkpoint)
        runner.forward_stats.append(dict(wall_s=time.perf_counter() - t0, newton_iterations=diag["newton_iterations"],
                                         min_distance_m=diag["min_distance_m"], bdf_order=diag["bdf_order"]))
        runner.state = new
        ctx.runner, ctx.tape = runner, tape
        ctx.save_for_backward(q_n, v_n, q_prev, v_prev, E, nu, rho, alpha)
        return torch.from_numpy(new.q.copy()), torch.from_numpy(new.v.copy())

    @staticmethod
    @once_differentiable
    def backward(ctx, gq, gv):
        t0 = time.perf_counter()
        runner, tape = ctx.runner, ctx.tape
        sim, mdl = runner.sim, runner.sim.model
        inputs = ctx.saved_tensors
        bdf, h = tape.bdf, tape.bdf.h
        order2 = bdf.order == 2
        N = mdl.num_vertices
        free = mdl.free_index >= 0
        gq = torch.zeros(N, 3, dtype=torch.float64) if gq is None else gq
        gv = torch.zeros(N, 3, dtype=torch.float64) if gv is None else gv
        # total upstream gradient on q_{n+1}: v_{n+1} = (c_v q_{n+1} - ...) / h
        b = (gq + (bdf.velocity_gain / h) * gv).numpy().reshape(-1)[free]
        pieces = _StepBackward(sim, tape, runner.friction_lag)
        stats = dict(step=tape.step, contact_pairs=0 if tape.col is None else len(tape.col))
        # the torch residual with the inputs that need a gradient as fresh leaves
        need = [ctx.needs_input_grad[1 + i] and x is not None and (order2 or name not in ("q_prev", "v_prev"))
                for i, (name, x) in enumerate(zip(_INPUTS, inputs))]
        with torch.enable_grad():
            q1 = torch.from_numpy(tape.q_new).requires_grad_(True)
            leaves = [None if x is None else x.detach().requires_grad_(nd) for x, nd in zip(inputs, need)]
            qn_, vn_, qp_, vp_, E_, nu_, rho_, al_ = leaves
            r = smooth_residual(mdl, bdf, sim.g, q1, qn_, vn_, qp_ if order2 else None, vp_ if order2 else None,
                                E_, nu_, rho_, al_)
        targets = [q1] + [x for x, nd in zip(leaves, need) if nd]
        # how well the forward converged (the adjoint linearises there) [N]
        res_full = r.detach().numpy() + pieces.contact_gradient()
        stats["residual_N"] = float(np.abs(res_full.reshape(-1)[free]).max())

        def matvec(p):
            y = np.zeros(3 * N)
            y[free] = p
            gs = torch.autograd.grad(r, targets, grad_outputs=torch.from_numpy(y.reshape(N, 3)), retain_graph=True,
                                     allow_unused=True)
            Hp = gs[0].numpy().reshape(-1)[free]
            if pieces.Hc is not None:
                Hp = Hp + pieces.Hc @ p
            return Hp, [torch.zeros_like(t) if g is None else g for t, g in zip(targets[1:], gs[1:])]

        # preconditioner: the forward's factor (default); in checkpoint mode the exact H
        # factorised at a later step while CG still converges fast with it, else a fresh one
        lam = None
        stats["refactor_s"] = 0.0
        if tape.precond is None and runner.reuse is not None:
            try:
                lam, extra, iters, first = _pcg(b, runner.reuse, matvec, max_iter=CHECKPOINT_REUSE_ITERATIONS)
                stats["preconditioner"] = "reused"
            except np.linalg.LinAlgError:
                stats["cg_iterations_discarded"] = CHECKPOINT_REUSE_ITERATIONS
        if lam is None:
            precond = tape.precond
            stats["preconditioner"] = "forward"
            if precond is None:
                tf = time.perf_counter()
                precond, exact = _refactorise(runner, pieces, inputs)
                runner.reuse = precond if exact else None
                stats["preconditioner"] = "refactorised" if exact else "refactorised-projected"
                stats["refactor_s"] = time.perf_counter() - tf
            try:
                lam, extra, iters, first = _pcg(b, precond, matvec)
            except np.linalg.LinAlgError as exc:
                lam, extra, iters, first = _gmres(b, precond, matvec, exc)
        if not np.isfinite(lam).all():
            raise SimulationError(f"adjoint step {tape.step}: the adjoint solution is not finite")
        stats.update(cg_iterations=iters, projected_rel_residual=first)
        # -lambda^T dr/dy = -(sum_k alpha_k p_k^T dr/dy)
        if extra is None:
            extra = [torch.zeros_like(t) for t in targets[1:]]
        res_grads = iter(extra)
        y = np.zeros(3 * N)
        y[free] = -lam
        fq_n, fq_prev = pieces.friction_history_vjp(y.reshape(N, 3))
        gv_np = gv.numpy()
        out = []
        for i, (name, x) in enumerate(zip(_INPUTS, inputs)):
            if x is None or not ctx.needs_input_grad[1 + i]:
                out.append(None)
                continue
            g = -next(res_grads) if need[i] else torch.zeros_like(x)
            if name == "q_n":
                g = g + torch.from_numpy((-1.0 / h if bdf.order == 1 else -2.0 / h) * gv_np)
                if fq_n is not None:
                    g = g + torch.from_numpy(fq_n)
            elif name == "q_prev" and order2:
                g = g + torch.from_numpy((0.5 / h) * gv_np)
                if fq_prev is not None:
                    g = g + torch.from_numpy(fq_prev)
            if not bool(torch.isfinite(g).all()):
                raise SimulationError(f"adjoint step {tape.step}: the gradient w.r.t. {name} is not finite")
            out.append(g)
        stats["wall_s"] = time.perf_counter() - t0
        runner.backward_stats.append(stats)
        return (None, *out)


_INPUTS = ("q_n", "v_n", "q_prev", "v_prev", "E", "nu", "rho", "alpha")


def _refactorise(runner: _Runner, pieces: _StepBackward, inputs):
    """Checkpoint mode: factorise the exact H at q_{n+1} (or, should it not be SPD, the
    forward's projected matrix); returns (its solve, whether it is the exact H)."""
    sim, mdl, tape = runner.sim, runner.sim.model, pieces.tape
    solver = runner.bwd_solver()
    try:
        solver.factorize(pieces.exact_matrix(), mdl.pattern.version)
        return solver.solve, True
    except Exception:
        v_n, v_prev = _np(inputs[1]), _np(inputs[3])
        ctxd = dict(q_tilde=tape.bdf.predictor(tape.q_n, v_n, tape.q_prev, v_prev), q_n=tape.q_n,
                    q_prev=tape.q_prev, bdf=tape.bdf, pot=tape.pot, fric=tape.fric, obstacle=tape.obstacle)
        _, data = Simulator._grad_hess(sim, tape.q_new, ctxd, tape.col, tape.V, {k: 0.0 for k in _PHASES})
        solver.factorize(mdl.pattern.matrix(data), mdl.pattern.version)
        return solver.solve, False


_PHASES = ("assembly", "factorization", "solve", "contact", "ccd", "line_search", "other")


def _gmres(b, precond, matvec, why):
    """Fallback when the exact H is not SPD at the solution (degenerate minimum)."""
    from scipy.sparse.linalg import LinearOperator, gmres

    n = len(b)
    A = LinearOperator((n, n), matvec=lambda p: matvec(p)[0], dtype=np.float64)
    M = LinearOperator((n, n), matvec=precond, dtype=np.float64)
    x, info = gmres(A, b, M=M, rtol=CG_RTOL, atol=0.0, restart=50, maxiter=20)
    if info != 0:
        raise SimulationError(f"adjoint: CG failed ({why}) and GMRES did not converge (info {info})")
    _, extra = matvec(x)
    return x, extra, -1, float("nan")


# ------------------------------------------------------------------------------ public entry points
def differentiable_step(sim: AdjointSimulator, state: State, q_n, v_n, q_prev, v_prev, material: Material, *,
                        friction_lag: str = "differentiate", checkpoint: bool = False):
    """One step (q_{n+1}, v_{n+1}) as a torch function of q_n, v_n, q_prev, v_prev (N, 3)
    [m], [m/s] (q_prev, v_prev None for a BDF-1 step) and the material tensors (T,).

    ``state`` supplies what is not differentiated: time, barrier stiffness carried from the
    previous step, obstacle positions, step index (it is not modified). ``sim``'s own
    material must equal ``material``'s values (the forward solves with it).
    """
    if friction_lag not in FRICTION_LAG_MODES:
        raise ValueError(f"friction_lag: {friction_lag!r} is not one of {FRICTION_LAG_MODES}")
    if not isinstance(sim, AdjointSimulator):
        raise ValueError(f"sim: expected an AdjointSimulator, got {type(sim).__name__}")
    for key in ("E", "nu", "rho", "alpha"):
        if not torch.equal(getattr(sim.material, key).detach(), getattr(material, key).detach()):
            raise ValueError(f"material.{key}: differs from the simulator's material (the forward solves with it)")
    if sim.opts.impact_substeps > 1:
        raise ValueError(f"SimOptions.impact_substeps: {sim.opts.impact_substeps} needs differentiable_rollout"
                         " (a single taped step is one h); use 1 here")
    runner = _Runner(sim, state.copy(), checkpoint, friction_lag)
    return StepFunction.apply(runner, q_n, v_n, q_prev, v_prev, material.E, material.nu, material.rho,
                              material.alpha)


# ------------------------------------------------------------------------------ rollout
def _as_state_tensor(x, name: str, N: int) -> torch.Tensor:
    if not isinstance(x, torch.Tensor):
        x = torch.as_tensor(np.asarray(x, np.float64))
    if x.dtype != torch.float64:
        raise ValueError(f"{name}: expected a float64 tensor, got {x.dtype}")
    if tuple(x.shape) != (N, 3):
        raise ValueError(f"{name}: expected shape ({N}, 3), got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name}: contains NaN or Inf (allowed: finite values)")
    return x


def differentiable_rollout(sim_or_model, material: Material | None = None, steps: int = 1, *, q0=None, v0=None,
                           checkpoint: bool = False, friction_lag: str = "differentiate",
                           record: dict | None = None):
    """Simulate ``steps`` steps as a torch graph: returns (qs, vs), lists of steps + 1
    tensors (N, 3) [m], [m/s] (index 0: the initial state).

    sim_or_model: a ``Model`` or a ``Simulator`` (its model, and its material when
    ``material`` is None). material: per-tet E, nu, rho, alpha tensors (T,), float64; the
    ones that require grad receive gradients. q0, v0: initial positions [m] and
    velocities [m/s] (N, 3) (default: the model's); pass leaf tensors with
    requires_grad=True to differentiate with respect to them. checkpoint: keep only
    states (and per-step contact sets), refactorise each step in backward.
    friction_lag: "differentiate" (default) or "frozen" (module docstring). record: a
    dict that receives "forward" (wall_s, newton_iterations) and "backward" per-step
    statistics lists, the latter in backward order: cg_iterations, projected_rel_residual
    (sqrt(r^T P^-1 r / g^T P^-1 g) after one CG step: 0 where the preconditioner is the
    exact H), residual_N (largest residual force left by the forward [N]), contact_pairs,
    preconditioner ("forward", "reused", "refactorised"), refactor_s, wall_s.
    """
    if friction_lag not in FRICTION_LAG_MODES:
        raise ValueError(f"friction_lag: {friction_lag!r} is not one of {FRICTION_LAG_MODES}")
    if not (isinstance(steps, int) and steps >= 0):
        raise ValueError(f"steps: expected an integer >= 0, got {steps!r}")
    if isinstance(sim_or_model, Simulator):
        model = sim_or_model.model
        material = material if material is not None else sim_or_model.material
    elif isinstance(sim_or_model, Model):
        model = sim_or_model
    else:
        raise ValueError(f"sim_or_model: expected a Model or a Simulator, got {type(sim_or_model).__name__}")
    if material is None:
        raise ValueError("material: required when a Model is given")
    for key in ("E", "nu", "rho", "alpha"):
        x = getattr(material, key)
        if not isinstance(x, torch.Tensor) or x.dtype != torch.float64:
            raise ValueError(f"material.{key}: expected a float64 torch tensor of shape ({model.num_tets},)")
    material.validate(model.num_tets)
    sim = AdjointSimulator(model, Material(*(getattr(material, k).detach() for k in ("E", "nu", "rho", "alpha"))))
    st = sim.initial_state()
    N = model.num_vertices
    q = _as_state_tensor(q0, "q0", N) if q0 is not None else torch.from_numpy(st.q.copy())
    v = _as_state_tensor(v0, "v0", N) if v0 is not None else torch.from_numpy(st.v.copy())
    st.q, st.v = _np(q), _np(v)
    runner = _Runner(sim, st, checkpoint, friction_lag)
    if record is not None:
        record["forward"] = runner.forward_stats
        record["backward"] = runner.backward_stats
    qs, vs = [q], [v]
    q_prev = v_prev = None
    opts = model.options
    order2 = opts.bdf_order == 2
    mat = (material.E, material.nu, material.rho, material.alpha)
    n_sub = int(opts.impact_substeps) if model.contact is not None else 1
    if n_sub > 1:  # taped steps are plain steps; the impact test and the sub-steps are done here
        plain = dataclasses.replace(opts, impact_substeps=1)
        sub_opts = dataclasses.replace(opts, h=opts.h / n_sub, impact_substeps=1, contact_window=False)
        sim.opts = plain
    for _ in range(steps):
        st0 = runner.state
        hist = (q_prev, v_prev) if order2 else (None, None)
        before = None
        if n_sub > 1 and sim._continues_impact(st0):
            impact = True  # the impact's contact goes on: sub-stepped without a trial step
        else:
            st0 = dataclasses.replace(st0, impact_steps=0)
            before = sim._touching(st0.q, st0.obstacle) if n_sub > 1 else None
            try:
                q1, v1 = StepFunction.apply(runner, q, v, *hist, *mat)
                impact = n_sub > 1 and sim._contact_began(before, runner.state,
                                                          runner.forward_stats[-1]["min_distance_m"])
            except SimulationError as exc:
                # as Simulator.step (runner.state is still st0)
                if n_sub == 1 or not sim._failed_step_is_impact(before, exc):
                    raise
                impact = True
        if impact:
            # contact began inside this step: redo it in n_sub sub-steps from a BDF restart,
            # each taped with its own h (the discarded step gets no gradient)
            sim.opts = plain
            runner.state = sim._substep_start(st0, sub_opts.h, before)
            sim.opts = sub_opts
            try:
                sq, sv, sqp, svp = q, v, None, None
                for _k in range(n_sub):
                    sh = (sqp, svp) if order2 else (None, None)
                    s1, w1 = StepFunction.apply(runner, sq, sv, *sh, *mat)
                    sqp, svp, sq, sv = sq, sv, s1, w1
            finally:
                sim.opts = plain
            runner.state = sim._state_after_substeps(st0, runner.state, int(runner.forward_stats[-1]["bdf_order"]),
                                                     opts.h, sub_opts.h)
            q1, v1 = sq, sv
            q_prev = v_prev = None  # the next step restarts BDF (as Simulator.step does)
            q = q1
            v = v1
        else:
            q_prev, v_prev, q, v = q, v, q1, v1
        qs.append(q)
        vs.append(v)
    if n_sub > 1:
        sim.opts = opts
    return qs, vs
