"""The stepping plan: the internal steps that make up one output step h.

A stiff body's contact lasts far less than the output step (DESIGN §2b), so with
``SimOptions.adaptive`` the plan resolves it with shorter internal steps, all of them
variable-step BDF-2 (no restarts), and lands every output sample on the h grid:

- **Error control.** After each internal step the plan estimates its local error from what
  contact changes: each body's mean external wrench over the step (force dP/dt and torque
  dL/dt about its centre of mass: internal forces cancel, so free flight, spin and the body's
  own vibrations do not count) against its linear extrapolation from the two steps before
  (gravity before any; a body on Dirichlet handles only while it touches something). The
  error, h |dF| / m and h |dtau| R / I in velocity units, must stay
  below ``step_tol`` times the scene's speed scale; the step is otherwise redone shorter. The
  next step is h (tol / err)^(1/3) (the error is O(h^3)), at most twice the last (BDF-2's
  zero-stability), at most h.
- **Approach limit.** Before a body that touches nothing reaches contact, a step whose rigid
  predictor would reach it is shortened to close at most half the gap (``Simulator._check_approach``),
  so the impact starts from a step the error control can resolve.
- **Retries.** A step whose Newton solve fails is retried with half the step, down to
  ``SimOptions.min_step``, then the plan grows the step back.

The forward (``Simulator.step``) and the adjoint (``adjoint.differentiable_rollout``) both
consume ``StepPlan.advance``; with ``record`` every accepted internal step carries its tape.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rbadv.runtime.errors import SimulationError
from rbadv.sim.integrator import MAX_RATIO
from rbadv.sim.forward.control_trace import ControlTrace, ErrorTerm, scaled
from rbadv.sim.forward.rigid_window import rigid_step
from rbadv.sim.state import State

SHRINK_MIN = 0.1
"""smallest factor a rejected step is shortened by in one go"""
SAFETY = 0.9
"""the controller's safety factor on (tol / err)^(1/3)"""


def _floored(node, h: float, h_try: float, floor: float):
    """The node of h_try = max(h c, floor): h's scaled, or the floor's constant."""
    return ("const", h_try) if node is not None and h_try == floor else scaled(node, h_try / h)


@dataclass
class Interval:
    """One output step: the state on the h grid, merged diagnostics, the accepted internal steps."""

    state: State
    diagnostics: dict
    steps: list = field(default_factory=list)
    """``StepResult`` per accepted internal step (their tapes when recorded)"""


class StepPlan:
    def __init__(self, sim):
        self.sim = sim
        mdl = sim.model
        self.ranges = list(mdl.body_vertex_ranges)
        self.speed_scale = self._speed_scale()
        ids = mdl.pinned
        self.handled = {k for k, (s, e) in enumerate(self.ranges) if ((ids >= s) & (ids < e)).any()}
        """bodies with Dirichlet handles: their error counts only while they touch something"""

    def _speed_scale(self) -> float:
        """[m/s] the scene's speed: the fastest vertex at t = 0, at least the speed of a fall from
        the scene's size sqrt(|g| L) with gravity (L the bounding-box diagonal), at least L / (100 h)."""
        mdl, o = self.sim.model, self.sim.opts
        v0 = float(np.linalg.norm(mdl.initial_velocity, axis=1).max()) if mdl.num_vertices else 0.0
        L = mdl.bbox_diagonal
        g = 0.0 if o.gravity is None else float(np.linalg.norm(o.gravity))
        return max(v0, math.sqrt(g * L), L / (100.0 * o.h))

    # ---------------------------------------------------------------- error estimate
    def wrenches(self, q0, v0, q1, v1, h) -> np.ndarray:
        """(B, 6): each body's mean external force [N] and torque about its centre of mass [N m]
        over a step of h, (P1 - P0) / h and (L1 - L0) / h (lumped masses)."""
        m = self.sim.lumped.numpy()
        out = np.zeros((len(self.ranges), 6))
        for k, (s, e) in enumerate(self.ranges):
            w = m[s:e, None]
            P = []
            for q, v in ((q0, v0), (q1, v1)):
                c = (w * q[s:e]).sum(0) / w.sum()
                P.append(np.concatenate([(w * v[s:e]).sum(0), (w * np.cross(q[s:e] - c, v[s:e])).sum(0)]))
            out[k] = (P[1] - P[0]) / h
        return out

    def _predicted(self, st: State, t_mid: float) -> np.ndarray:
        hist = st.wrenches
        if len(hist) >= 2:
            (ta, Wa), (tb, Wb) = hist[-2], hist[-1]
            return Wb + (Wb - Wa) * (t_mid - tb) / (tb - ta)
        if len(hist) == 1:
            return hist[0][1]
        W = np.zeros((len(self.ranges), 6))
        if self.sim.g is not None:
            m = self.sim.lumped.numpy()
            for k, (s, e) in enumerate(self.ranges):
                W[k, :3] = m[s:e].sum() * self.sim.g.numpy()
        return W

    def error(self, st: State, new: State, h: float, touching: set | None = None) -> tuple[float, np.ndarray]:
        """(err, W): the step's estimated local error over the tolerance (accept when <= 1) and
        its mean wrench per body. ``touching``: the contact pairs at ``st`` where already known."""
        return self.error_term(st, new, h, touching)[:2]

    def error_term(self, st: State, new: State, h: float, touching: set | None = None):
        """(err, W, body, kind): ``error``, and which body's force or torque term decided it
        (body None: no term, err 0)."""
        W = self.wrenches(st.q, st.v, new.q, new.v, h)
        dW = W - self._predicted(st, st.t + 0.5 * h)
        m = self.sim.lumped.numpy()
        e, which = 0.0, (None, None)
        free = self._untouched_handled(st, new, touching)
        for k, (s, t) in enumerate(self.ranges):
            if k in free:
                continue
            w = m[s:t]
            x = st.q[s:t]
            c = w @ x / w.sum()
            r2 = ((x - c) ** 2).sum(1)
            inertia = 2.0 / 3.0 * float(w @ r2)  # trace(I) / 3
            R = math.sqrt(float(r2.max()))
            for kind, term in (("force", h * float(np.linalg.norm(dW[k, :3])) / w.sum()),
                               ("torque", h * float(np.linalg.norm(dW[k, 3:])) * R / max(inertia, 1e-300))):
                if term > e:
                    e, which = term, (k, kind)
        return e / (self.sim.opts.step_tol * self.speed_scale), W, *which

    def _untouched_handled(self, st: State, new: State, touching: set | None = None) -> set:
        """Handled bodies that touch nothing at the step's start and end. A handle's reaction to
        the body's own vibration is an external wrench, but no more a contact to resolve than a
        free body's vibration is (which the wrench does not see): without this, a swung bat
        ringing after the ball has left kept its steps at 1e-5 s (docs/speed-accuracy.md#rejected-steps)."""
        if not self.handled:
            return set()
        col = self.sim.collisions
        start = col.touching(st.q, st.obstacle) if touching is None else touching
        busy = {b for pair in (*start, *col.touching(new.q, new.obstacle)) for b in pair if b >= 0}
        return self.handled - busy

    # ---------------------------------------------------------------- the plan
    def _next_h(self, h_try: float, remaining: float, h_prev: float | None, nodes=None):
        """The next internal step: h_try, capped by BDF-2's step ratio, split so that the output
        sample is reached without a sliver (the remainder is taken whole or in two halves).
        nodes: (h_try's, h_prev's, remaining's) ``control_trace`` nodes: returns (h, its node)."""
        node = None if nodes is None else nodes[0]
        h = h_try
        if h_prev is not None and MAX_RATIO * h_prev < h_try:
            h = MAX_RATIO * h_prev
            node = None if nodes is None else scaled(nodes[1], MAX_RATIO)
        if remaining <= h * (1.0 + 1e-9):
            h, node = remaining, None if nodes is None else nodes[2]
        elif remaining < 2.0 * h:
            h, node = 0.5 * remaining, None if nodes is None else ("half", nodes[2])
        return h if nodes is None else (h, node)

    def advance(self, st: State, *, record: bool = False, keep_factor: bool = True,
                schedule: list | None = None, trace: ControlTrace | None = None) -> Interval:
        """Advance ``st`` by one output step h (``SimOptions.h``). record: tape every accepted
        internal step. schedule: replay these internal step sizes [s] (an earlier run's
        ``Interval`` steps) without error control, approach limit or retries. trace: append
        how each accepted step's size followed from earlier steps (``control_trace``)."""
        if schedule is not None:
            return self._replay(st, schedule, record, keep_factor)
        from rbadv.sim.forward.initial_guess import StepTooLarge

        sim, o = self.sim, self.sim.opts
        mdl = sim.model
        H = o.h
        t_end = st.t + H
        adaptive = o.adaptive and mdl.contact is not None
        window = o.contact_window and not mdl.handles and not record
        h_try = min(st.h_next or H, H) if adaptive else H
        tr = trace
        if tr is not None and not record:
            raise ValueError("trace: only a recorded (taped) advance can be traced")
        n_try = None
        if tr is not None:  # the node of h_try: the carried proposal's, or the output step
            n_try = tr.next_node if (adaptive and st.h_next is not None and st.h_next <= H and tr.next_node) else ("const", h_try)
            j0 = len(tr.nodes)
        cur = st
        steps, spent = [], []
        counts = dict(rejected=0, retries=0, approach_limits=0)
        failures = []
        grow = MAX_RATIO
        check_approach = adaptive
        while t_end - cur.t > 1e-12 * H:
            h_prev = cur.h_prev if cur.q_prev is not None else None
            n_h = None
            if tr is None:
                h = self._next_h(h_try, t_end - cur.t, h_prev)
            else:
                j1 = len(tr.nodes)
                prev_node = tr.step(j1 - 1) if j1 > 0 else ("const", h_prev)
                h, n_h = self._next_h(h_try, t_end - cur.t, h_prev, (n_try, prev_node, ("remaining", j0, j1)))
            r = rigid_step(sim, cur, h) if window else None
            if r is not None:
                r.state.wrenches = []  # free flight: the next FEM step's wrench is predicted as gravity
            else:
                touching = sim.collisions.touching(cur.q, cur.obstacle) if check_approach else None
                check_approach = adaptive
                try:
                    r = sim.solve_step(cur, h, record=record, keep_factor=keep_factor, approach=touching)
                except StepTooLarge as exc:
                    spent.append(exc.diagnostics)
                    if exc.cause == "approach":
                        counts["approach_limits"] += 1
                        h_try, n_try = exc.fraction * h, scaled(n_h, exc.fraction)
                        if h_try < o.min_step:  # already at the floor: take the step unlimited
                            h_try, n_try, check_approach = h, n_h, False
                        continue
                    failures.append(exc.cause)
                    if 0.5 * h < o.min_step:
                        raise self._fail(exc, cur, h, counts, failures)
                    counts["retries"] += 1
                    h_try = max(min(0.5 * h, exc.fraction * h), o.min_step)
                    n_try = _floored(n_h, h, h_try, o.min_step)
                    continue
                except SimulationError as exc:
                    spent.append(exc.diagnostics)
                    failures.append(exc.diagnostics.get("cause", "error"))
                    if 0.5 * h < o.min_step:
                        raise self._fail(exc, cur, h, counts, failures)
                    counts["retries"] += 1
                    h_try, n_try = 0.5 * h, scaled(n_h, 0.5)
                    continue
                if adaptive:
                    err, W, body, kind = self.error_term(cur, r.state, h, touching)
                    if err > 1.0 and h > o.min_step * (1 + 1e-9):
                        counts["rejected"] += 1
                        spent.append(r.diagnostics)
                        raw = SAFETY * err ** (-1.0 / 3.0)
                        h_try = max(h * max(SHRINK_MIN, raw), o.min_step)
                        n_try = _floored(n_h, h, h_try, o.min_step)
                        if tr is not None and raw > SHRINK_MIN and h_try > o.min_step and body is not None:
                            n_try = ("shrink", tr.reject(n_h, r.tape, ErrorTerm(body, kind, err, tr.history(cur.wrenches)), W))
                        continue
                    raw = math.inf if err <= 0 else SAFETY * err ** (-1.0 / 3.0)
                    grow = min(MAX_RATIO, max(SHRINK_MIN, raw))
                    if tr is not None:
                        term = None if body is None else ErrorTerm(body, kind, err, tr.history(cur.wrenches))
                        j = tr.accept(n_h, term, W)
                        n_try = ("grow", j) if grow == raw and term is not None else scaled(tr.step(j), grow)
                    r.state.wrenches = (cur.wrenches + [(cur.t + 0.5 * h, W)])[-2:]
            if not adaptive:
                grow = MAX_RATIO  # after a retry, grow back towards h
                if tr is not None:
                    n_try = scaled(tr.step(tr.accept(n_h, None)), grow)
            steps.append(r)
            cur = r.state
            h_try = min(h * grow, H)
            if tr is not None and h_try == H:
                n_try = ("const", H)
        cur.t = t_end
        cur.step = st.step + 1
        cur.h_next = h_try if adaptive else None
        if tr is not None:
            tr.next_node = n_try if adaptive else None
        return Interval(cur, self._merge(steps, spent, counts, failures), steps)

    def _replay(self, st: State, schedule: list, record: bool, keep_factor: bool) -> Interval:
        H = self.sim.opts.h
        if not schedule or abs(sum(schedule) - H) > 1e-9 * H:
            raise ValueError(f"schedule: the internal steps {schedule!r} do not add up to h = {H:g} s")
        cur, steps = st, []
        for h in schedule:
            r = self.sim.solve_step(cur, float(h), record=record, keep_factor=keep_factor)
            steps.append(r)
            cur = r.state
        cur.t = st.t + H
        cur.step = st.step + 1
        cur.h_next = st.h_next
        return Interval(cur, self._merge(steps, [], dict(rejected=0, retries=0, approach_limits=0), []), steps)

    @staticmethod
    def _merge(steps, spent, counts, failures) -> dict:
        from rbadv.sim.state import PHASES

        ds = [s.diagnostics for s in steps]
        last = ds[-1]
        split = {k: sum(d.get("time_split", {}).get(k, 0.0) for d in ds + spent) for k in PHASES}
        hs = [d["h"] for d in ds]
        out = dict(last)
        out.update(
            newton_iterations=sum(int(d.get("newton_iterations", d.get("iteration", 0)) or 0) for d in ds + spent),
            factorizations=sum(int(d.get("factorizations", 0) or 0) for d in ds + spent),
            cg_iterations=sum(int(d.get("cg_iterations", 0) or 0) for d in ds + spent),
            residual=max(d["residual"] for d in ds), min_distance_m=min(d["min_distance_m"] for d in ds),
            min_det_F=min(d["min_det_F"] for d in ds), converged=all(d["converged"] for d in ds),
            dissipated_J=sum(float(d.get("dissipated_J", 0.0)) for d in ds),
            alphas=[a for d in ds for a in d.get("alphas", [])],
            wall_s=sum(float(d.get("wall_s", 0.0)) for d in ds + spent), time_split=split, substeps=len(ds),
            h_min=min(hs), rigid_window=all(d.get("rigid_window", False) for d in ds), **counts)
        if failures:
            out["failures"] = failures[:20]
        return out

    @staticmethod
    def _fail(exc: SimulationError, cur: State, h: float, counts: dict, failures: list) -> SimulationError:
        d = dict(exc.diagnostics, h=h, t=cur.t, **counts, failures=failures[:20])
        return SimulationError(f"{exc} (after {counts['retries']} retries down to the smallest step"
                               f" h = {h:.3g} s)", diagnostics=d)
