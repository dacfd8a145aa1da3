"""Kelvin-Voigt material damping on the Green strain's rate, per linear tet (DESIGN §3).

Per tet with rest volume V, shear viscosity eta [Pa s] (SIMP: x alpha^3, as the stiffness) and
Green strain E(F) = 1/2 (F^T F - I), the viscous second Piola stress is S_v = 2 eta E_dot and
the dissipation rate 2 eta ||E_dot||^2 V [W] (HOBAK's GREEN_DAMPING, the psi-only case of
PolyFEM's ``ViscousDamping``). The rate is the BDF combination of the strains themselves,

    E_dot(q) = (a0 E(q) - a1 E(q_n) + a2 E(q_{n-1})) / h  =  k E(q) + B,   k = a0 / h,

not of F: it is exactly zero for any rigid motion at any step (a rotation leaves E unchanged),
so a free spinning body keeps its energy. The step's potential is the pseudo-potential

    D(q) = sum_t c_t ||E_dot||^2 / k,   c_t = V alpha^3 eta,

whose gradient is the viscous force, sum_t P_v : dF/dq with P_v = 2 c_t F E_dot (weighted by the
BDF weight like every physical term). Its Hessian in a displacement dx (dF = D_s(dx) D_m^-1) is
2 c_t (tr(dF E_dot dF^T) + k ||sym(F^T dF)||^2): the second part is PSD, the first is made so
for Newton by clamping E_dot's negative eigenvalues (``project``); the adjoint uses it exact.

The numba kernels serve the forward; ``gradient_torch`` is the differentiable reference the
adjoint's residual uses (in q_{n+1}, q_n, q_{n-1}, eta and alpha).
"""
from __future__ import annotations

import numpy as np
import torch
from numba import njit

from rbadv.sim.energies.nh_kernels import _deformation, _jacobi_eig


@njit(cache=True)
def green_strains(q, tets, dm_inv):
    """E = 1/2 (F^T F - I) per tet, (T, 3, 3)."""
    T = tets.shape[0]
    out = np.empty((T, 3, 3))
    F = np.empty((3, 3))
    for t in range(T):
        _deformation(q, tets, dm_inv, t, F)
        for r in range(3):
            for c in range(3):
                out[t, r, c] = 0.5 * (F[0, r] * F[0, c] + F[1, r] * F[1, c] + F[2, r] * F[2, c]
                                      - (1.0 if r == c else 0.0))
    return out


def history(q_n, q_prev, tets, dm_inv, coefficients, h):
    """B = (-a1 E(q_n) + a2 E(q_{n-1})) / h per tet (T, 3, 3) [1/s] and k = a0 / h [1/s]."""
    a0, a1, a2 = coefficients
    B = (-a1 / h) * green_strains(q_n, tets, dm_inv)
    if a2 != 0.0:
        B += (a2 / h) * green_strains(q_prev, tets, dm_inv)
    return B, a0 / h


@njit(cache=True, inline="always")
def _rate(q, tets, dm_inv, B, k, t, F, R):
    """F of tet t and its strain rate R = k E(F) + B[t]."""
    _deformation(q, tets, dm_inv, t, F)
    for r in range(3):
        for c in range(3):
            R[r, c] = k * 0.5 * (F[0, r] * F[0, c] + F[1, r] * F[1, c] + F[2, r] * F[2, c]
                                 - (1.0 if r == c else 0.0)) + B[t, r, c]


@njit(cache=True)
def energy(q, tets, dm_inv, coef, B, k):
    """D(q) = sum_t coef_t ||E_dot||^2 / k [J]."""
    F = np.empty((3, 3))
    R = np.empty((3, 3))
    e = 0.0
    for t in range(tets.shape[0]):
        if coef[t] == 0.0:
            continue
        _rate(q, tets, dm_inv, B, k, t, F, R)
        s = 0.0
        for r in range(3):
            for c in range(3):
                s += R[r, c] * R[r, c]
        e += coef[t] * s / k
    return e


@njit(cache=True)
def power(q, tets, dm_inv, coef, B, k):
    """The dissipation rate sum_t 2 coef_t ||E_dot||^2 [W] at q."""
    return 2.0 * k * energy(q, tets, dm_inv, coef, B, k)


@njit(cache=True)
def work(q1, q_n, tets, dm_inv, coef, B, k):
    """The viscous stress's work on the step's strain increment, sum_t 2 coef_t E_dot(q1) :
    (E(q1) - E(q_n)) [J]: what a step dissipates (its energy balance's term)."""
    F = np.empty((3, 3))
    R = np.empty((3, 3))
    F0 = np.empty((3, 3))
    w = 0.0
    for t in range(tets.shape[0]):
        if coef[t] == 0.0:
            continue
        _rate(q1, tets, dm_inv, B, k, t, F, R)
        _deformation(q_n, tets, dm_inv, t, F0)
        s = 0.0
        for r in range(3):
            for c in range(3):
                d = 0.5 * (F[0, r] * F[0, c] + F[1, r] * F[1, c] + F[2, r] * F[2, c]
                           - F0[0, r] * F0[0, c] - F0[1, r] * F0[1, c] - F0[2, r] * F0[2, c])
                s += R[r, c] * d
        w += 2.0 * coef[t] * s
    return w


@njit(cache=True, inline="always")
def _local_gradient(F, R, ct, dm_inv, t, P, g):
    """g (4, 3) = dD_t/dx of the tet's vertices; P = 2 ct F R (scratch out)."""
    for i in range(3):
        for j in range(3):
            P[i, j] = 2.0 * ct * (F[i, 0] * R[0, j] + F[i, 1] * R[1, j] + F[i, 2] * R[2, j])
    for i in range(3):
        s = 0.0
        for a in range(3):
            v = P[i, 0] * dm_inv[t, a, 0] + P[i, 1] * dm_inv[t, a, 1] + P[i, 2] * dm_inv[t, a, 2]
            g[a + 1, i] = v
            s += v
        g[0, i] = -s


@njit(cache=True)
def gradient(q, tets, dm_inv, coef, B, k, out):
    """out (N, 3) += dD/dq."""
    F = np.empty((3, 3))
    R = np.empty((3, 3))
    P = np.empty((3, 3))
    g = np.empty((4, 3))
    for t in range(tets.shape[0]):
        if coef[t] == 0.0:
            continue
        _rate(q, tets, dm_inv, B, k, t, F, R)
        _local_gradient(F, R, coef[t], dm_inv, t, P, g)
        for a in range(4):
            for i in range(3):
                out[tets[t, a], i] += g[a, i]


@njit(cache=True)
def gradient_and_hessian(q, tets, dm_inv, coef, B, k, weight, block_pos, grad, data, project):
    """grad (N, 3) += dD/dq; data (nnz + 1,) += weight x the per-tet Hessian blocks (E_dot's
    negative eigenvalues clamped in the tr(dF E_dot dF^T) part if ``project``), in the Pattern's
    (vertex, xyz) block order through ``block_pos`` (T, 144)."""
    F = np.empty((3, 3))
    R = np.empty((3, 3))
    P = np.empty((3, 3))
    A = np.empty((3, 3))
    W = np.empty((3, 3))
    FFt = np.empty((3, 3))
    g = np.empty((4, 3))
    D = np.empty((4, 3))
    u = np.empty((4, 3))
    for t in range(tets.shape[0]):
        ct = coef[t]
        if ct == 0.0:
            continue
        _rate(q, tets, dm_inv, B, k, t, F, R)
        _local_gradient(F, R, ct, dm_inv, t, P, g)
        for a in range(4):
            for i in range(3):
                grad[tets[t, a], i] += g[a, i]
        if project:  # R <- its PSD part
            for r in range(3):
                for c in range(3):
                    A[r, c] = R[r, c]
            _jacobi_eig(A, W)
            for r in range(3):
                for c in range(3):
                    s = 0.0
                    for m in range(3):
                        lm = A[m, m]
                        if lm > 0.0:
                            s += W[r, m] * lm * W[c, m]
                    R[r, c] = s
        for c in range(3):  # D[a] = g_a: dF/dx_a = e_r g_a^T
            s = 0.0
            for a in range(3):
                D[a + 1, c] = dm_inv[t, a, c]
                s += dm_inv[t, a, c]
            D[0, c] = -s
        for a in range(4):
            for r in range(3):
                u[a, r] = F[r, 0] * D[a, 0] + F[r, 1] * D[a, 1] + F[r, 2] * D[a, 2]
        for r in range(3):
            for s_ in range(3):
                FFt[r, s_] = F[r, 0] * F[s_, 0] + F[r, 1] * F[s_, 1] + F[r, 2] * F[s_, 2]
        c2 = 2.0 * ct * weight
        for a in range(4):
            for b in range(4):
                Gab = D[a, 0] * D[b, 0] + D[a, 1] * D[b, 1] + D[a, 2] * D[b, 2]
                Rab = 0.0
                for m in range(3):
                    Rab += D[a, m] * (R[m, 0] * D[b, 0] + R[m, 1] * D[b, 1] + R[m, 2] * D[b, 2])
                for r in range(3):
                    for s_ in range(3):
                        h = 0.5 * k * (FFt[r, s_] * Gab + u[b, r] * u[a, s_])
                        if r == s_:
                            h += Rab
                        data[block_pos[t, 12 * (3 * a + r) + 3 * b + s_]] += c2 * h


@njit(cache=True)
def gradient_history_vjp(q1, q_n, q_prev, y, tets, dm_inv, coef, a0, a1, a2, h, out_n, out_p, out_coef):
    """y^T d(dD/dq at q1)/d(q_n, q_{n-1}, coef): out_n, out_p (N, 3) += and out_coef (T,) =.

    Per tet y^T g_t = 2 c <R, G> with R the strain rate and G = F1^T L, L the deformation gradient
    of y (the map F takes q by); R's history part -a1 E(F_n) / h + a2 E(F_{n-1}) / h gives
    dF_n = F_n A_n with A_n = 2 c (-a1 / h) sym G (and a2 / h for q_{n-1}); q_prev is read only
    when a2 != 0."""
    F1 = np.empty((3, 3))
    Fn = np.empty((3, 3))
    Fp = np.empty((3, 3))
    L = np.empty((3, 3))
    S = np.empty((3, 3))
    Gq = np.empty((3, 3))
    for t in range(tets.shape[0]):
        _deformation(q1, tets, dm_inv, t, F1)
        _deformation(q_n, tets, dm_inv, t, Fn)
        if a2 != 0.0:
            _deformation(q_prev, tets, dm_inv, t, Fp)
        _deformation(y, tets, dm_inv, t, L)
        rg = 0.0
        for r in range(3):
            for c in range(3):
                e1 = F1[0, r] * F1[0, c] + F1[1, r] * F1[1, c] + F1[2, r] * F1[2, c]
                en = Fn[0, r] * Fn[0, c] + Fn[1, r] * Fn[1, c] + Fn[2, r] * Fn[2, c]
                R = a0 * e1 - a1 * en
                if a2 != 0.0:
                    R += a2 * (Fp[0, r] * Fp[0, c] + Fp[1, r] * Fp[1, c] + Fp[2, r] * Fp[2, c])
                R = 0.5 * (R - (a0 - a1 + a2) * (1.0 if r == c else 0.0)) / h
                G_rc = F1[0, r] * L[0, c] + F1[1, r] * L[1, c] + F1[2, r] * L[2, c]
                G_cr = F1[0, c] * L[0, r] + F1[1, c] * L[1, r] + F1[2, c] * L[2, r]
                S[r, c] = 0.5 * (G_rc + G_cr)
                rg += R * G_rc
        out_coef[t] = 2.0 * rg
        ct = coef[t]
        for which in range(2):
            if which == 1 and a2 == 0.0:
                break
            Fh = Fn if which == 0 else Fp
            out = out_n if which == 0 else out_p
            f = 2.0 * ct * ((-a1) if which == 0 else a2) / h
            if f == 0.0:
                continue
            for i in range(3):
                for j in range(3):
                    Gq[i, j] = f * (Fh[i, 0] * S[0, j] + Fh[i, 1] * S[1, j] + Fh[i, 2] * S[2, j])
            for i in range(3):
                acc = 0.0
                for a in range(3):
                    v = Gq[i, 0] * dm_inv[t, a, 0] + Gq[i, 1] * dm_inv[t, a, 1] + Gq[i, 2] * dm_inv[t, a, 2]
                    out[tets[t, a + 1], i] += v
                    acc += v
                out[tets[t, 0], i] -= acc


# ------------------------------------------------------------------------------ torch reference
def _green(q, tets, dm_inv):
    x = q[tets]
    F = (x[:, 1:] - x[:, :1]).transpose(1, 2) @ dm_inv
    eye = torch.eye(3, dtype=q.dtype)
    return F, 0.5 * (F.transpose(1, 2) @ F - eye)


def gradient_torch(q1, q_n, q_prev, coefficients, h, tets, dm_inv, coef, num_vertices: int) -> torch.Tensor:
    """dD/dq at q1, (N, 3) [N]; differentiable in q1, q_n, q_prev (None for BDF-1) and coef (T,)
    (= V alpha^3 eta)."""
    a0, a1, a2 = coefficients
    F1, E1 = _green(q1, tets, dm_inv)
    rate = a0 * E1 - a1 * _green(q_n, tets, dm_inv)[1]
    if a2 != 0.0:
        rate = rate + a2 * _green(q_prev, tets, dm_inv)[1]
    rate = rate / h
    P = 2.0 * coef[:, None, None] * (F1 @ rate)
    D = torch.cat([-dm_inv.sum(1, keepdim=True), dm_inv], dim=1)  # (T, 4, 3)
    g_loc = torch.einsum("tij,taj->tai", P, D)
    out = torch.zeros(num_vertices, 3, dtype=q1.dtype)
    out.index_add_(0, tets.reshape(-1), g_loc.reshape(-1, 3))
    return out
