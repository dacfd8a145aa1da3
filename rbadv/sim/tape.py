"""What one accepted internal step leaves for its adjoint (``rbadv.sim.adjoint``).

The forward (``Simulator.solve_step(..., record=True)``) fills a ``StepTape`` per step;
the differentiable rollout replays the tapes as torch autograd nodes, so the adjoint
differentiates exactly the steps the forward took (their sizes, orders, barrier
stiffness and friction lag are held fixed).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .integrator import BDFStep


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
    t: float = 0.0
    """time at the step's start [s]"""
    newton: dict = field(default_factory=dict)
    """the forward step's diagnostics"""


def snapshot_solve(solver):
    """A solve with the solver's current factor that survives its next factorisation."""
    name = getattr(solver, "name", None)
    if name == "cholmod" and getattr(solver, "_factor", None) is not None:
        from .linear import serial_blas

        return serial_blas(solver._factor.copy())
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
