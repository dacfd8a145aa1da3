"""The step controller's sizes as torch functions of the rollout (``step_control="differentiate"``).

The forward's plan records in a ``ControlTrace`` how each accepted internal step's size followed
from earlier steps (``rbadv.sim.forward.control_trace``). ``StepSizes`` evaluates those nodes on
the rollout's graph: the error estimate of each accepted step (its body's external wrench
against the linear extrapolation of the two before, DESIGN §2b) from the step's positions and
velocities and the lumped masses of the material, and from it the next proposal
h 0.9 err^(-1/3), the ratio cap and the landing on the output grid. Every size, error, wrench
and start time is checked against the forward's float and then carries that float's value with
the expression's derivative (x + (e - e.detach())), so round-off does not accumulate along the
chain and the graph is the function the forward computed.

What stays constant: the branch of every min/max and accept/reject decision; a rejected
attempt's shrink factor (the attempt is not taped), an approach limit's fraction and a retry's
halving; the barrier stiffness (as with fixed schedules).
"""
from __future__ import annotations

import torch

from rbadv.runtime.errors import SimulationError
from rbadv.sim.energies import inertia
from rbadv.sim.forward.control_trace import ControlTrace
from rbadv.sim.forward.stepping import SAFETY

CHECK_RTOL = 1e-6
"""a traced size or error must equal the forward's to this relative tolerance (the wrench's
differences cancel digits, which the sizes inherit; a wrong trace differs at O(1))"""
ERROR_ATOL = 1e-9
"""and an error to this absolute tolerance (an error of round-off size, as in free flight, sets
no size: the growth is clipped below err ~ 0.09)"""


class StepSizes:
    """Torch step sizes and errors of a traced rollout, built step by step with its graph."""

    def __init__(self, sim, trace: ControlTrace, material, t0: float):
        mdl = sim.model
        self.trace, self.opts, self.ranges = trace, sim.opts, list(mdl.body_vertex_ranges)
        self.scale = sim.opts.step_tol * sim.plan.speed_scale
        w = material.rho * material.alpha * mdl.volumes
        self.m = inertia.lumped_masses(mdl.tets_t, w, mdl.num_vertices)
        self.g = sim.g
        self.h: list[torch.Tensor] = []
        self.err: list[torch.Tensor | None] = []
        self.W: list[torch.Tensor] = []
        self.t_start: list[torch.Tensor] = [torch.tensor(float(t0), dtype=torch.float64)]
        self.h_rejected: dict[int, torch.Tensor] = {}
        self.err_rejected: dict[int, torch.Tensor] = {}

    # ------------------------------------------------------------------ nodes
    def _eval(self, node) -> torch.Tensor:
        kind = node[0]
        if kind == "const":
            return torch.tensor(float(node[1]), dtype=torch.float64)
        if kind == "scale":
            return node[2] * self._eval(node[1])
        if kind == "step":
            return self.h[node[1]]
        if kind == "grow":
            j = node[1]
            return self.h[j] * SAFETY * self.err[j] ** (-1.0 / 3.0)
        if kind == "shrink":
            i = node[1]
            return self.h_rejected[i] * SAFETY * self.err_rejected[i] ** (-1.0 / 3.0)
        if kind == "remaining":
            j0, j1 = node[1], node[2]
            out = torch.tensor(float(self.opts.h), dtype=torch.float64)
            for j in range(j0, j1):
                out = out - self.h[j]
            return out
        if kind == "half":
            return 0.5 * self._eval(node[1])
        raise ValueError(f"step control: unknown node {node!r}")

    def size(self, h_forward: float) -> torch.Tensor:
        """The next accepted step's size as a tensor (checked against the forward's)."""
        j = len(self.h)
        h = _carrying(self._eval(self.trace.nodes[j]), h_forward, f"step {j}'s size [s]")
        self.h.append(h)
        return h

    def attempts(self) -> list:
        """The rejected attempts (index, entry) made from the state the next accepted step starts from."""
        j = len(self.h)
        return [(i, a) for i, a in enumerate(self.trace.rejected) if a["before"] == j]

    def attempt_size(self, i: int) -> torch.Tensor:
        a = self.trace.rejected[i]
        h = _carrying(self._eval(a["node"]), a["tape"].bdf.h, f"rejected attempt {i}'s size [s]")
        self.h_rejected[i] = h
        return h

    def attempt_done(self, i: int, q0, v0, q1, v1) -> None:
        """Record rejected attempt i's error from its start and end (N, 3) tensors."""
        a = self.trace.rejected[i]
        _, self.err_rejected[i] = self._measured(a["W"], a["error"], q0, v0, q1, v1, self.h_rejected[i],
                                                 self.t_start[len(self.h)], f"rejected attempt {i}'s")

    # ------------------------------------------------------------------ errors
    def _wrenches(self, q0, v0, q1, v1, h) -> torch.Tensor:
        out = []
        for s, e in self.ranges:
            w = self.m[s:e, None]
            P = []
            for q, v in ((q0, v0), (q1, v1)):
                c = (w * q[s:e]).sum(0) / w.sum()
                P.append(torch.cat([(w * v[s:e]).sum(0), (w * torch.linalg.cross(q[s:e] - c, v[s:e])).sum(0)]))
            out.append((P[1] - P[0]) / h)
        return torch.stack(out)

    def _predicted(self, hist: list, t_mid: torch.Tensor) -> torch.Tensor:
        ent = []
        for i, t, W in hist:
            if i is None:
                ent.append((torch.tensor(float(t), dtype=torch.float64), torch.from_numpy(W)))
            else:
                ent.append((self.t_start[i] + 0.5 * self.h[i], self.W[i]))
        if len(ent) >= 2:
            (ta, Wa), (tb, Wb) = ent[-2], ent[-1]
            return Wb + (Wb - Wa) * (t_mid - tb) / (tb - ta)
        if len(ent) == 1:
            return ent[0][1]
        rows = []
        for s, e in self.ranges:
            f = torch.zeros(3, dtype=torch.float64) if self.g is None else self.m[s:e].sum() * self.g
            rows.append(torch.cat([f, torch.zeros(3, dtype=torch.float64)]))
        return torch.stack(rows)

    def after(self, q0, v0, q1, v1, t1: float) -> None:
        """Record the last sized step's wrench and error from its start and end (N, 3) tensors;
        t1: the forward's time at its end [s]."""
        j = len(self.W)
        h = self.h[j]
        self.t_start.append(_carrying(self.t_start[j] + h, t1, f"step {j}'s end time [s]"))
        W, err = self._measured(self.trace.wrenches[j], self.trace.errors[j], q0, v0, q1, v1, h, self.t_start[j],
                                f"step {j}'s")
        self.W.append(W)
        self.err.append(err)

    def _measured(self, W_forward, term, q0, v0, q1, v1, h, t_start, what: str):
        """(W, err) of a step from q0, v0 to q1, v1 of size h starting at t_start: its wrench
        (carrying the forward's W_forward where it has one: round-off wrenches, as in free flight
        without gravity, are checked to the force whose error term is ERROR_ATOL) and its error
        over the tolerance (``StepPlan.error_term``'s deciding term; None without one)."""
        W = self._wrenches(q0, v0, q1, v1, h)
        if W_forward is not None:
            atol = ERROR_ATOL * self.scale * float(self.m.detach().sum()) / float(h.detach())
            W = _carrying(W, W_forward, f"{what} wrench", atol=atol)
        if term is None:
            return W, None
        dW = W - self._predicted(term.hist, t_start + 0.5 * h)
        s, e = self.ranges[term.body]
        w = self.m[s:e]
        if term.kind == "force":
            err = h * torch.linalg.norm(dW[term.body, :3]) / w.sum()
        else:
            x = q0[s:e]
            c = (w[:, None] * x).sum(0) / w.sum()
            r2 = ((x - c) ** 2).sum(1)
            inertia_ = 2.0 / 3.0 * (w * r2).sum()
            err = h * torch.linalg.norm(dW[term.body, 3:]) * torch.sqrt(r2.max()) / torch.clamp(inertia_, min=1e-300)
        return W, _carrying(err / self.scale, term.value, f"{what} error", atol=ERROR_ATOL)


def _carrying(expr: torch.Tensor, value, what: str, atol: float = 0.0) -> torch.Tensor:
    """``value`` (the forward's float or array) with ``expr``'s derivative, after checking that
    they agree to CHECK_RTOL (relative to the largest entry) plus atol."""
    v = torch.as_tensor(value, dtype=torch.float64)
    e = expr.detach()
    tol = CHECK_RTOL * max(float(v.abs().max()), 1e-300) + atol
    if float((e - v).abs().max()) > tol:
        raise SimulationError(f"step control: {what} traced as {e.numpy()!r}, the forward's {v.numpy()!r}")
    return v + (expr - e)
