"""The attack's objective terms as pure torch functions of the tracked body's vertex motion.

Given the reference's lumped vertex masses m_a of the tracked body as weights w_a = m_a / M (M
their sum), its positions q (S+1, n, 3) [m] and velocities v (S+1, n, 3) [m/s] over the S
construct steps, and the reference run's q_ref, v_ref of the same shape:

- :func:`divergence` (undirected) [m^2]:
  D = (1/S) sum_{k=1..S} sum_a w_a |q_a(k) - q_a^ref(k)|^2 + tau^2 sum_a w_a |v_a(S) - v_a^ref(S)|^2.
  The first term is the mean squared distance of the centres of mass plus a mass-weighted
  orientation (and deformation) term (parallel axis theorem); the second extrapolates the final
  velocity difference over the horizon tau [s]. ``orientation_weight`` w scales the part of both
  terms that is not the centre of mass's (sum_a w_a |d_a - d_c|^2, d_c = sum_a w_a d_a): w = 1 is
  D as written, w = 0 the centre of mass's path and velocity alone.
- :func:`target_cost` (directed) [m^2]: (x_c(S) - target)^2, x_c the final centre of mass's x.
- :func:`direction_change` (undirected) [1]: 1 - cos theta, theta the angle between the final
  centre-of-mass velocities v_c(S) and v_c^ref(S): for outcomes that read the direction of
  travel (the star's), where the divergence also rewards a change of speed alone. It needs a
  reference that moves (|v_c^ref(S)| >= ``DIRECTION_MIN_SPEED``, else :class:`Objective` refuses
  it); below ``DIRECTION_SMOOTHING`` |v_c^ref| the run's speed in the denominator is smoothed, so
  the gradient stays bounded (it would grow as 1/|v_c|) and a run that ends at rest scores 1.
- :func:`velocity_cost` (directed) [m^2]: tau^2 |v_c(S) - v_target|^2, v_c the final centre of
  mass's velocity: once the body has left the ground, v_c is its ballistic exit velocity, which
  decides where a thrown body lands (the bunny's rebound: what reaches the bin is v_c's z).

The two velocity kinds weigh the run's centre of mass by its own lumped masses (its true
momentum over its mass: internal vibration does not enter), the others by the reference's.

They are what the attack problem (``rbadv.attack.problem``, wrapped by ``rbadv.gym.env``) scores
and what the attack (``rbadv.attack.run``) differentiates through the adjoint; :class:`Objective`
binds them to one scene's tracked body and reference run.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

OBJECTIVE_KINDS = ("divergence", "direction", "target_x", "target_velocity")
"""``scene.objective.kind``: undirected divergence or change of direction, or a directed target
of the final com x or of the final com velocity"""
DIRECTED_KINDS = ("target_x", "target_velocity")
"""the kinds scored by minus a target cost"""
OBJECTIVE_OVERRIDES = ("divergence", "direction")
"""the kinds a run may choose over its scene's (``--objective``): they need no parameters"""
DIRECTION_MIN_SPEED = 0.01
"""[m/s] the reference's final centre-of-mass speed below which ``direction`` is refused: a body
(nearly) at rest has no direction of travel to change"""
DIRECTION_SMOOTHING = 1e-2
"""below this fraction of the reference's final speed, the run's speed in 1 - cos theta is
replaced by the C1 blend (|a|^2 + s^2) / (2 s), s = this x |v_c^ref| (exact above it)"""


def divergence(q: torch.Tensor, v: torch.Tensor, q_ref: torch.Tensor, v_ref: torch.Tensor, weights: torch.Tensor,
               horizon: float, orientation_weight: float = 1.0) -> torch.Tensor:
    """D [m^2] of the module docstring, a torch scalar; q, v, q_ref, v_ref (S+1, n, 3), weights (n,)."""
    w = weights
    dq = q[1:] - q_ref[1:]
    dv = v[-1] - v_ref[-1]
    dqc = torch.einsum("n,snk->sk", w, dq)  # centre-of-mass differences (S, 3)
    dvc = torch.einsum("n,nk->k", w, dv)
    dqr, dvr = dq - dqc[:, None], dv - dvc  # the rest (orientation, deformation)
    wo = orientation_weight
    pos = ((dqc * dqc).sum(1) + wo * torch.einsum("n,snk,snk->s", w, dqr, dqr)).mean()
    return pos + horizon**2 * ((dvc * dvc).sum() + wo * torch.einsum("n,nk,nk->", w, dvr, dvr))


def target_cost(q: torch.Tensor, weights: torch.Tensor, target: float) -> torch.Tensor:
    """(x_c(S) - target)^2 [m^2], a torch scalar; q (S+1, n, 3), weights (n,)."""
    xc = torch.einsum("n,n->", weights, q[-1, :, 0])
    return (xc - target) ** 2


def direction_change(v: torch.Tensor, weights: torch.Tensor, v_ref: torch.Tensor,
                     weights_ref: torch.Tensor) -> torch.Tensor:
    """1 - cos(angle between v_c(S) and v_c^ref(S)), a torch scalar in [0, 2]; v, v_ref (S+1, n, 3),
    each run's centre of mass weighed by its own weights (n,)."""
    a = torch.einsum("n,nk->k", weights, v[-1])
    b = torch.einsum("n,nk->k", weights_ref, v_ref[-1])
    nb = torch.linalg.vector_norm(b)
    s = DIRECTION_SMOOTHING * nb
    na = torch.linalg.vector_norm(a)
    if not bool(na.detach() >= s.detach()):  # near rest: the C1 blend keeps the gradient bounded
        na = ((a * a).sum() + s * s) / (2 * s)
    return 1.0 - (a * b).sum() / (na * nb)


def velocity_cost(v: torch.Tensor, weights: torch.Tensor, target: torch.Tensor, horizon: float) -> torch.Tensor:
    """tau^2 |v_c(S) - target|^2 [m^2], a torch scalar; v (S+1, n, 3), weights (n,), target (3,) [m/s]."""
    d = torch.einsum("n,nk->k", weights, v[-1]) - target
    return horizon**2 * (d * d).sum()


@dataclass
class Objective:
    """One scene's objective on its tracked body: vertices ``start:stop`` of the model, the
    reference run's positions and velocities of them and its mass weights."""

    kind: str
    """one of :data:`OBJECTIVE_KINDS`"""
    start: int
    stop: int
    q_ref: torch.Tensor
    """(S+1, n, 3) [m]"""
    v_ref: torch.Tensor
    """(S+1, n, 3) [m/s]"""
    weights: torch.Tensor
    """(n,) the reference's lumped masses over their sum"""
    horizon: float
    """tau [s]"""
    orientation_weight: float = 1.0
    target: float = 0.0
    """[m] (``target_x``)"""
    target_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """[m/s] (``target_velocity``)"""

    def __post_init__(self):
        if self.kind not in OBJECTIVE_KINDS:
            raise ValueError(f"objective kind: {self.kind!r} (allowed: {OBJECTIVE_KINDS})")
        if self.kind == "direction":
            speed = float(torch.linalg.vector_norm(torch.einsum("n,nk->k", self.weights, self.v_ref[-1])))
            if not speed >= DIRECTION_MIN_SPEED:
                raise ValueError(f"objective: direction: the reference's final speed is {speed:.3g} m/s (allowed:"
                                 f" >= {DIRECTION_MIN_SPEED:g} m/s, a body that moves; use divergence)")

    def terms(self, qs: torch.Tensor, vs: torch.Tensor,
              masses: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(divergence [m^2], target cost [m^2]) as torch scalars; qs, vs (S+1, N, 3) of all vertices.
        The target cost is the velocity cost for ``target_velocity``, else (x_c - target)^2.
        masses (N,) [kg]: the run's own lumped vertex masses, which the velocity kinds weigh the
        tracked body's centre of mass by (its true momentum; None: the reference's)."""
        q, v = qs[:, self.start:self.stop], vs[:, self.start:self.stop]
        div = divergence(q, v, self.q_ref, self.v_ref, self.weights, self.horizon, self.orientation_weight)
        if self.kind == "target_velocity":
            vt = torch.tensor(self.target_velocity, dtype=v.dtype)
            return div, velocity_cost(v, self._own(masses), vt, self.horizon)
        return div, target_cost(q, self.weights, self.target)

    def scores(self, qs: torch.Tensor, vs: torch.Tensor, masses: torch.Tensor | None = None):
        """(objective, divergence, target cost or None) as torch scalars, each computed once: the
        objective the attack maximises is D, 1 - cos theta, or minus the target cost (the target
        cost is None for the undirected kinds); masses as in :meth:`terms`."""
        div, tc = self.terms(qs, vs, masses)
        if self.kind == "direction":
            obj = direction_change(vs[:, self.start:self.stop], self._own(masses), self.v_ref, self.weights)
        else:
            obj = div if self.kind == "divergence" else -tc
        return obj, div, tc if self.kind in DIRECTED_KINDS else None

    def value(self, qs: torch.Tensor, vs: torch.Tensor, masses: torch.Tensor | None = None) -> torch.Tensor:
        """The objective the attack maximises (:meth:`scores`' first)."""
        return self.scores(qs, vs, masses)[0]

    def _own(self, masses):
        if masses is None:
            return self.weights
        m = masses[self.start:self.stop]
        return m / m.sum()
