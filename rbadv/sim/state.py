"""What evolves during a rollout (the model never changes)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class State:
    t: float
    """time [s]"""
    q: np.ndarray
    """vertex positions [m], shape (N, 3), float64"""
    v: np.ndarray
    """vertex velocities [m/s], shape (N, 3)"""
    q_prev: np.ndarray | None = None
    """positions one step back (None before the first step: BDF-1 start)"""
    v_prev: np.ndarray | None = None
    """velocities one step back"""
    kappa: float | None = None
    """barrier stiffness carried between steps (adaptive policy)"""
    obstacle: np.ndarray | None = None
    """current positions of kinematic mesh-obstacle vertices [m], shape (K, 3)"""
    step: int = 0
    """steps taken"""
    impact_steps: int = 0
    """consecutive steps up to this state that were sub-stepped for an impact
    (``SimOptions.impact_substeps``; 0 after a plain step)"""
    rigid_window: bool = False
    """the step that produced this state was a contact-window (rigid) step"""

    def copy(self) -> "State":
        c = lambda a: None if a is None else a.copy()  # noqa: E731
        return State(self.t, self.q.copy(), self.v.copy(), c(self.q_prev), c(self.v_prev), self.kappa,
                     c(self.obstacle), self.step, self.impact_steps,
                     self.rigid_window)
