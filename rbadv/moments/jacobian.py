"""The moment projection (``rbadv.moments.projection``) as a differentiable torch function of the field.

The attack differentiates *through* the projection: w* = clip(z, lo, hi) with z = w0 + A^T lambda
and A w* = m_ref. Where the active set does not change, the Jacobian of w0 -> w* is the
orthogonal projector onto the null space of the free tets' moment rows, and zero for the tets
whose bound is active (z beyond it; KKT of the box-constrained least squares), however w0 got
there: a tet on its bound that the projection pushes further out is held, not free. A tet with z
exactly on its bound counts as free (the one-sided derivative into the box, the only direction an
action clipped to [-1, 1] can move it). The split of w back into (rho, alpha) is
differentiated as written (``split_mass``'s branches). Values are those of the numpy path bit
for bit (:func:`value_with_gradient`); only the gradients come from torch.
"""
from __future__ import annotations

import numpy as np
import torch

from rbadv.runtime.errors import SimulationError
from rbadv.field.material_field import MaterialBounds, MaterialField
from rbadv.moments.projection import MomentProjection, mass_bounds


class _ValueWithGradient(torch.autograd.Function):
    """Returns ``value`` exactly, with the gradient of ``expr`` (whose value equals it up to rounding)."""

    @staticmethod
    def forward(ctx, expr, value):
        return value.clone()

    @staticmethod
    def backward(ctx, g):
        return g, None


def value_with_gradient(expr: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
    """``value`` (computed on the numpy path) with the gradient of ``expr`` (the same up to rounding)."""
    return _ValueWithGradient.apply(expr, value)


class _ProjectionJacobian(torch.autograd.Function):
    """w0 -> w*, the moment projection's value, with its Jacobian-transpose product: on the free
    tets g - Q Q^T g (Q an orthonormal basis of the free tets' moment rows), zero elsewhere."""

    @staticmethod
    def forward(ctx, w0, w_star, free, Q):
        ctx.free, ctx.Q = free, Q
        return w_star.clone()

    @staticmethod
    def backward(ctx, g):
        free, Q = ctx.free, ctx.Q
        out = torch.zeros_like(g)
        gf = g.detach().numpy()[free]
        out[torch.from_numpy(free)] = torch.from_numpy(gf - Q @ (Q.T @ gf))
        return out, None, None, None


def row_space_basis(A: np.ndarray, free: np.ndarray) -> np.ndarray:
    """Orthonormal basis (n_free, r) of the span of the free tets' moment rows (A (10, T))."""
    Af = A[:, free]
    Af = Af / np.maximum(np.linalg.norm(Af, axis=1, keepdims=True), 1e-300)  # row scaling leaves the span
    if Af.shape[1] == 0:
        return np.zeros((0, 0))
    _, s, Vt = np.linalg.svd(Af, full_matrices=False)
    r = int((s > s[0] * 1e-12).sum()) if s.size and s[0] > 0 else 0
    return Vt[:r].T.copy()


def projected_parts(parts: dict, field0: MaterialField, fld: MaterialField, proj: MomentProjection,
                    A: np.ndarray, volumes: np.ndarray, bounds: MaterialBounds, *,
                    w_bounds: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """``parts`` ({"E", "nu", "rho", "alpha"}: (T,) tensors of the action's field ``field0``) with
    (rho, alpha) replaced by those of the projected field ``fld`` (``project_material_field``'s,
    ``proj`` its record), as differentiable functions of the action's; ``A`` (10, T) the moment
    matrix, ``volumes`` (T,) [m^3]; ``w_bounds``: ``mass_bounds(volumes, bounds)`` when the caller
    has them."""
    V = torch.from_numpy(volumes)
    w_np = proj.w
    lo, hi = mass_bounds(volumes, bounds) if w_bounds is None else w_bounds
    free = (proj.z >= lo) & (proj.z <= hi) & (lo < hi)  # the active set: z beyond a bound holds the tet
    Q = row_space_basis(A, free)
    w0 = parts["rho"] * parts["alpha"] * V
    w = _ProjectionJacobian.apply(w0, torch.from_numpy(w_np), free, Q)
    b = bounds
    if not b.optimise_alpha:
        rho, alpha = w / V, parts["alpha"]
    else:
        a0 = parts["alpha"]
        r_np = w_np / (field0.alpha * volumes)
        over = torch.from_numpy(r_np > b.rho_max)
        under = torch.from_numpy(r_np < b.rho_min)
        r = w / (a0 * V)
        rho = torch.where(over, torch.full_like(r, b.rho_max), torch.where(under, torch.full_like(r, b.rho_min), r))
        alpha = torch.where(over, w / (b.rho_max * V), torch.where(under, w / (b.rho_min * V), a0))
        # a tet held on its mass bound has one split only, (rho_max, 1) or (rho_min, alpha_min): no
        # derivative, whichever branch round-off picked at the tie r = rho_max / rho_min
        held = torch.from_numpy(~free)
        rho, alpha = torch.where(held, rho.detach(), rho), torch.where(held, alpha.detach(), alpha)
    for name, t in (("rho", rho), ("alpha", alpha)):
        ref = getattr(fld, name)
        dev = float(np.max(np.abs(t.detach().numpy() - ref) / np.abs(ref)))
        if not dev <= 1e-9:  # the torch split must be split_mass's (a bug guard, not a tolerance)
            raise SimulationError(f"evaluate: differentiable {name} split differs from split_mass by {dev:.3g}")
    out = dict(parts)
    out["rho"] = value_with_gradient(rho, torch.from_numpy(fld.rho))
    out["alpha"] = value_with_gradient(alpha, torch.from_numpy(fld.alpha))
    return out
