"""Moment projection: the per-tet mass closest to a given one whose ten moments equal the
reference's exactly, inside per-tet bounds (DESIGN §6).

- :func:`project_moments`: the projection of a per-tet mass w (a 10-dimensional dual solved by
  semismooth Newton), with a certificate when the target is out of reach;
- :func:`mass_bounds`, :func:`split_mass`, :func:`project_material_field`: the same for a
  ``MaterialField`` (w = rho alpha V, split back into rho and alpha).

Their derivative (torch) is ``rbadv.moments.jacobian``; the moments themselves
(``moment_matrix``, scales, errors) are ``rbadv.moments.matrix``'.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rbadv.field.material_field import MaterialBounds, MaterialField
from rbadv.moments.matrix import (
    MOMENT_NAMES,
    _check_m,
    _length_from_matrix,
    _recentring_matrix,
    body_size,
    moment_matrix,
    moment_scales,
    relative_moment_errors,
)

# --- exact projection -------------------------------------------------------------------------
@dataclass
class MomentProjection:
    """Result of ``project_moments``."""

    w: np.ndarray
    """projected mass per tet [kg], shape (T,), inside [w_lo, w_hi] exactly"""
    iterations: int
    """dual Newton iterations taken"""
    relative_errors: np.ndarray
    """(10,) |A w - m_ref| / scales"""
    scales: np.ndarray
    """(10,) the scales used: m0, m0 L (3), m0 L^2 (6)"""
    num_free: int
    """tets strictly inside their bounds"""
    z: np.ndarray | None = None
    """the unclipped point w0 + A^T lambda [kg], (T,), whose clip to the bounds is ``w``: a bound is
    active where z lies beyond it (the Jacobian's free set, ``rbadv.moments.jacobian``)"""

    @property
    def max_relative_error(self) -> float:
        return float(self.relative_errors.max())


def project_moments(
    w0, A, m_ref, w_lo, w_hi, *, length: float | None = None, tol: float = 1e-12, max_iter: int = 100
) -> MomentProjection:
    """Exact projection of a per-tet mass onto the set with the reference's ten moments.

    Solves  min ½‖w - w0‖²  s.t.  A w = m_ref,  w_lo <= w <= w_hi  through its 10-dimensional
    dual: w(λ) = clip(w0 + Aᵀλ, w_lo, w_hi), and a damped semismooth Newton iteration on
    A w(λ) = m_ref (generalised Jacobian A D Aᵀ, D the tets with w0 + Aᵀλ inside their bounds,
    Marquardt-regularised; steps damped by a line search on the concave dual function). The
    constraints are first re-centred at the target's centre of mass and scaled by the body size
    (an invertible map of the ten rows), so every row is O(m0). A dual value above the largest
    possible primal distance certifies infeasibility (weak duality); a run that ends without
    meeting ``tol`` asks an LP whether the target is infeasible or the iteration fell short.

    ``w0``, ``w_lo``, ``w_hi``: (T,) [kg], w0 inside [w_lo, w_hi]; ``A``: (10, T) from
    ``moment_matrix``; ``m_ref``: (10,); ``length`` [m]: L for the scales (m0, m0 L, m0 L^2) of the tolerance (default: read off
    A, about max ‖x‖); ``tol``: largest allowed |A w - m_ref| / scale. Raises ValueError when the
    target is infeasible (with the reason) or the tolerance cannot be reached.
    """
    A = np.asarray(A, dtype=np.float64)
    if A.ndim != 2 or A.shape[0] != 10:
        raise ValueError(f"A: expected shape (10, T), got {A.shape}")
    T = A.shape[1]
    m_ref = _check_m(m_ref)
    arrs = {}
    for name, a in (("w0", w0), ("w_lo", w_lo), ("w_hi", w_hi)):
        a = np.asarray(a, dtype=np.float64)
        if a.shape != (T,):
            raise ValueError(f"{name}: expected shape ({T},) (mass per tet), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"{name}: contains NaN or Inf (allowed: finite masses)")
        arrs[name] = a
    w0, lo, hi = arrs["w0"], arrs["w_lo"], arrs["w_hi"]
    if (lo > hi).any():
        i = int(np.flatnonzero(lo > hi)[0])
        raise ValueError(f"w_lo/w_hi: lower bound above upper bound at tet {i} ({lo[i]:g} > {hi[i]:g} kg)")
    slack = 1e-12 * np.maximum(np.abs(lo), np.abs(hi))
    outside = (w0 < lo - slack) | (w0 > hi + slack)
    if outside.any():
        i = int(np.flatnonzero(outside)[0])
        raise ValueError(f"w0: {int(outside.sum())} masses outside [w_lo, w_hi] (first: tet {i}, {w0[i]:g} kg not in"
                         f" [{lo[i]:g}, {hi[i]:g}] kg); project a field that is inside its bounds")
    if not np.isfinite(A).all():
        raise ValueError("A: contains NaN or Inf")
    L = _length_from_matrix(A) if length is None else float(length)
    if not (L > 0 and np.isfinite(L)):
        raise ValueError(f"length: expected a finite body size > 0 m, got {length}")
    scales = moment_scales(m_ref[0], L)
    m0 = m_ref[0]
    lo_sum, hi_sum = lo.sum(), hi.sum()
    if not lo_sum <= m0 <= hi_sum:
        raise ValueError(
            f"infeasible moments: target mass m0 = {m0:.6g} kg outside [sum w_lo, sum w_hi] ="
            f" [{lo_sum:.6g}, {hi_sum:.6g}] kg"
        )

    # re-centre at the target's centre of mass, scale by the size about it
    c = m_ref[1:4] / m0
    # numpy's threaded OpenBLAS can stall for milliseconds on a busy machine (docs/threads.md):
    # the loop below uses einsum, which never spawns threads, for its O(T) vector products
    x2 = A[4:7].sum(axis=0) - 2.0 * np.einsum("i,it->t", c, A[1:4]) + c @ c  # mean ‖x - c‖² per tet
    ell = float(np.sqrt(max(x2.max(), 0.0))) or L
    G = _recentring_matrix(c, ell)
    Ac = np.einsum("ij,jt->it", G, A)
    mc = G @ m_ref
    inner_tol = min(1e-14, tol * 1e-2)

    def evaluate(lam):
        z = w0 + np.einsum("i,it->t", lam, Ac)
        w = np.clip(z, lo, hi)
        F = np.einsum("it,t->i", Ac, w) - mc
        return z, w, F

    def dual(lam, w, F):  # φ(λ) = ½‖w - w0‖² - λᵀ(A w - m), concave, maximised at the solution
        d = w - w0
        return 0.5 * np.einsum("i,i->", d, d) - lam @ F

    # weak duality: φ(λ) <= ½‖w* - w0‖² <= p_max for every λ if a feasible w* exists, so a dual
    # value above p_max certifies that none does
    d_box = np.maximum(hi - w0, w0 - lo)
    p_max = 0.5 * np.einsum("i,i->", d_box, d_box)
    p_max += 1e-9 * p_max + 1e-300
    movable = lo < hi
    lam = np.zeros(10)
    M_free, M, D_all = None, None, None
    z, w, F = evaluate(lam)
    phi = dual(lam, w, F)
    it, certified = 0, False
    mu = 1e-12  # Levenberg-Marquardt weight
    for it in range(1, max_iter + 1):
        r = np.abs(F).max() / m0
        if r <= inner_tol:
            it -= 1
            break
        free = (z >= lo) & (z <= hi) & movable  # a tet on its bound counts as free (moves either way)
        # generalised Jacobian M = A_free A_freeᵀ: rebuilt when many tets changed state, else
        # updated by the few that did (only the Newton direction depends on it)
        if M_free is None or np.count_nonzero(free != M_free) > T // 8:
            Af = Ac[:, free]
            M = np.einsum("it,jt->ij", Af, Af)
        else:
            on, off = Ac[:, free & ~M_free], Ac[:, M_free & ~free]
            M = M + np.einsum("it,jt->ij", on, on) - np.einsum("it,jt->ij", off, off)
        M_free = free
        if D_all is None:  # Marquardt: regularise with the all-free Jacobian's diagonal (keeps scale)
            D_all = np.diag(np.einsum("it,it->i", Ac, Ac * movable))
        J = M + mu * D_all
        try:
            d = np.linalg.solve(J, -F)
        except np.linalg.LinAlgError:
            mu = max(mu * 1e3, 1e-6)
            continue
        slope = -F @ d  # > 0: an ascent direction of φ
        t, accepted = 1.0, False
        rn = np.linalg.norm(F)
        for _ in range(60):
            lam_t = lam + t * d
            z_t, w_t, F_t = evaluate(lam_t)
            phi_t = dual(lam_t, w_t, F_t)
            if phi_t >= phi + 1e-4 * t * slope or np.linalg.norm(F_t) <= (1.0 - 1e-4 * t) * rn:
                accepted = True
                break
            t *= 0.5
        if not accepted:
            if r <= tol * 1e-1:
                it -= 1
                break  # rounding floor reached: good enough, final check below
            mu = min(max(mu * 1e3, 1e-9), 1e6)
            continue
        lam, z, w, F, phi = lam_t, z_t, w_t, F_t, phi_t
        if not np.isfinite(phi):
            break  # overflow: diagnosed below
        if phi > p_max:
            certified = True
            break
        mu = mu * 0.1 if mu > 1e-12 else mu
    errs = relative_moment_errors(np.einsum("it,t->i", A, w), m_ref, scales)
    if certified or not errs.max() <= tol:
        raise ValueError(_infeasibility_reason(A, m_ref, lo, hi, errs, it, lam, certified))
    return MomentProjection(w=w, iterations=it, relative_errors=errs, scales=scales,
                            num_free=int(((w > lo) & (w < hi)).sum()), z=z)


def _infeasibility_reason(A, m_ref, lo, hi, errs, iterations, lam, certified: bool) -> str:
    """Explain a failed projection. Without a dual certificate, an LP (HiGHS) tells an infeasible
    target from a convergence failure."""
    worst = int(np.argmax(errs))
    head = (f"after {iterations} dual Newton iterations the moments still differ"
            f" (worst {MOMENT_NAMES[worst]}: relative error {errs[worst]:.3g}, |λ| = {np.linalg.norm(lam):.3g})")
    if certified:
        return (f"no feasible field: the dual diverged (its value exceeds every feasible field's distance,"
                f" a certificate that no per-tet mass inside [w_lo, w_hi] has these ten moments); {head}")
    try:
        from scipy.optimize import linprog

        s = np.abs(A).max(axis=1, keepdims=True)
        res = linprog(np.zeros(A.shape[1]), A_eq=A / s, b_eq=m_ref / s[:, 0],
                      bounds=np.stack([lo, hi], axis=1), method="highs")
        if res.status == 2:
            return (f"no feasible field: the dual diverged; no per-tet mass inside [w_lo, w_hi] has these ten"
                    f" moments (an LP confirms it is infeasible); {head}")
        if res.status == 0:
            return (f"projection did not converge although a feasible field exists (LP found one):"
                    f" the target is at the edge of the feasible set or badly conditioned; {head}")
    except Exception as exc:  # pragma: no cover - diagnosis only
        return f"no feasible field found: the dual diverged; {head} (LP check failed: {exc})"
    return f"no feasible field found: the dual diverged; {head}"


# --- material fields --------------------------------------------------------------------------
def mass_bounds(volumes, bounds: MaterialBounds) -> tuple[np.ndarray, np.ndarray]:
    """Per-tet mass bounds [kg], each (T,): rho_min alpha_min V .. rho_max V (alpha optimised),
    or rho_min V .. rho_max V (alpha fixed at 1)."""
    V = np.asarray(volumes, dtype=np.float64)
    a_lo = bounds.alpha_min if bounds.optimise_alpha else 1.0
    return bounds.rho_min * a_lo * V, bounds.rho_max * V


def split_mass(w, field: MaterialField, volumes, bounds: MaterialBounds) -> MaterialField:
    """Turn per-tet masses ``w`` [kg] back into (rho, alpha), keeping E and nu of ``field``.

    Rule: alpha not optimised -> alpha = 1, rho = w / V. Alpha optimised -> keep each tet's
    alpha and set rho = w / (alpha V); where that leaves [rho_min, rho_max], rho is put on the
    bound it crossed and alpha = w / (rho V) takes up the rest (within [alpha_min, 1] whenever
    w is within ``mass_bounds``). Stiffness (alpha^3) changes only where density alone cannot.
    """
    V = np.asarray(volumes, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    lo, hi = mass_bounds(V, bounds)
    tol = 1e-12
    bad = (w < lo * (1 - tol)) | (w > hi * (1 + tol))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"w: mass of tet {i} = {w[i]:g} kg outside its bounds [{lo[i]:g}, {hi[i]:g}] kg")
    if not bounds.optimise_alpha:
        alpha = np.ones_like(w)
    else:
        alpha = field.alpha.copy()
        rho = w / (alpha * V)
        over, under = rho > bounds.rho_max, rho < bounds.rho_min
        alpha[over] = w[over] / (bounds.rho_max * V[over])
        alpha[under] = w[under] / (bounds.rho_min * V[under])
        alpha = np.clip(alpha, bounds.alpha_min, 1.0)  # rounding only (w checked above)
    rho = np.clip(w / (alpha * V), bounds.rho_min, bounds.rho_max)  # rounding only
    same = w == field.per_tet_mass(V)  # untouched tets keep their values bit for bit
    rho[same], alpha[same] = field.rho[same], field.alpha[same]
    return MaterialField(field.E.copy(), field.nu.copy(), rho, alpha,
                         None if field.viscosity is None else field.viscosity.copy())


def project_material_field(
    field: MaterialField, vertices, tets, bounds: MaterialBounds, m_ref, *, tol: float = 1e-12,
    A: np.ndarray | None = None, volumes: np.ndarray | None = None,
) -> tuple[MaterialField, MomentProjection]:
    """A field inside ``bounds`` whose ten moments equal ``m_ref``, and the projection's record.

    The mass per tet w = rho alpha V is projected (``project_moments``), then split back to rho
    and alpha (``split_mass``); E and nu are unchanged. The returned record's errors are those
    of the final field's own rho alpha V (``vertices`` (N, 3) [m], ``tets`` (T, 4)). A loop that
    projects often can pass the mesh's ``A`` (``moment_matrix``) and ``volumes`` (T,) [m^3] once.
    """
    from rbadv.mesh.tetmesh import signed_volumes

    T = np.shape(tets)[0]
    field.validate(bounds, num_tets=T)
    V = signed_volumes(np.asarray(vertices, np.float64), np.asarray(tets)) if volumes is None else \
        np.asarray(volumes, dtype=np.float64)
    if V.shape != (T,) or not (V > 0).all():
        raise ValueError("volumes: every tet must have positive volume (use rbadv.mesh.tetmesh.orient_tets), shape (T,)")
    A = moment_matrix(vertices, tets) if A is None else np.asarray(A, dtype=np.float64)
    lo, hi = mass_bounds(V, bounds)
    L = body_size(vertices)
    proj = project_moments(field.per_tet_mass(V), A, m_ref, lo, hi, length=L, tol=tol)
    out = split_mass(proj.w, field, V, bounds)
    out.validate(bounds)
    errs = relative_moment_errors(np.einsum("it,t->i", A, out.per_tet_mass(V)), m_ref, proj.scales)
    if not errs.max() <= tol:  # pragma: no cover - split_mass changes w by rounding only
        raise ValueError(f"projected field misses the moments after splitting rho/alpha: {errs.max():.3g}")
    proj.relative_errors = errs
    return out, proj
