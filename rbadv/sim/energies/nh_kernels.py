"""Compiled per-tet kernels of stable Neo-Hookean for the forward Newton loop (numba).

The torch functions of ``neo_hookean`` are the differentiable reference (the adjoint
uses them); these kernels compute the same energy, gradient and PSD-projected Hessian in
one pass per tet with no temporaries, and scatter the Hessian straight into the CSC data
array of ``assembly.Pattern``. The projection is the analytic eigensystem of Kim & Eberle
(Dynamic Deformables §7) from a 3x3 SVD by cyclic Jacobi on F^T F (rotation-variant: U, V
proper rotations, the sign in the last singular value); negative eigenvalues are clamped.
The optional inversion barrier (``jhat`` > 0: bmod b(J), see ``neo_hookean``) enters the J part
of Psi, so the same eigensystem carries it; ``inversion_free_step`` is its line-search bound.
Tested against the torch functions (tests/sim/test_neo_hookean.py).
"""
from __future__ import annotations

import math

import numpy as np
from numba import get_num_threads, njit, prange

_R = 1.0 / math.sqrt(2.0)
PARALLEL_MIN_TETS = 2000
"""with numba's threads > 1 (the thread policy's count), meshes from this size compute their tets'
blocks in parallel and scatter them in tet order: the same sums as the serial pass, bit for bit"""


@njit(cache=True, inline="always")
def _deformation(q, tets, dm_inv, t, F):
    i0, i1, i2, i3 = tets[t, 0], tets[t, 1], tets[t, 2], tets[t, 3]
    for r in range(3):
        d1 = q[i1, r] - q[i0, r]
        d2 = q[i2, r] - q[i0, r]
        d3 = q[i3, r] - q[i0, r]
        for c in range(3):
            F[r, c] = d1 * dm_inv[t, 0, c] + d2 * dm_inv[t, 1, c] + d3 * dm_inv[t, 2, c]


@njit(cache=True, inline="always")
def _det(F):
    return (F[0, 0] * (F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1]) - F[0, 1] * (F[1, 0] * F[2, 2] - F[1, 2] * F[2, 0])
            + F[0, 2] * (F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]))


@njit(cache=True, inline="always")
def _cofactor(F, C):
    C[0, 0] = F[1, 1] * F[2, 2] - F[1, 2] * F[2, 1]
    C[0, 1] = F[1, 2] * F[2, 0] - F[1, 0] * F[2, 2]
    C[0, 2] = F[1, 0] * F[2, 1] - F[1, 1] * F[2, 0]
    C[1, 0] = F[0, 2] * F[2, 1] - F[0, 1] * F[2, 2]
    C[1, 1] = F[0, 0] * F[2, 2] - F[0, 2] * F[2, 0]
    C[1, 2] = F[0, 1] * F[2, 0] - F[0, 0] * F[2, 1]
    C[2, 0] = F[0, 1] * F[1, 2] - F[0, 2] * F[1, 1]
    C[2, 1] = F[0, 2] * F[1, 0] - F[0, 0] * F[1, 2]
    C[2, 2] = F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]


@njit(cache=True, inline="always")
def _deformation_cofactor_det(q, tets, dm_inv, t, F, C):
    """F and its cofactor C of tet t into F, C; returns det F."""
    _deformation(q, tets, dm_inv, t, F)
    _cofactor(F, C)
    return _det(F)


@njit(cache=True, inline="always")
def _inner(A, B):
    """sum_rc A[r, c] B[r, c] of two 3x3 matrices (row-major order)."""
    s = 0.0
    for r in range(3):
        for c in range(3):
            s += A[r, c] * B[r, c]
    return s


@njit(cache=True, inline="always")
def _barrier(J, jhat):
    """(b, b', b'') of the inversion barrier -(J - jhat)^2 ln(J / jhat) below jhat (0 above);
    b = inf for J <= 0."""
    if jhat <= 0.0 or J >= jhat:
        return 0.0, 0.0, 0.0
    if J <= 0.0:
        return np.inf, 0.0, 0.0
    d = J - jhat
    lg = math.log(J / jhat)
    return -d * d * lg, -2.0 * d * lg - d * d / J, -2.0 * lg - 4.0 * d / J + d * d / (J * J)


@njit(cache=True)
def _jacobi_eig(A, V):
    """Eigen-decomposition of the symmetric 3x3 A in place (cyclic Jacobi): A becomes diagonal,
    V (set to the identity here) holds the eigenvectors as columns."""
    for r in range(3):
        for c in range(3):
            V[r, c] = 1.0 if r == c else 0.0
    for _ in range(12):
        off = A[0, 1] * A[0, 1] + A[0, 2] * A[0, 2] + A[1, 2] * A[1, 2]
        scale = A[0, 0] * A[0, 0] + A[1, 1] * A[1, 1] + A[2, 2] * A[2, 2]
        if off <= 1e-32 * scale or off == 0.0:
            return
        for p, r in ((0, 1), (0, 2), (1, 2)):
            apq = A[p, r]
            if apq == 0.0:
                continue
            theta = (A[r, r] - A[p, p]) / (2.0 * apq)
            t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
            c = 1.0 / math.sqrt(t * t + 1.0)
            s = t * c
            for k in range(3):  # A <- J^T A J
                akp, akr = A[k, p], A[k, r]
                A[k, p] = c * akp - s * akr
                A[k, r] = s * akp + c * akr
            for k in range(3):
                apk, ark = A[p, k], A[r, k]
                A[p, k] = c * apk - s * ark
                A[r, k] = s * apk + c * ark
            for k in range(3):
                vkp, vkr = V[k, p], V[k, r]
                V[k, p] = c * vkp - s * vkr
                V[k, r] = s * vkp + c * vkr


@njit(cache=True, inline="always")
def _svd3(F, U, S, V, A, W):
    """Rotation-variant SVD F = U diag(S) V^T with U, V proper rotations, S sorted by magnitude
    (the sign of det F on S[2]). A, W: 3x3 scratch."""
    for r in range(3):
        for c in range(3):
            A[r, c] = F[0, r] * F[0, c] + F[1, r] * F[1, c] + F[2, r] * F[2, c]
    _jacobi_eig(A, W)
    o0, o1, o2 = 0, 1, 2  # the eigenvalues' order, largest first
    if A[o0, o0] < A[o1, o1]:
        o0, o1 = o1, o0
    if A[o1, o1] < A[o2, o2]:
        o1, o2 = o2, o1
    if A[o0, o0] < A[o1, o1]:
        o0, o1 = o1, o0
    for r in range(3):
        V[r, 0] = W[r, o0]
        V[r, 1] = W[r, o1]
        V[r, 2] = W[r, o2]
    if (V[0, 0] * (V[1, 1] * V[2, 2] - V[1, 2] * V[2, 1]) - V[0, 1] * (V[1, 0] * V[2, 2] - V[1, 2] * V[2, 0])
            + V[0, 2] * (V[1, 0] * V[2, 1] - V[1, 1] * V[2, 0])) < 0:
        for r in range(3):
            V[r, 2] = -V[r, 2]
    # U's columns: F v / |F v|, the third completes a right-handed frame
    for c in range(2):
        n = 0.0
        for r in range(3):
            U[r, c] = F[r, 0] * V[0, c] + F[r, 1] * V[1, c] + F[r, 2] * V[2, c]
            n += U[r, c] * U[r, c]
        n = math.sqrt(n)
        S[c] = n
        if n > 1e-300:
            for r in range(3):
                U[r, c] /= n
    if S[1] <= 1e-14 * max(S[0], 1e-300):  # rank <= 1: any unit vector orthogonal to u0
        a = 0 if abs(U[0, 0]) < 0.9 else 1
        d = U[a, 0]
        n = 0.0
        for r in range(3):
            U[r, 1] = (1.0 if r == a else 0.0) - d * U[r, 0]
            n += U[r, 1] * U[r, 1]
        for r in range(3):
            U[r, 1] /= math.sqrt(n)
    else:  # re-orthogonalise u1 against u0
        d = U[0, 0] * U[0, 1] + U[1, 0] * U[1, 1] + U[2, 0] * U[2, 1]
        n = 0.0
        for r in range(3):
            U[r, 1] -= d * U[r, 0]
            n += U[r, 1] * U[r, 1]
        for r in range(3):
            U[r, 1] /= math.sqrt(n)
    U[0, 2] = U[1, 0] * U[2, 1] - U[2, 0] * U[1, 1]
    U[1, 2] = U[2, 0] * U[0, 1] - U[0, 0] * U[2, 1]
    U[2, 2] = U[0, 0] * U[1, 1] - U[1, 0] * U[0, 1]
    S[2] = U[0, 2] * (F[0, 0] * V[0, 2] + F[0, 1] * V[1, 2] + F[0, 2] * V[2, 2]) \
        + U[1, 2] * (F[1, 0] * V[0, 2] + F[1, 1] * V[1, 2] + F[1, 2] * V[2, 2]) \
        + U[2, 2] * (F[2, 0] * V[0, 2] + F[2, 1] * V[1, 2] + F[2, 2] * V[2, 2])


def energy(q, tets, dm_inv, scale, mu, lam, jhat=0.0, bmod=None):
    """Sum over tets of scale * Psi(F) [J] (scale = V alpha^3); with the barrier (jhat > 0) Psi
    gains bmod * b(J), bmod per tet [Pa] (None: mu); inf if the barrier is on and a tet is inverted."""
    return _energy(q, tets, dm_inv, scale, mu, lam, jhat, mu if bmod is None else bmod)


def gradient(q, tets, dm_inv, scale, mu, lam, out, jhat=0.0, bmod=None):
    """out (N, 3) += d(strain energy)/dq."""
    _gradient(q, tets, dm_inv, scale, mu, lam, out, jhat, mu if bmod is None else bmod)


def gradient_and_hessian(q, tets, dm_inv, scale, mu, lam, weight, block_pos, grad, data, project, jhat=0.0,
                         bmod=None):
    """grad (N, 3) += d(strain)/dq; data (nnz + 1,) += weight * (PSD-projected if ``project``)
    per-tet Hessian blocks, scattered through ``block_pos`` (T, 144) (the Pattern's map; the
    last slot of data collects pinned entries). Returns the smallest det F."""
    bmod = mu if bmod is None else bmod
    threads = get_num_threads()
    if threads > 1 and tets.shape[0] >= PARALLEL_MIN_TETS:
        T = tets.shape[0]
        gbuf, hbuf = np.empty((T, 4, 3)), np.empty((T, 12, 12))
        md = _blocks_parallel(q, tets, dm_inv, scale, mu, lam, weight, project, jhat, bmod, gbuf, hbuf, threads)
        _scatter(tets, block_pos, gbuf, hbuf, grad, data)
        return md
    return _gradient_and_hessian(q, tets, dm_inv, scale, mu, lam, weight, block_pos, grad, data, project, jhat,
                                 bmod)


@njit(cache=True)
def _energy(q, tets, dm_inv, scale, mu, lam, jhat, bmod):
    F = np.empty((3, 3))
    e = 0.0
    for t in range(tets.shape[0]):
        _deformation(q, tets, dm_inv, t, F)
        J = _det(F)
        I2 = 0.0
        for r in range(3):
            for c in range(3):
                I2 += F[r, c] * F[r, c]
        e += scale[t] * (0.5 * mu[t] * (I2 - 3.0) - mu[t] * (J - 1.0) + 0.5 * lam[t] * (J - 1.0) ** 2)
        if jhat > 0.0:
            e += scale[t] * bmod[t] * _barrier(J, jhat)[0]
    return e


@njit(cache=True)
def min_det(q, tets, dm_inv):
    """The smallest det F over the tets."""
    F = np.empty((3, 3))
    m = np.inf
    for t in range(tets.shape[0]):
        _deformation(q, tets, dm_inv, t, F)
        m = min(m, _det(F))
    return m


@njit(cache=True, inline="always")
def _gradient_local(F, C, J, mu_t, lam_t, sc, dmi, t, g, f1):
    """g (4, 3): d(scale Psi)/dx of the tet's vertices; f1 = dPsi/dJ's J part
    (lam (J - 1) - mu, plus the barrier's mu b')."""
    for i in range(3):
        p0 = sc * (mu_t * F[i, 0] + f1 * C[i, 0])
        p1 = sc * (mu_t * F[i, 1] + f1 * C[i, 1])
        p2 = sc * (mu_t * F[i, 2] + f1 * C[i, 2])
        s = 0.0
        for a in range(3):
            v = p0 * dmi[t, a, 0] + p1 * dmi[t, a, 1] + p2 * dmi[t, a, 2]
            g[a + 1, i] = v
            s += v
        g[0, i] = -s


@njit(cache=True)
def _gradient(q, tets, dm_inv, scale, mu, lam, out, jhat, bmod):
    F = np.empty((3, 3))
    C = np.empty((3, 3))
    g = np.empty((4, 3))
    for t in range(tets.shape[0]):
        J = _deformation_cofactor_det(q, tets, dm_inv, t, F, C)
        f1 = lam[t] * (J - 1.0) - mu[t]
        if jhat > 0.0:
            f1 += bmod[t] * _barrier(J, jhat)[1]
        _gradient_local(F, C, J, mu[t], lam[t], scale[t], dm_inv, t, g, f1)
        for a in range(4):
            v = tets[t, a]
            for i in range(3):
                out[v, i] += g[a, i]


def gradient_parameter_vjp(q, y, tets, dm_inv, vol, stiff, mu, lam, jhat=0.0, bmod=None):
    """y^T d(strain gradient)/d(mu, lam, stiff, bmod), each (T,): the strain gradient being
    ``gradient``'s with scale = vol * stiff, y (N, 3) a field on the vertices. With the barrier
    (jhat > 0) and bmod None the barrier's modulus is mu; the bmod part is then zeros."""
    T = tets.shape[0]
    out = np.zeros((4, T))
    _gradient_vjp(q, y, tets, dm_inv, vol, stiff, mu, lam, jhat, mu if bmod is None else bmod, bmod is not None,
                  out)
    return out[0], out[1], out[2], out[3]


@njit(cache=True)
def _gradient_vjp(q, y, tets, dm_inv, vol, stiff, mu, lam, jhat, bmod, own_bmod, out):
    # per tet: y^T g_t = <P_t, M_t> with P = sc (mu F + f1 C), f1 = lam (J - 1) - mu + bmod b'(J),
    # and M_t the "deformation gradient" of y (the same map as F from q)
    F = np.empty((3, 3))
    C = np.empty((3, 3))
    M = np.empty((3, 3))
    for t in range(tets.shape[0]):
        J = _deformation_cofactor_det(q, tets, dm_inv, t, F, C)
        _deformation(y, tets, dm_inv, t, M)
        fm = _inner(F, M)
        cm = _inner(C, M)
        b1 = _barrier(J, jhat)[1] if jhat > 0.0 else 0.0
        f1 = lam[t] * (J - 1.0) - mu[t] + bmod[t] * b1
        sc = vol[t] * stiff[t]
        out[0, t] = sc * (fm - cm + (0.0 if own_bmod else b1 * cm))
        out[1, t] = sc * (J - 1.0) * cm
        out[2, t] = vol[t] * (mu[t] * fm + f1 * cm)
        out[3, t] = sc * b1 * cm if own_bmod else 0.0


@njit(cache=True, inline="always")
def _scratch():
    """_tet_block's scratch: F, C, U, S, V, A, W, Q (3x3 but S: 3), G (12), lams (9)."""
    return (np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty(3), np.empty((3, 3)), np.empty((3, 3)),
            np.empty((3, 3)), np.empty((3, 3)), np.empty(12), np.empty(9))


@njit(cache=True, inline="always")
def _tet_block(q, tets, dm_inv, scale, mu, lam, weight, project, jhat, bmod, t, F, C, g, U, S, V, A, W, Q, G, H,
               lams):
    """Tet t's gradient g (4, 3) of scale Psi and its Hessian H (12, 12) times ``weight``
    (PSD-projected if ``project``); the rest are 3x3 / 3 / 12 / 9 scratch. Returns det F."""
    _deformation(q, tets, dm_inv, t, F)
    _cofactor(F, C)
    J = _det(F)
    mt, lt, sc = mu[t], lam[t], scale[t]
    f1 = lt * (J - 1.0) - mt  # dPsi/dJ and d2Psi/dJ2 of Psi's J part
    f2 = lt
    if jhat > 0.0:
        _, b1, b2 = _barrier(J, jhat)
        f1 += bmod[t] * b1
        f2 += bmod[t] * b2
    _gradient_local(F, C, J, mt, lt, sc, dm_inv, t, g, f1)
    # D (4, 3): dF_ij / dx_{a,i} = D[a, j]
    for r in range(12):
        for c in range(12):
            H[r, c] = 0.0
    _svd3(F, U, S, V, A, W)
    s0, s1, s2 = S[0], S[1], S[2]
    Js = s0 * s1 * s2
    if jhat > 0.0:  # the barrier's derivatives at the SVD's J (the eigensystem's own)
        _, b1, b2 = _barrier(Js, jhat)
        cc = lt * (Js - 1.0) - mt + bmod[t] * b1
        fs2 = lt + bmod[t] * b2
        kk = cc + Js * fs2
    else:  # stable Neo-Hookean alone, in its own arithmetic (so runs without the barrier keep their bits)
        cc = lt * (Js - 1.0) - mt
        fs2 = lt
        kk = lt * (2.0 * Js - 1.0) - mt
    A[0, 0] = mt + fs2 * (s1 * s2) ** 2
    A[1, 1] = mt + fs2 * (s0 * s2) ** 2
    A[2, 2] = mt + fs2 * (s0 * s1) ** 2
    A[0, 1] = A[1, 0] = s2 * kk
    A[0, 2] = A[2, 0] = s1 * kk
    A[1, 2] = A[2, 1] = s0 * kk
    _jacobi_eig(A, W)
    lams[0], lams[1], lams[2] = A[0, 0], A[1, 1], A[2, 2]
    for n in range(3):
        lams[3 + n] = mt + cc * S[n]
        lams[6 + n] = mt - cc * S[n]
    for n in range(9):
        lv = lams[n]
        if project and lv <= 0.0:
            continue
        # eigenmatrix Q = U M V^T
        for r in range(3):
            for c in range(3):
                Q[r, c] = 0.0
        if n < 3:
            for k in range(3):
                w = W[k, n]
                for r in range(3):
                    for c in range(3):
                        Q[r, c] += w * U[r, k] * V[c, k]
        else:
            m = (n - 3) % 3
            a_, b_ = (1, 2) if m == 0 else ((0, 2) if m == 1 else (0, 1))
            sgn = -1.0 if n < 6 else 1.0  # twist: (e_b e_a^T - e_a e_b^T); flip: symmetric
            for r in range(3):
                for c in range(3):
                    Q[r, c] = _R * (sgn * U[r, a_] * V[c, b_] + U[r, b_] * V[c, a_])
        # G[(a, i)] = sum_j Q[i, j] D[a, j]
        for i in range(3):
            s = 0.0
            for a in range(3):
                v = Q[i, 0] * dm_inv[t, a, 0] + Q[i, 1] * dm_inv[t, a, 1] + Q[i, 2] * dm_inv[t, a, 2]
                G[3 * (a + 1) + i] = v
                s += v
            G[i] = -s
        f = weight * sc * lv
        for r in range(12):
            gr = f * G[r]
            for c in range(12):
                H[r, c] += gr * G[c]
    return J


@njit(cache=True)
def _gradient_and_hessian(q, tets, dm_inv, scale, mu, lam, weight, block_pos, grad, data, project, jhat, bmod):
    F, C, U, S, V, A, W, Q, G, lams = _scratch()
    g = np.empty((4, 3))
    H = np.empty((12, 12))
    min_det = np.inf
    for t in range(tets.shape[0]):
        J = _tet_block(q, tets, dm_inv, scale, mu, lam, weight, project, jhat, bmod, t, F, C, g, U, S, V, A, W, Q,
                       G, H, lams)
        min_det = min(min_det, J)
        for a in range(4):
            v = tets[t, a]
            for i in range(3):
                grad[v, i] += g[a, i]
        for r in range(12):
            for c in range(12):
                data[block_pos[t, 12 * r + c]] += H[r, c]
    return min_det


@njit(cache=True, parallel=True)
def _blocks_parallel(q, tets, dm_inv, scale, mu, lam, weight, project, jhat, bmod, gbuf, hbuf, chunks):
    """Every tet's g and H into gbuf (T, 4, 3) and hbuf (T, 12, 12), ``chunks`` tet ranges in
    parallel; returns the smallest det F."""
    T = tets.shape[0]
    mins = np.full(chunks, np.inf)
    for k in prange(chunks):
        F, C, U, S, V, A, W, Q, G, lams = _scratch()
        m = np.inf
        for t in range(k * T // chunks, (k + 1) * T // chunks):
            J = _tet_block(q, tets, dm_inv, scale, mu, lam, weight, project, jhat, bmod, t, F, C, gbuf[t], U, S,
                           V, A, W, Q, G, hbuf[t], lams)
            m = min(m, J)
        mins[k] = m
    return mins.min()


@njit(cache=True)
def _scatter(tets, block_pos, gbuf, hbuf, grad, data):
    """grad += the tets' g and data += their H, in tet order (the serial kernel's sums, bit for bit)."""
    for t in range(tets.shape[0]):
        for a in range(4):
            v = tets[t, a]
            for i in range(3):
                grad[v, i] += gbuf[t, a, i]
        for r in range(12):
            for c in range(12):
                data[block_pos[t, 12 * r + c]] += hbuf[t, r, c]


@njit(cache=True, inline="always")
def _cubic(c0, c1, c2, c3, a):
    return c0 + a * (c1 + a * (c2 + a * c3))


@njit(cache=True)
def inversion_free_step(q, dq, tets, dm_inv, alpha_max):
    """The first alpha in (0, alpha_max] at which some tet's det F(q + alpha dq) reaches 0
    (alpha_max if none): det F along the line is a cubic per tet, monotone between its
    critical points, so the first sign change is bracketed exactly and bisected to 1e-12."""
    F = np.empty((3, 3))
    D = np.empty((3, 3))
    C = np.empty((3, 3))
    B = np.empty((3, 3))
    first = alpha_max
    for t in range(tets.shape[0]):
        _deformation(q, tets, dm_inv, t, F)
        _deformation(dq, tets, dm_inv, t, D)
        c0 = _det(F)
        if c0 <= 0.0:
            return 0.0
        _cofactor(F, C)
        _cofactor(D, B)
        c1 = _inner(C, D)
        c2 = _inner(F, B)
        c3 = _det(D)
        # breakpoints: the roots of c1 + 2 c2 a + 3 c3 a^2 inside (0, first)
        pts = [0.0]
        qa, qb, qc = 3.0 * c3, 2.0 * c2, c1
        if qa != 0.0:
            disc = qb * qb - 4.0 * qa * qc
            if disc >= 0.0:
                sq = math.sqrt(disc)
                r1 = (-qb - sq) / (2.0 * qa)
                r2 = (-qb + sq) / (2.0 * qa)
                for r in (min(r1, r2), max(r1, r2)):
                    if 0.0 < r < first:
                        pts.append(r)
        elif qb != 0.0:
            r = -qc / qb
            if 0.0 < r < first:
                pts.append(r)
        pts.append(first)
        for k in range(len(pts) - 1):
            lo, hi = pts[k], pts[k + 1]
            if _cubic(c0, c1, c2, c3, hi) <= 0.0:  # the first segment that reaches 0: bisect it
                for _ in range(80):
                    mid = 0.5 * (lo + hi)
                    if _cubic(c0, c1, c2, c3, mid) > 0.0:
                        lo = mid
                    else:
                        hi = mid
                    if hi - lo <= 1e-12 * hi:
                        break
                first = lo
                break
    return first
