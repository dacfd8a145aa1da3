"""The step's contact queries: the pairs within dhat at a position, remembered for the last few
positions (a step's start is asked for by the step control, the barrier stiffness and the
friction lag, and was the previous step's solution)."""
from __future__ import annotations

import numpy as np

MEMO_SIZE = 4
"""positions remembered"""


class CollisionQueries:
    """Pairs within dhat of one model's ``ContactSystem`` (``rbadv.sim.contact``)."""

    def __init__(self, contact):
        self.contact = contact
        self._memo: list = []

    def at(self, q: np.ndarray, obstacle):
        """(collision vertices, pairs within dhat) at q (N, 3) [m] with the mesh obstacles'
        vertices at ``obstacle`` (None: none)."""
        for qk, ok, V, col in self._memo:
            if np.array_equal(qk, q) and (ok is None if obstacle is None else ok is not None and
                                          np.array_equal(ok, obstacle)):
                return V, col
        c = self.contact
        V = c.collision_vertices(q, obstacle)
        col = c.collisions(c.candidates(V), V)
        self.remember(q, obstacle, V, col)
        return V, col

    def remember(self, q: np.ndarray, obstacle, V, col) -> None:
        """Keep (V, col) as the pairs at q (Newton's last iterate: the next step starts there)."""
        self._memo = [(q.copy(), None if obstacle is None else obstacle.copy(), V, col)] + self._memo[:MEMO_SIZE - 1]

    def touching(self, q: np.ndarray, obstacle) -> set:
        """The pairs of things (bodies, planes, mesh obstacles) with a pair within dhat at q
        (``ContactSystem.touching_pairs``)."""
        V, col = self.at(q, obstacle)
        return self.contact.touching_pairs(col, V)
