"""What evolves during a rollout (the model never changes): the state, one internal step's
result, and the tape it leaves for its adjoint (``rbadv.sim.adjoint.rollout`` replays the tapes
as torch autograd nodes, so the adjoint differentiates exactly the steps the forward took)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rbadv.sim.integrator import BDFStep


@dataclass
class State:
    t: float
    """time [s]"""
    q: np.ndarray
    """vertex positions [m], shape (N, 3), float64"""
    v: np.ndarray
    """vertex velocities [m/s], shape (N, 3)"""
    q_prev: np.ndarray | None = None
    """positions one (internal) step back (None before the first step: BDF-1 start)"""
    v_prev: np.ndarray | None = None
    """velocities one step back"""
    h_prev: float | None = None
    """size of the step q_prev -> q [s] (variable-step BDF-2's omega = h / h_prev)"""
    h_next: float | None = None
    """the step controller's proposal for the next internal step [s] (None: the output step)"""
    kappa: float | None = None
    """barrier stiffness in physical units [J/m^4 per active pair, of ipctk's barrier in
    squared distances]; the incremental potential uses weight * kappa"""
    obstacle: np.ndarray | None = None
    """current positions of kinematic mesh-obstacle vertices [m], shape (K, 3)"""
    step: int = 0
    """output steps taken (samples on the h grid)"""
    wrenches: list = field(default_factory=list)
    """the last (at most two) accepted internal steps' mean external wrench per body, for the
    step controller's error estimate: [(t_mid [s], W (B, 6): force [N], torque [N m])]"""
    rigid_window: bool = False
    """the step that produced this state was a contact-window (rigid) step"""

    def copy(self) -> "State":
        c = lambda a: None if a is None else a.copy()  # noqa: E731
        return State(self.t, self.q.copy(), self.v.copy(), c(self.q_prev), c(self.v_prev), self.h_prev, self.h_next,
                     self.kappa, c(self.obstacle), self.step, [(t, w.copy()) for t, w in self.wrenches],
                     self.rigid_window)


@dataclass
class StepTape:
    bdf: BDFStep
    """the step's size, order and step ratio"""
    q_new: np.ndarray
    """converged q_{n+1} [m], (N, 3)"""
    v_new: np.ndarray
    """v_{n+1} [m/s], (N, 3)"""
    q_n: np.ndarray
    v_n: np.ndarray
    q_prev: np.ndarray | None
    """q_{n-1} (None for a BDF-1 step)"""
    v_prev: np.ndarray | None
    pot: object = None
    """ipctk barrier with the step's final incremental-potential kappa (None without contact)"""
    fric: tuple | None = None
    """(FrictionPotential, TangentialCollisions built at q_lag) or None"""
    pot_lag: object = None
    """barrier the lagged friction normal forces were computed with"""
    q_lag: np.ndarray | None = None
    """positions the friction is lagged at: q_n, or (``lag_tape`` set) the frictionless solution
    of this step when contact began inside it"""
    lag_tape: "StepTape | None" = None
    """the frictionless solve whose solution is q_lag (None: q_lag is q_n)"""
    obstacle: np.ndarray | None = None
    """mesh-obstacle vertex positions at t_{n+1} [m] (None without mesh obstacles)"""
    col: object = None
    """active normal collisions at q_{n+1}"""
    V: np.ndarray | None = None
    """collision-mesh vertices at q_{n+1}"""
    precond: object = None
    """callable b -> P^-1 b of the forward's last factorisation when the step ended (None:
    refactorise); the step's own converged matrix with ``SimOptions.step_end_factorization``"""
    contact_damping: tuple | None = None
    """(kappa_ip, beta) of the step's contact damping (None: off): its history term's stiffness
    in incremental-potential units and beta [s]"""
    kappa_ip: float = 0.0
    """the barrier stiffness the step ended with, in incremental-potential units (weight x kappa)"""
    t: float = 0.0
    """time at the step's start [s]"""
    newton: dict = field(default_factory=dict)
    """the forward step's diagnostics"""


PHASES = ("assembly", "factorization", "solve", "contact", "ccd", "line_search", "other")


@dataclass
class StepResult:
    """One internal step: the new state, its diagnostics and (when recorded) its tape."""

    state: State
    diagnostics: dict
    tape: StepTape | None = None
