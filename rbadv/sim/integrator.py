"""BDF time integration (DESIGN §2) as an incremental potential.

For order k the step solves min_q 1/2 (q - q~)^T M (q - q~) + weight * Phi(q):
- BDF-1 (implicit Euler): q~ = q_n + h v_n, weight = h^2, v_{n+1} = (q - q_n) / h.
- BDF-2: q~ = (4 q_n - q_{n-1}) / 3 + (2h / 9)(4 v_n - v_{n-1}), weight = 4 h^2 / 9,
  v_{n+1} = (3 q - 4 q_n + q_{n-1}) / (2h).
The first step of a BDF-2 rollout is BDF-1 (no history).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class BDFStep:
    order: int
    h: float

    @property
    def weight(self) -> float:
        return self.h**2 if self.order == 1 else 4.0 * self.h**2 / 9.0

    @property
    def velocity_gain(self) -> float:
        """d v_{n+1} / d q_{n+1} times h: 1 (BDF-1) or 3/2 (BDF-2)."""
        return 1.0 if self.order == 1 else 1.5

    def predictor(self, q, v, q_prev, v_prev):
        """q~ (works on numpy arrays and torch tensors)."""
        if self.order == 1:
            return q + self.h * v
        return (4.0 * q - q_prev) / 3.0 + (2.0 * self.h / 9.0) * (4.0 * v - v_prev)

    def velocity(self, q_new, q, q_prev):
        if self.order == 1:
            return (q_new - q) / self.h
        return (3.0 * q_new - 4.0 * q + q_prev) / (2.0 * self.h)
