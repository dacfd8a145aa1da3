"""Stable Neo-Hookean (Kim & Eberle, Dynamic Deformables, eq. 6.9), per linear tet.

Psi(F) = mu/2 (I2 - 3) - mu (J - 1) + lam/2 (J - 1)^2, with F = D_s D_m^-1,
J = det F, I2 = ||F||_F^2. Energy per tet: V * alpha^3 * Psi (SIMP stiffness scaling).
(mu, lam) come from (E, nu) through the Lamé remap of rbadv.sim.material.

Optional inversion barrier (``jhat`` > 0, SimOptions.inversion_barrier): Psi gains
bmod * b(J) (bmod per tet [Pa], default mu) with IPC's clamped log barrier in the volume ratio, b(J) = -(J - jhat)^2 ln(J / jhat)
for 0 < J < jhat (0 above, C^2 at jhat, +inf as J -> 0): a tet's stiffness resists its own
inversion, which stable Neo-Hookean (finite at J <= 0) does not. jhat = 0: the plain energy.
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
    vol = det3(dm) / 6.0
    return torch.linalg.inv(dm), vol


def deformation_gradient(q: torch.Tensor, tets: torch.Tensor, dm_inv: torch.Tensor) -> torch.Tensor:
    """F = D_s D_m^-1, shape (T, 3, 3)."""
    x = q[tets]
    ds = (x[:, 1:] - x[:, :1]).transpose(1, 2)
    return ds @ dm_inv


def det3(F: torch.Tensor) -> torch.Tensor:
    """det of a batch of 3x3 matrices by the triple product (torch.linalg.det's batched LU is
    far slower on small batches: docs/speed-accuracy.md)."""
    return (F[:, :, 0] * torch.linalg.cross(F[:, :, 1], F[:, :, 2], dim=-1)).sum(-1)


def cofactor(F: torch.Tensor) -> torch.Tensor:
    """dJ/dF = cof(F), shape (T, 3, 3)."""
    c0 = torch.linalg.cross(F[:, :, 1], F[:, :, 2], dim=-1)
    c1 = torch.linalg.cross(F[:, :, 2], F[:, :, 0], dim=-1)
    c2 = torch.linalg.cross(F[:, :, 0], F[:, :, 1], dim=-1)
    return torch.stack([c0, c1, c2], dim=2)


def volume_barrier(J: torch.Tensor, jhat: float):
    """(b, b', b'') of the inversion barrier at J (T,): zero at and above jhat (and for
    jhat = 0); +inf / NaN-free below 0 is the caller's to avoid (the line search keeps J > 0)."""
    zero = torch.zeros_like(J)
    if jhat <= 0:
        return zero, zero, zero
    on = J < jhat
    Js = torch.where(on, J, torch.full_like(J, jhat))  # the log's argument stays jhat where off
    d, lg = Js - jhat, torch.log(Js / jhat)
    b = -d * d * lg
    b1 = -2.0 * d * lg - d * d / Js
    b2 = -2.0 * lg - 4.0 * d / Js + d * d / (Js * Js)
    return torch.where(on, b, zero), torch.where(on, b1, zero), torch.where(on, b2, zero)


def energy_density(F, mu, lam, jhat: float = 0.0, bmod=None):
    """Psi per tet [Pa], shape (T,) (with the inversion barrier where jhat > 0)."""
    J = det3(F)
    I2 = (F * F).sum((1, 2))
    psi = 0.5 * mu * (I2 - 3.0) - mu * (J - 1.0) + 0.5 * lam * (J - 1.0) ** 2
    if jhat > 0:
        psi = psi + (mu if bmod is None else bmod) * volume_barrier(J, jhat)[0]
    return psi


def energy(q, tets, dm_inv, vol, mu, lam, stiff_scale, jhat: float = 0.0, bmod=None):
    """Total strain energy [J]; stiff_scale = alpha^3 per tet."""
    F = deformation_gradient(q, tets, dm_inv)
    return (vol * stiff_scale * energy_density(F, mu, lam, jhat, bmod)).sum()


def _vertex_matrix(dm_inv: torch.Tensor) -> torch.Tensor:
    """D (T, 4, 3) with dF_ij/dx_{a,i} = D[a, j]."""
    return torch.cat([-dm_inv.sum(1, keepdim=True), dm_inv], dim=1)


def gradient(q, tets, dm_inv, vol, mu, lam, stiff_scale, num_vertices: int, jhat: float = 0.0, bmod=None):
    """d(energy)/dq, shape (N, 3) [N]. Differentiable in mu, lam, stiff_scale, q."""
    F = deformation_gradient(q, tets, dm_inv)
    J = det3(F)
    dpsi_dJ = lam * (J - 1.0) - mu
    if jhat > 0:
        dpsi_dJ = dpsi_dJ + (mu if bmod is None else bmod) * volume_barrier(J, jhat)[1]
    P = mu[:, None, None] * F + dpsi_dJ[:, None, None] * cofactor(F)
    P = (vol * stiff_scale)[:, None, None] * P
    D = _vertex_matrix(dm_inv)
    g_loc = torch.einsum("tij,taj->tai", P, D)  # (T, 4, 3)
    out = torch.zeros(num_vertices, 3, dtype=q.dtype)
    out.index_add_(0, tets.reshape(-1), g_loc.reshape(-1, 3))
    return out


def _rotation_variant_svd(F: torch.Tensor):
    """F = U diag(S) V^T with U, V proper rotations (the sign goes into S[:, 2])."""
    U, S, Vh = torch.linalg.svd(F)
    V = Vh.transpose(1, 2).clone()
    U = U.clone()
    S = S.clone()
    fix = det3(U) < 0
    U[fix, :, 2] *= -1
    S[fix, 2] *= -1
    fix = det3(V) < 0
    V[fix, :, 2] *= -1
    S[fix, 2] *= -1
    return U, S, V


_R = 2.0**-0.5
_TWIST = torch.zeros(3, 3, 3, dtype=torch.float64)
_FLIP = torch.zeros(3, 3, 3, dtype=torch.float64)
for _n, (_a, _b) in enumerate(((1, 2), (0, 2), (0, 1))):
    _TWIST[_n, _a, _b], _TWIST[_n, _b, _a] = -_R, _R
    _FLIP[_n, _a, _b], _FLIP[_n, _b, _a] = _R, _R


def eigensystem(F, mu, lam, jhat: float = 0.0, bmod=None):
    """Analytic eigen-decomposition of d^2 Psi / dF^2 (Kim & Eberle, Dynamic Deformables §7):
    returns (Q (T, 9, 3, 3) eigenmatrices, eigenvalues (T, 9)), with
    H9 = sum_n lambda_n vec(Q_n) vec(Q_n)^T (row-major vec). Psi's J part f(J) enters through
    c = f'(J) and f''(J) (stable Neo-Hookean: lam (J - 1) - mu and lam; the barrier adds bmod b)."""
    T = F.shape[0]
    U, S, V = _rotation_variant_svd(F)
    s0, s1, s2 = S[:, 0], S[:, 1], S[:, 2]
    J = s0 * s1 * s2
    c = lam * (J - 1.0) - mu
    f2 = lam
    k = lam * (2.0 * J - 1.0) - mu  # c + J f2 (so written without the barrier: unchanged to the bit)
    if jhat > 0:
        _, b1, b2 = volume_barrier(J, jhat)
        bm = mu if bmod is None else bmod
        c, f2 = c + bm * b1, f2 + bm * b2
        k = c + J * f2
    A = torch.empty(T, 3, 3, dtype=F.dtype)
    A[:, 0, 0] = mu + f2 * (s1 * s2) ** 2
    A[:, 1, 1] = mu + f2 * (s0 * s2) ** 2
    A[:, 2, 2] = mu + f2 * (s0 * s1) ** 2
    A[:, 0, 1] = A[:, 1, 0] = s2 * k
    A[:, 0, 2] = A[:, 2, 0] = s1 * k
    A[:, 1, 2] = A[:, 2, 1] = s0 * k
    ea, va = torch.linalg.eigh(A)
    M = torch.cat([torch.diag_embed(va.transpose(1, 2)), _TWIST.expand(T, 3, 3, 3), _FLIP.expand(T, 3, 3, 3)], dim=1)
    lams = torch.cat([ea, mu[:, None] + c[:, None] * S, mu[:, None] - c[:, None] * S], dim=1)
    Q = torch.einsum("tij,tnjk,tlk->tnil", U, M, V)
    return Q, lams


def hessian_blocks(q, tets, dm_inv, vol, mu, lam, stiff_scale, *, project_psd: bool = True, jhat: float = 0.0,
                   bmod=None):
    """Per-tet 12x12 strain Hessians (T, 12, 12) in (vertex, xyz) order.

    ``project_psd``: each tet's Hessian is projected to PSD by clamping the negative
    eigenvalues of its analytic 9x9 eigensystem (``eigensystem``); B^T H9 B then stays
    PSD. ``False`` gives the exact Hessian (the adjoint uses it).
    """
    with torch.no_grad():
        F = deformation_gradient(q, tets, dm_inv)
        T = F.shape[0]
        D = _vertex_matrix(dm_inv)
        scale = vol * stiff_scale
        if project_psd:
            Q, lams = eigensystem(F, mu, lam, jhat, bmod)
            G = torch.einsum("tnij,taj->tnai", Q, D).reshape(T, 9, 12)
            w = lams.clamp_min(0.0) * scale[:, None]
            return torch.einsum("tnx,tn,tny->txy", G, w, G)
        J = det3(F)
        g = cofactor(F).reshape(-1, 9)  # row-major (i, j) -> 3 i + j
        HJ = torch.einsum("ilp,jmq,tpq->tijlm", _EPS, _EPS, F).reshape(T, 9, 9)
        f1, f2 = lam * (J - 1.0) - mu, lam
        if jhat > 0:
            _, b1, b2 = volume_barrier(J, jhat)
            bm = mu if bmod is None else bmod
            f1, f2 = f1 + bm * b1, f2 + bm * b2
        H = f1[:, None, None] * HJ
        H = H + f2[:, None, None] * g[:, :, None] * g[:, None, :]
        H = H + mu[:, None, None] * torch.eye(9, dtype=q.dtype)[None]
        H = H * scale[:, None, None]
        H12 = torch.einsum("taj,tijlm,tbm->taibl", D, H.reshape(T, 3, 3, 3, 3), D)
        return H12.reshape(T, 12, 12)
