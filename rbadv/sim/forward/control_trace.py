"""What the step controller decided, so that its step sizes can be differentiated (DESIGN §5).

Every internal step size the plan takes is, between two accept/reject or clipping events, a
smooth function of earlier steps: h_{j+1} = h_j 0.9 err_j^(-1/3) (err_j from the step's wrench
against its prediction), capped by BDF-2's ratio and by the output step, and the last step of an
output interval is what is left of it (h minus the interval's earlier steps). ``ControlTrace``
records, per accepted step, that expression as a small tree of nodes over earlier steps'
sizes and errors, with the branch the forward took at each min/max frozen:

- ``("const", value)``: a size that no state moves (the output step, a floor);
- ``("scale", node, c)``: c times a node (a clipped growth, a rejection's or retry's shrink: the
  rejected attempt's own error is not taped, so its factor is held);
- ``("grow", j)``: h_j 0.9 err_j^(-1/3), the controller's unclipped proposal after step j;
- ``("shrink", i)``: h_i 0.9 err_i^(-1/3) of the rejected attempt i (its tape is kept, so its
  error is a function of the state too);
- ``("remaining", j0, j1)``: the output step h minus steps j0..j1-1 (the interval's landing);
- ``("half", node)``.

``rbadv.sim.adjoint.step_control`` evaluates the tree in torch on the rollout's graph, so the
adjoint sees how the step schedule moves with the material (``step_control="differentiate"``).
"""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class ErrorTerm:
    """Which term of the error estimate decided an accepted step's error."""

    body: int
    kind: str
    """"force" or "torque\""""
    value: float
    """the error over the tolerance, as the forward computed it"""
    hist: list
    """the wrench history the prediction used: per entry (step index or None, t_mid [s], W (B, 6))"""


@dataclass
class ControlTrace:
    """Per accepted internal step of a rollout, in order: the node of its size and its error term."""

    nodes: list = field(default_factory=list)
    """the size's node per accepted step"""
    errors: list = field(default_factory=list)
    """``ErrorTerm`` per accepted step (None where no error was estimated)"""
    wrenches: list = field(default_factory=list)
    """the forward's mean external wrench per body (B, 6) per accepted step (None: not estimated)"""
    hist_ids: list = field(default_factory=list)
    """the step indices of the state's wrench history entries (None: from before the trace)"""
    next_node: tuple | None = None
    """the node of the controller's proposal for the next step (``State.h_next``)"""
    rejected: list = field(default_factory=list)
    """per rejected attempt whose error sets the next size: dict(node, tape, error, W, before:
    the index of the accepted step that follows it, from the same state)"""

    def reject(self, node: tuple, tape, err: ErrorTerm, W) -> int:
        """Record a rejected attempt (its tape, error and wrench); returns its index."""
        self.rejected.append(dict(node=node, tape=tape, error=err, W=W.copy(), before=len(self.nodes)))
        return len(self.rejected) - 1

    def step(self, j: int) -> tuple:
        return ("step", j)

    def accept(self, node: tuple, err: ErrorTerm | None, W=None) -> int:
        """Record an accepted step; returns its index. W: its wrench, which joined the history."""
        j = len(self.nodes)
        self.nodes.append(node)
        self.errors.append(err)
        self.wrenches.append(None if W is None else W.copy())
        if W is not None:
            self.hist_ids = (self.hist_ids + [j])[-2:]
        return j

    def history(self, wrenches: list) -> list:
        """The state's wrench history as (step index or None, t_mid, W) entries."""
        ids = [None] * (len(wrenches) - len(self.hist_ids)) + self.hist_ids[-len(wrenches):] if wrenches else []
        return [(i, t, W) for i, (t, W) in zip(ids, wrenches)]


def scaled(node: tuple | None, c: float) -> tuple | None:
    """c times ``node`` (None, an untraced size, stays None)."""
    return node if node is None or c == 1.0 else ("scale", node, float(c))
