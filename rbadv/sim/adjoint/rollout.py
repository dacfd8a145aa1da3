"""Adjoint gradients through the simulator (DESIGN §5).

The forward runs the stepping plan (``stepping.StepPlan.advance(record=True)``); every
accepted internal step leaves a ``tape.StepTape``, and ``TapedStep`` replays it as a
``torch.autograd.Function`` of (q_n, v_n, q_{n-1}, v_{n-1}, E, nu, rho, alpha, viscosity, q_lag), so a
rollout is an ordinary torch graph and the adjoint differentiates exactly the steps the
forward took. Its backward takes dL/dq_{n+1} and dL/dv_{n+1}, forms g = dL/dq +
(a0 / h) dL/dv (v_{n+1} is the BDF combination of q_{n+1} and the history), solves
H lambda = g over the free DOFs with H the exact Hessian at the converged q_{n+1}
(``rbadv.sim.adjoint.backward``), and gives every input y the gradient -lambda^T dr/dy.

With ``step_control="differentiate"`` the internal step sizes are functions of the rollout too
(``step_control.StepSizes`` evaluates the plan's ``ControlTrace`` on the graph, and each taped
step takes h and h_prev as inputs), so the gradient is the adaptive forward's. Held constant (not
differentiated), so the gradient is that of the discretisation taken:
- with ``"frozen"`` (the default here), the step sizes and orders the plan chose
  (``record["schedule"]`` replays them: a forward with the same schedule is the function the
  gradient belongs to);
- each step's barrier stiffness (the adaptive policy picks it from the state and the
  masses; with a fixed ``SimOptions.kappa`` nothing is lost);
- with ``friction_lag="frozen"``, the lagged friction data (normal forces, tangent bases);
  the default ``"differentiate"`` differentiates them through ipctk's friction-force
  Jacobian with respect to the lagged positions. When contact begins inside a step the
  friction is lagged at that step's frictionless solution, itself a taped step.
- Pinned (Dirichlet) DOFs and kinematic obstacles follow prescribed motions.

Memory: by default each step keeps the last factorisation as its CG preconditioner (one copy
per factorisation, shared by the steps that solved with it: ``Simulator._factor_snapshot``).
``checkpoint=True`` keeps only states and contact sets; backward then factorises the exact
Hessian of a step and keeps using that factor for earlier steps while CG converges within
CHECKPOINT_REUSE_ITERATIONS, refactorising when it does not.
"""
from __future__ import annotations

import time

import numpy as np
import torch
from torch.autograd.function import once_differentiable

from rbadv.runtime.errors import SimulationError
from rbadv.sim.adjoint.backward import StepBackward, smooth_residual, smooth_residual_vjp
from rbadv.sim.adjoint.step_control import StepSizes
from rbadv.sim.forward.control_trace import ControlTrace
from rbadv.sim.krylov import gmres, pcg
from rbadv.sim.linear import make_solver
from rbadv.sim.model import Model
from rbadv.sim.simulator import Material, Simulator
from rbadv.sim.state import State
from rbadv.sim.state import StepTape

FRICTION_LAG_MODES = ("differentiate", "frozen")
CHECKPOINT_REUSE_ITERATIONS = 15
"""checkpoint mode: CG iterations allowed with a later step's factor before refactorising"""

_StepBackward = StepBackward
_pcg, _gmres = pcg, gmres
__all__ = ["AdjointSimulator", "TapedStep", "differentiable_rollout", "differentiable_step", "smooth_residual"]


class AdjointSimulator(Simulator):
    """The simulator with ``taped_step``: one internal step of h and its tape."""

    def taped_step(self, st: State, *, keep_factor: bool = True) -> tuple[State, dict, StepTape]:
        r = self.solve_step(st, self.opts.h, record=True, keep_factor=keep_factor)
        return r.state, r.diagnostics, r.tape


class _Runner:
    """What the backward passes share: the simulator, the mode, statistics, the reused factor."""

    def __init__(self, sim: Simulator, checkpoint: bool, friction_lag: str):
        self.sim, self.checkpoint, self.friction_lag = sim, checkpoint, friction_lag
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


_INPUTS = ("q_n", "v_n", "q_prev", "v_prev", "E", "nu", "rho", "alpha", "viscosity", "q_lag", "h", "h_prev")
_SIZES = ("h", "h_prev")
STEP_CONTROL_MODES = ("frozen", "differentiate")


class TapedStep(torch.autograd.Function):
    """(q_n, v_n, q_prev, v_prev, E, nu, rho, alpha, viscosity, q_lag) -> (q_{n+1}, v_{n+1}) of a taped step.

    The forward returns the tape's solution (the inputs must hold the values the step was
    solved from); viscosity is None for an undamped material; q_lag is None unless the
    friction was lagged at another taped step's output."""

    @staticmethod
    def forward(ctx, runner: _Runner, tape: StepTape, q_n, v_n, q_prev, v_prev, E, nu, rho, alpha, viscosity, q_lag,
                h=None, h_prev=None):
        if not np.array_equal(_np(q_n), tape.q_n) or not np.array_equal(_np(v_n), tape.v_n):
            raise SimulationError("adjoint: a taped step was given another state than the one it was solved from")
        ctx.runner, ctx.tape = runner, tape
        ctx.save_for_backward(q_n, v_n, q_prev, v_prev, E, nu, rho, alpha, viscosity, q_lag, h, h_prev)
        return torch.from_numpy(tape.q_new.copy()), torch.from_numpy(tape.v_new.copy())

    @staticmethod
    @once_differentiable
    def backward(ctx, gq, gv):
        t0 = time.perf_counter()
        runner, tape = ctx.runner, ctx.tape
        sim, mdl = runner.sim, runner.sim.model
        inputs = ctx.saved_tensors
        bdf, h = tape.bdf, tape.bdf.h
        a0, a1, a2 = bdf.coefficients
        order2 = bdf.order == 2
        N = mdl.num_vertices
        free = mdl.free_index >= 0
        gq = torch.zeros(N, 3, dtype=torch.float64) if gq is None else gq
        gv = torch.zeros(N, 3, dtype=torch.float64) if gv is None else gv
        # total upstream gradient on q_{n+1}: v_{n+1} = (a0 q_{n+1} - a1 q_n + a2 q_prev) / h
        b = (gq + (a0 / h) * gv).numpy().reshape(-1)[free]
        pieces = StepBackward(sim, tape, runner.friction_lag)
        stats = dict(t=tape.t, h=h, contact_pairs=0 if tape.col is None else len(tape.col))
        need = [ctx.needs_input_grad[2 + i] and x is not None and name not in ("q_lag", *_SIZES) and
                (order2 or name not in ("q_prev", "v_prev")) for i, (name, x) in enumerate(zip(_INPUTS, inputs))]
        pot = sim.potential
        hist = (tape.q_prev, tape.v_prev) if order2 else (None, None)
        r = pot.smooth_gradient(tape.q_new, bdf.predictor(tape.q_n, tape.v_n, *hist), tape.q_n, bdf.weight,
                                pot.damping_history(bdf, tape.q_n, tape.q_prev))
        res_full = r + pieces.contact_gradient()  # how well the forward converged [kg m]
        stats["residual_N"] = float(np.abs(res_full.reshape(-1)[free]).max()) / bdf.weight

        H = pieces.exact_matrix()

        def matvec(p):
            return H @ p, []

        lam, stats["refactor_s"] = None, 0.0
        if tape.precond is None and runner.reuse is not None:
            try:
                lam, _, iters, first = pcg(b, runner.reuse, matvec, max_iter=CHECKPOINT_REUSE_ITERATIONS)
                stats["preconditioner"] = "reused"
            except np.linalg.LinAlgError:
                stats["cg_iterations_discarded"] = CHECKPOINT_REUSE_ITERATIONS
        if lam is None:
            precond = tape.precond
            stats["preconditioner"] = "forward"
            if precond is None:
                tf = time.perf_counter()
                precond, exact = _refactorise(runner, pieces, inputs, H)
                runner.reuse = precond if exact else None
                stats["preconditioner"] = "refactorised" if exact else "refactorised-projected"
                stats["refactor_s"] = time.perf_counter() - tf
            try:
                lam, _, iters, first = pcg(b, precond, matvec)
            except np.linalg.LinAlgError as exc:
                lam, _, iters, first = gmres(b, precond, matvec, exc)
        if not np.isfinite(lam).all():
            raise SimulationError(f"adjoint step at t = {tape.t:.4g} s: the adjoint solution is not finite")
        stats.update(cg_iterations=iters, projected_rel_residual=first)
        lam_full = np.zeros((N, 3))
        lam_full.reshape(-1)[free] = lam
        wanted = {n: nd for n, nd in zip(_INPUTS, need) if nd}
        vjp = smooth_residual_vjp(mdl, pot, bdf, tape.q_new, tape.q_n, tape.v_n, *hist, inputs[4:9], lam_full, wanted)
        f_qn, f_qp, f_lag = pieces.friction_vjp(-lam_full)
        d_qn, d_qp = pieces.contact_damping_vjp(-lam_full)
        f_qn, f_qp = _plus(f_qn, d_qn), _plus(f_qp, d_qp)
        if f_lag is not None and tape.lag_tape is None:  # lagged at q_n
            f_qn, f_lag = _plus(f_qn, f_lag), None
        gv_np = gv.numpy()
        direct = dict(q_n=(-a1 / h) * gv_np, q_prev=(a2 / h) * gv_np if order2 else None)
        extra_np = dict(q_n=f_qn, q_prev=f_qp, q_lag=f_lag)
        if any(ctx.needs_input_grad[2 + _INPUTS.index(n)] and inputs[_INPUTS.index(n)] is not None for n in _SIZES):
            g_h, g_hp = pieces.step_size_vjp(lam_full, gv_np, r)  # the step controller's sizes
            extra_np.update(h=np.asarray(g_h), h_prev=None if g_hp is None else np.asarray(g_hp))
        out = []
        for i, (name, x) in enumerate(zip(_INPUTS, inputs)):
            if x is None or not ctx.needs_input_grad[2 + i]:
                out.append(None)
                continue
            g = torch.zeros_like(x)
            if need[i]:  # -lambda^T dr/dy of the smooth residual
                v = vjp[name]
                g = -(v if isinstance(v, torch.Tensor) else torch.from_numpy(v))
            for add in (direct.get(name), extra_np.get(name)):
                if add is not None:
                    g = g + torch.from_numpy(add)
            if not bool(torch.isfinite(g).all()):
                raise SimulationError(f"adjoint step at t = {tape.t:.4g} s: the gradient w.r.t. {name} is not finite")
            out.append(g)
        stats["wall_s"] = time.perf_counter() - t0
        runner.backward_stats.append(stats)
        return (None, None, *out)


def _plus(a, b):
    """a + b for optional arrays (None: nothing)."""
    return b if a is None else (a if b is None else a + b)


def _refactorise(runner: _Runner, pieces: StepBackward, inputs, H):
    """Checkpoint mode: factorise the exact H at q_{n+1} (or, should it not be SPD, the
    forward's projected matrix); returns (its solve, whether it is the exact H)."""
    mdl = runner.sim.model
    solver = runner.bwd_solver()
    try:
        solver.factorize(H, mdl.pattern.version)
        return solver.solve, True
    except Exception:
        solver.factorize(pieces.projected_matrix(_np(inputs[1]), _np(inputs[3])), mdl.pattern.version)
        return solver.solve, False


def _apply(runner: _Runner, tape: StepTape, q, v, q_prev, v_prev, mat, sizes=(None, None)):
    """The taped step as graph nodes (its friction-lag step first, when it has one). sizes: the
    step's h and h_prev as tensors (``step_control``) or None (held)."""
    hist = (q_prev, v_prev) if tape.bdf.order == 2 else (None, None)
    hs = (sizes[0], sizes[1] if tape.bdf.order == 2 else None)
    lag = None
    if tape.lag_tape is not None:
        lag, _ = TapedStep.apply(runner, tape.lag_tape, q, v, *hist, *mat, None, *hs)
    return TapedStep.apply(runner, tape, q, v, *hist, *mat, lag, *hs)


# ------------------------------------------------------------------------------ public entry points
def differentiable_step(sim: Simulator, state: State, q_n, v_n, q_prev, v_prev, material: Material, *,
                        friction_lag: str = "differentiate", checkpoint: bool = False):
    """One internal step of h (``SimOptions.h``, no adaptivity) as a torch function of q_n,
    v_n, q_prev, v_prev (N, 3) [m], [m/s] (q_prev, v_prev None for a BDF-1 step) and the
    material tensors (T,). ``state`` supplies what is not differentiated (time, kappa,
    obstacle positions, the previous step size); ``sim``'s material must equal ``material``'s."""
    if friction_lag not in FRICTION_LAG_MODES:
        raise ValueError(f"friction_lag: {friction_lag!r} is not one of {FRICTION_LAG_MODES}")
    if not isinstance(sim, Simulator):
        raise ValueError(f"sim: expected a Simulator, got {type(sim).__name__}")
    for key, a, b in zip(("E", "nu", "rho", "alpha", "viscosity"), sim.material.tensors(), material.tensors()):
        if not torch.equal(a.detach(), b.detach()):
            raise ValueError(f"material.{key}: differs from the simulator's material (the forward solves with it)")
    st = state.copy()
    st.q, st.v = _np(q_n), _np(v_n)
    st.q_prev, st.v_prev = _np(q_prev), _np(v_prev)
    if st.q_prev is not None and st.h_prev is None:
        st.h_prev = sim.opts.h
    r = sim.solve_step(st, sim.opts.h, record=True, keep_factor=not checkpoint)
    runner = _Runner(sim, checkpoint, friction_lag)
    mat = (material.E, material.nu, material.rho, material.alpha, material.viscosity)
    return _apply(runner, r.tape, q_n, v_n, q_prev, v_prev, mat)


def prescribed_motion_terms(model: Model) -> list[str]:
    """The model's terms whose prescribed motion a step's end time moves (Dirichlet handles,
    kinematic obstacles): with any, the step sizes cannot be differentiated."""
    return [t for t in model.active_terms if t in ("dirichlet", "kinematic_obstacles")]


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
                           record: dict | None = None, schedule: list | None = None, step_control: str = "frozen"):
    """Simulate ``steps`` output steps as a torch graph: returns (qs, vs), lists of steps + 1
    tensors (N, 3) [m], [m/s] on the h grid (index 0: the initial state).

    sim_or_model: a ``Model`` or a ``Simulator`` (its model, and its material when
    ``material`` is None). material: per-tet E, nu, rho, alpha tensors (T,), float64; the
    ones that require grad receive gradients. q0, v0: initial positions [m] and velocities
    [m/s] (N, 3) (default: the model's); leaf tensors with requires_grad=True are
    differentiated too. checkpoint: keep only states (and per-step contact sets),
    refactorise in backward. friction_lag: "differentiate" (default) or "frozen".
    schedule: the internal step sizes per output step to replay (``record["schedule"]`` of an
    earlier run; None: the plan chooses). record: a dict that receives "schedule", "forward"
    (per internal step: h, wall_s, newton_iterations, factorizations, cg_iterations (Newton's
    lagged-factor CG), min_distance_m) and "backward" per-step
    statistics in backward order: cg_iterations, projected_rel_residual, residual_N (largest
    residual force left by the forward [N]), contact_pairs, preconditioner, refactor_s, wall_s.
    step_control: "frozen" (default) holds the internal step sizes the plan chose, so the
    gradient is that of the discretisation taken (a replayed schedule's); "differentiate"
    follows the step controller too: each size is a function of the earlier steps' error
    estimates (``step_control.StepSizes``), so the gradient is the adaptive forward's (not with
    a replayed schedule, Dirichlet handles or kinematic obstacles, whose prescribed motion the
    step's end time would move).
    """
    if friction_lag not in FRICTION_LAG_MODES:
        raise ValueError(f"friction_lag: {friction_lag!r} is not one of {FRICTION_LAG_MODES}")
    if step_control not in STEP_CONTROL_MODES:
        raise ValueError(f"step_control: {step_control!r} is not one of {STEP_CONTROL_MODES}")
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
    for key in ("E", "nu", "rho", "alpha", "viscosity"):
        x = getattr(material, key)
        if key == "viscosity" and x is None:
            continue
        if not isinstance(x, torch.Tensor) or x.dtype != torch.float64:
            raise ValueError(f"material.{key}: expected a float64 torch tensor of shape ({model.num_tets},)")
    material.validate(model.num_tets)
    if schedule is not None and len(schedule) < steps:
        raise ValueError(f"schedule: {len(schedule)} output steps given, {steps} needed")
    if step_control == "differentiate":
        moving = prescribed_motion_terms(model)
        if schedule is not None or moving:
            why = "a replayed schedule" if schedule is not None else f"the model's {moving[0]} term"
            raise ValueError(f"step_control: 'differentiate' is not available with {why} (allowed: 'frozen')")
    sim = Simulator(model, material.detached())
    st = sim.initial_state()
    N = model.num_vertices
    q = _as_state_tensor(q0, "q0", N) if q0 is not None else torch.from_numpy(st.q.copy())
    v = _as_state_tensor(v0, "v0", N) if v0 is not None else torch.from_numpy(st.v.copy())
    st.q, st.v = _np(q), _np(v)
    runner = _Runner(sim, checkpoint, friction_lag)
    plan_schedule = []
    if record is not None:
        record["forward"] = runner.forward_stats
        record["backward"] = runner.backward_stats
        record["schedule"] = plan_schedule
    qs, vs = [q], [v]
    q_prev = v_prev = None
    mat = (material.E, material.nu, material.rho, material.alpha, material.viscosity)
    trace = sizes = None
    if step_control == "differentiate":
        trace = ControlTrace()
        sizes = StepSizes(sim, trace, material, st.t)
    for k in range(steps):
        iv = sim.plan.advance(st, record=True, keep_factor=not checkpoint,
                              schedule=None if schedule is None else schedule[k], trace=trace)
        plan_schedule.append([r.diagnostics["h"] for r in iv.steps])
        for r in iv.steps:
            hs = (None, None)
            if sizes is not None:
                for i, a in sizes.attempts():  # rejected attempts from this state whose errors set sizes
                    hr = (sizes.attempt_size(i), sizes.h[-1] if sizes.h else None)
                    q_r, v_r = _apply(runner, a["tape"], q, v, q_prev, v_prev, mat, hr)
                    sizes.attempt_done(i, q, v, q_r, v_r)
                h_t = sizes.size(r.diagnostics["h"])
                hs = (h_t, sizes.h[-2] if len(sizes.h) > 1 else None)
            q1, v1 = _apply(runner, r.tape, q, v, q_prev, v_prev, mat, hs)
            if sizes is not None:
                sizes.after(q, v, q1, v1, r.state.t)
            q_prev, v_prev, q, v = q, v, q1, v1
            d = r.diagnostics
            runner.forward_stats.append(dict(h=d["h"], wall_s=d["wall_s"], newton_iterations=d["newton_iterations"],
                                             factorizations=d.get("factorizations", 0),
                                             cg_iterations=d.get("cg_iterations", 0), min_distance_m=d["min_distance_m"], bdf_order=d["bdf_order"]))
        st = iv.state
        qs.append(q)
        vs.append(v)
    return qs, vs
