"""The ten moments of mass of a tet mesh, and exact moment matching (DESIGN §6).

With a per-tet mass w_t = rho_t * alpha_t * V_t [kg] (density constant in each tet) the moments
are linear in w: m = A w, A of shape (10, T), in the order

    m0 [kg];  m1 = ∫rho x dV [kg m]: x, y, z;  m2 = ∫rho x xᵀ dV [kg m^2]: xx, yy, zz, xy, xz, yz.

Per tet with vertices x_a and s = Σ_a x_a: column (1, s/4, (Σ_a x_a x_aᵀ + s sᵀ)/20), exact for
linear tets. The inertia tensor follows as I = tr(m2) Id - m2 (about the mesh origin) or with m2
taken about the centre of mass.

``project_moments`` finds the per-tet mass closest to a given one (least squares) whose ten
moments equal a target exactly, inside per-tet bounds; ``project_material_field`` does the
same for a ``MaterialField``. ``moment_penalty`` is the paper's soft alternative.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from rbadv.material_field import MaterialBounds, MaterialField

MOMENT_NAMES = ("m0", "m1_x", "m1_y", "m1_z", "m2_xx", "m2_yy", "m2_zz", "m2_xy", "m2_xz", "m2_yz")
"""names of the ten moments, in the order of ``moment_matrix``'s rows"""

_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))  # m2 entries, in order

MomentMode = Literal["project", "penalty", "none"]
MOMENT_MODES = ("project", "penalty", "none")


# --- moments ----------------------------------------------------------------------------------
def moment_matrix(vertices, tets) -> np.ndarray:
    """A, shape (10, T) float64, with m = A w for a per-tet mass w [kg], shape (T,).

    ``vertices`` (N, 3) [m], ``tets`` (T, 4) int. Rows: m0, m1 (x y z) [m], m2 (xx yy zz xy xz
    yz) [m^2] per unit mass of each tet.
    """
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(tets)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices: expected shape (N, 3), got {v.shape}")
    if t.ndim != 2 or t.shape[1] != 4:
        raise ValueError(f"tets: expected shape (T, 4), got {t.shape}")
    if not np.isfinite(v).all():
        raise ValueError("vertices: contains NaN or Inf (allowed: finite values)")
    x = v[t]  # (T, 4, 3)
    s = x.sum(axis=1)  # (T, 3)
    A = np.empty((10, t.shape[0]))
    A[0] = 1.0
    A[1:4] = (s / 4.0).T
    for k, (i, j) in enumerate(_PAIRS):
        A[4 + k] = (np.einsum("ta,ta->t", x[:, :, i], x[:, :, j]) + s[:, i] * s[:, j]) / 20.0
    return A


def moments(vertices, tets, w) -> np.ndarray:
    """The ten moments, shape (10,): m0 [kg], m1 [kg m] (3), m2 [kg m^2] (6); ``w`` (T,) [kg]."""
    w = np.asarray(w, dtype=np.float64)
    if w.shape != (np.shape(tets)[0],):
        raise ValueError(f"w: expected shape ({np.shape(tets)[0]},) (mass per tet), got {w.shape}")
    if not np.isfinite(w).all():
        raise ValueError("w: contains NaN or Inf (allowed: finite masses)")
    return moment_matrix(vertices, tets) @ w


def _check_m(m) -> np.ndarray:
    m = np.asarray(m, dtype=np.float64)
    if m.shape != (10,):
        raise ValueError(f"moments: expected shape (10,) (m0, m1 x3, m2 x6), got {m.shape}")
    if not np.isfinite(m).all():
        raise ValueError("moments: contains NaN or Inf (allowed: finite values)")
    if not m[0] > 0:
        raise ValueError(f"moments.m0: mass must be > 0 kg, got {m[0]:g}")
    return m


def second_moment_matrix(m) -> np.ndarray:
    """m2 = ∫rho x xᵀ dV about the origin as a symmetric (3, 3) matrix [kg m^2]."""
    m = _check_m(m)
    S = np.empty((3, 3))
    for k, (i, j) in enumerate(_PAIRS):
        S[i, j] = S[j, i] = m[4 + k]
    return S


def centre_of_mass(m) -> np.ndarray:
    """c = m1 / m0 [m], shape (3,)."""
    m = _check_m(m)
    return m[1:4] / m[0]


def inertia_about_origin(m) -> np.ndarray:
    """Inertia tensor about the mesh origin, (3, 3) [kg m^2]: tr(m2) Id - m2 (the paper's Table 1)."""
    S = second_moment_matrix(m)
    return np.trace(S) * np.eye(3) - S


def inertia_about_com(m) -> np.ndarray:
    """Inertia tensor about the centre of mass, world axes, (3, 3) [kg m^2]."""
    m = _check_m(m)
    c = m[1:4] / m[0]
    S = second_moment_matrix(m) - m[0] * np.outer(c, c)
    return np.trace(S) * np.eye(3) - S


def principal_axes(inertia) -> tuple[np.ndarray, np.ndarray]:
    """(eigenvalues ascending (3,) [kg m^2], R (3, 3) rotation with det +1, columns the axes),
    so that inertia = R diag(eigenvalues) Rᵀ."""
    I = np.asarray(inertia, dtype=np.float64)
    if I.shape != (3, 3) or not np.isfinite(I).all():
        raise ValueError(f"inertia: expected a finite (3, 3) matrix, got shape {I.shape}")
    vals, R = np.linalg.eigh(0.5 * (I + I.T))
    if np.linalg.det(R) < 0:
        R[:, 2] = -R[:, 2]
    return vals, R


def body_size(vertices) -> float:
    """L = max_v ‖x_v‖ [m], the radius of the smallest origin-centred ball holding the body.

    |m1_i| <= m0 L and |m2_ij| <= m0 L^2, so (m0, m0 L, m0 L^2) are the moments' natural scales.
    """
    v = np.asarray(vertices, dtype=np.float64)
    L = float(np.sqrt((v * v).sum(axis=1).max()))
    if not (L > 0 and np.isfinite(L)):
        raise ValueError(f"vertices: body size must be finite and > 0, got {L}")
    return L


def moment_scales(m0: float, length: float) -> np.ndarray:
    """(10,) scales of the moments: m0 [kg], m0 L (3) [kg m], m0 L^2 (6) [kg m^2]."""
    return float(m0) * np.array([1.0] + [length] * 3 + [length**2] * 6)


def relative_moment_errors(m, m_ref, scales) -> np.ndarray:
    """|m - m_ref| / scales, shape (10,)."""
    return np.abs(np.asarray(m, np.float64) - np.asarray(m_ref, np.float64)) / np.asarray(scales, np.float64)


def _length_from_matrix(A: np.ndarray) -> float:
    """A body size [m] read off A alone: sqrt(max over tets of the mean ‖x‖² in the tet)."""
    return float(np.sqrt(A[4:7].sum(axis=0).max()))


def _recentring_matrix(centre: np.ndarray, length: float) -> np.ndarray:
    """G (10, 10): moments about the origin -> moments about ``centre`` in units of ``length``
    (an invertible linear map, so G A w = G m_ref has the same solutions as A w = m_ref)."""
    c = centre
    G = np.zeros((10, 10))
    G[0, 0] = 1.0
    for i in range(3):
        G[1 + i, 1 + i] = 1.0 / length
        G[1 + i, 0] = -c[i] / length
    for k, (i, j) in enumerate(_PAIRS):
        r = 4 + k
        G[r, r] = 1.0
        G[r, 1 + j] -= c[i]
        G[r, 1 + i] -= c[j]
        G[r, 0] += c[i] * c[j]
        G[r] /= length**2
    return G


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
    # numpy's threaded OpenBLAS stalled for milliseconds on a busy 2-core machine (a 13k-long ddot
    # took ~7 ms): the loop below uses einsum, which never spawns threads, for its O(T) vector products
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
                            num_free=int(((w > lo) & (w < hi)).sum()))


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
    return MaterialField(field.E.copy(), field.nu.copy(), rho, alpha)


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
    from rbadv.mesh import signed_volumes

    T = np.shape(tets)[0]
    field.validate(bounds, num_tets=T)
    V = signed_volumes(np.asarray(vertices, np.float64), np.asarray(tets)) if volumes is None else \
        np.asarray(volumes, dtype=np.float64)
    if V.shape != (T,) or not (V > 0).all():
        raise ValueError("volumes: every tet must have positive volume (use rbadv.mesh.orient_tets), shape (T,)")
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


# --- the soft alternative ---------------------------------------------------------------------
def moment_penalty(w, A, m_ref, scales, coefficient: float = 1.0):
    """The paper's soft constraint: coefficient * Σ_i ((A w - m_ref)_i / scale_i)², a torch scalar.

    ``w``: (T,) float64 torch tensor [kg] (gradients flow); ``A`` (10, T), ``m_ref`` (10,),
    ``scales`` (10,) as numpy arrays or tensors; ``coefficient`` >= 0 [-].
    """
    import torch

    if not isinstance(w, torch.Tensor):
        raise ValueError(f"w: expected a torch.Tensor, got {type(w).__name__}")
    if not (coefficient >= 0 and np.isfinite(coefficient)):
        raise ValueError(f"coefficient: expected a finite number >= 0, got {coefficient}")
    A_t = torch.as_tensor(A, dtype=torch.float64)
    if w.shape != (A_t.shape[1],):
        raise ValueError(f"w: expected shape ({A_t.shape[1]},) (mass per tet), got {tuple(w.shape)}")
    if not bool(torch.isfinite(w).all()):
        raise ValueError("w: contains NaN or Inf (allowed: finite masses)")
    r = (A_t @ w - torch.as_tensor(m_ref, dtype=torch.float64)) / torch.as_tensor(scales, dtype=torch.float64)
    return coefficient * (r * r).sum()


@dataclass
class MomentModeResult:
    """Result of ``apply_moment_mode``."""

    field: object
    """the (possibly projected) field: a MaterialField, or a dict of torch tensors like the input"""
    penalty: object
    """penalty to add to the loss: a torch scalar for torch input, else a float (0 unless 'penalty')"""
    max_relative_error: float
    """largest |m - m_ref| / scale of the returned field"""


def apply_moment_mode(
    field, mode: MomentMode, *, vertices, tets, bounds: MaterialBounds, m_ref, coefficient: float = 1.0
) -> MomentModeResult:
    """Keep a field's moments at ``m_ref`` by ``mode``: 'project' (exact, ``project_material_field``),
    'penalty' (``moment_penalty`` with ``coefficient``) or 'none'.

    ``field``: a MaterialField, or a dict {'E', 'nu', 'rho', 'alpha'} of (T,) float64 torch
    tensors (as from ``from_normalised_torch``). For torch input 'project' returns detached
    tensors (the projection is the non-differentiable step of projected gradient descent: apply
    it after an optimiser step), 'penalty' a differentiable penalty.
    """
    if mode not in MOMENT_MODES:
        raise ValueError(f"mode: got {mode!r}, allowed: {MOMENT_MODES}")
    from rbadv.mesh import signed_volumes

    V = signed_volumes(np.asarray(vertices, np.float64), np.asarray(tets))
    A = moment_matrix(vertices, tets)
    m_ref = _check_m(m_ref)
    scales = moment_scales(m_ref[0], body_size(vertices))
    is_torch = isinstance(field, dict)
    if is_torch:
        import torch

        np_field = MaterialField(*(field[k].detach().cpu().numpy() for k in ("E", "nu", "rho", "alpha")))
    else:
        np_field = field
    if mode == "project":
        out, proj = project_material_field(np_field, vertices, tets, bounds, m_ref)
        if is_torch:
            ref = field["E"]
            out = {k: torch.as_tensor(getattr(out, k), dtype=torch.float64, device=ref.device)
                   for k in ("E", "nu", "rho", "alpha")}
            return MomentModeResult(out, torch.zeros((), dtype=torch.float64), proj.max_relative_error)
        return MomentModeResult(out, 0.0, proj.max_relative_error)
    err = float(relative_moment_errors(A @ np_field.per_tet_mass(V), m_ref, scales).max())
    if is_torch:
        if mode == "none":
            return MomentModeResult(field, torch.zeros((), dtype=torch.float64), err)
        w = field["rho"] * field["alpha"] * torch.as_tensor(V, dtype=torch.float64)
        return MomentModeResult(field, moment_penalty(w, A, m_ref, scales, coefficient), err)
    if mode == "none":
        return MomentModeResult(field, 0.0, err)
    import torch

    w = torch.as_tensor(np_field.per_tet_mass(V))
    return MomentModeResult(field, float(moment_penalty(w, A, m_ref, scales, coefficient)), err)
