"""The ten moments of mass of a tet mesh, and exact moment matching (DESIGN §6).

With a per-tet mass w_t = rho_t * alpha_t * V_t [kg] (density constant in each tet) the moments
are linear in w: m = A w, A of shape (10, T), in the order

    m0 [kg];  m1 = ∫rho x dV [kg m]: x, y, z;  m2 = ∫rho x xᵀ dV [kg m^2]: xx, yy, zz, xy, xz, yz.

Per tet with vertices x_a and s = Σ_a x_a: column (1, s/4, (Σ_a x_a x_aᵀ + s sᵀ)/20), exact for
linear tets. The inertia tensor follows as I = tr(m2) Id - m2 (about the mesh origin) or with m2
taken about the centre of mass.

Keeping a field's moments: exactly, by the projection of
``rbadv.moments.projection`` (``project_moments``, ``project_material_field``), or softly, by
``moment_penalty``, the paper's alternative.
"""
from __future__ import annotations

from typing import Literal

import numpy as np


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
