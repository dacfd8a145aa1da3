"""Stable Neo-Hookean (Kim & Eberle, Dynamic Deformables, eq. 6.9), per linear tet.

Psi(F) = mu/2 (I2 - 3) - mu (J - 1) + lam/2 (J - 1)^2, with F = D_s D_m^-1,
J = det F, I2 = ||F||_F^2. Energy per tet: V * alpha^3 * Psi (SIMP stiffness scaling).
(mu, lam) come from (E, nu) through the Lamé remap of rbadv.materials.
"""
from __future__ import annotations

import torch

_EPS = torch.zeros(3, 3, 3, dtype=torch.float64)
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPS[_i, _j, _k] = 1.0
    _EPS[_i, _k, _j] = -1.0


def rest_shape_inverse(rest: torch.Tensor, tets: torch.Tensor):
    """(D_m^-1 (T, 3, 3), rest volumes V (T,) [m^3]) from rest positions (N, 3)."""
    x = rest[tets]
    dm = (x[:, 1:] - x[:, :1]).transpose(1, 2)  # columns x_k - x_0
    vol = torch.linalg.det(dm) / 6.0
    return torch.linalg.inv(dm), vol


def deformation_gradient(q: torch.Tensor, tets: torch.Tensor, dm_inv: torch.Tensor) -> torch.Tensor:
    """F = D_s D_m^-1, shape (T, 3, 3)."""
    x = q[tets]
    ds = (x[:, 1:] - x[:, :1]).transpose(1, 2)
    return ds @ dm_inv


def cofactor(F: torch.Tensor) -> torch.Tensor:
    """dJ/dF = cof(F), shape (T, 3, 3)."""
    c0 = torch.linalg.cross(F[:, :, 1], F[:, :, 2], dim=-1)
    c1 = torch.linalg.cross(F[:, :, 2], F[:, :, 0], dim=-1)
    c2 = torch.linalg.cross(F[:, :, 0], F[:, :, 1], dim=-1)
    return torch.stack([c0, c1, c2], dim=2)


def energy_density(F, mu, lam):
    """Psi per tet [Pa], shape (T,)."""
    J = torch.linalg.det(F)
    I2 = (F * F).sum((1, 2))
    return 0.5 * mu * (I2 - 3.0) - mu * (J - 1.0) + 0.5 * lam * (J - 1.0) ** 2


def energy(q, tets, dm_inv, vol, mu, lam, stiff_scale):
    """Total strain energy [J]; stiff_scale = alpha^3 per tet."""
    F = deformation_gradient(q, tets, dm_inv)
    return (vol * stiff_scale * energy_density(F, mu, lam)).sum()


def _vertex_matrix(dm_inv: torch.Tensor) -> torch.Tensor:
    """D (T, 4, 3) with dF_ij/dx_{a,i} = D[a, j]."""
    return torch.cat([-dm_inv.sum(1, keepdim=True), dm_inv], dim=1)


def gradient(q, tets, dm_inv, vol, mu, lam, stiff_scale, num_vertices: int):
    """d(energy)/dq, shape (N, 3) [N]. Differentiable in mu, lam, stiff_scale, q."""
    F = deformation_gradient(q, tets, dm_inv)
    J = torch.linalg.det(F)
    P = mu[:, None, None] * F + (lam * (J - 1.0) - mu)[:, None, None] * cofactor(F)
    P = (vol * stiff_scale)[:, None, None] * P
    D = _vertex_matrix(dm_inv)
    g_loc = torch.einsum("tij,taj->tai", P, D)  # (T, 4, 3)
    out = torch.zeros(num_vertices, 3, dtype=q.dtype)
    out.index_add_(0, tets.reshape(-1), g_loc.reshape(-1, 3))
    return out


def hessian_blocks(q, tets, dm_inv, vol, mu, lam, stiff_scale, *, psd_shift=None):
    """Per-tet 12x12 Hessians (T, 12, 12) in (vertex, xyz) order, and det F per tet.

    PSD projection (``psd_shift`` not None): a tet's 9x9 dP/dF Hessian H9 is replaced by
    its eigenvalue-clamped projection unless H9 + psd_shift[t] * I is positive definite
    (tested by a batched Cholesky, ~4 ms for 9k tets). The shift is chosen by the caller
    so that a tet it leaves alone has an element incremental-potential Hessian
    (mass block + weighted strain block) that is still PSD — see
    ``rbadv.sim.assembly.psd_shift`` — so the assembled matrix is SPD. ``psd_shift=0``
    projects every indefinite tet; ``None`` projects nothing (the exact Hessian).
    """
    with torch.no_grad():
        F = deformation_gradient(q, tets, dm_inv)
        J = torch.linalg.det(F)
        g = cofactor(F).reshape(-1, 9)  # row-major (i, j) -> 3 i + j
        T = F.shape[0]
        HJ = torch.einsum("ilp,jmq,tpq->tijlm", _EPS, _EPS, F).reshape(T, 9, 9)
        H = (lam * (J - 1.0) - mu)[:, None, None] * HJ
        H = H + lam[:, None, None] * g[:, :, None] * g[:, None, :]
        H = H + mu[:, None, None] * torch.eye(9, dtype=q.dtype)[None]
        if psd_shift is not None:
            eye = torch.eye(9, dtype=q.dtype)[None]
            _, info = torch.linalg.cholesky_ex(H + (psd_shift + 1e-300)[:, None, None] * eye)
            bad = torch.nonzero(info != 0).flatten()
            if len(bad):
                evals, evecs = torch.linalg.eigh(H[bad])
                H[bad] = (evecs * evals.clamp_min(0.0)[:, None, :]) @ evecs.transpose(1, 2)
        H = H * (vol * stiff_scale)[:, None, None]
        D = _vertex_matrix(dm_inv)
        H12 = torch.einsum("taj,tijlm,tbm->taibl", D, H.reshape(T, 3, 3, 3, 3), D)
        return H12.reshape(T, 12, 12), J
