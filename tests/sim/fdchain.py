"""Finite-difference checks of an energy's chain: energy -> gradient -> Hessian.

Central differences in float64 over every coordinate (the systems here are small), compared in
relative 2-norm: ``||fd - analytic|| / ||analytic||``. A step ``h`` relative to the length scale
of the coordinates keeps the truncation error (h^2) and the round-off (eps / h) both well below
the 1e-6 the tests assert.
"""
from __future__ import annotations

import numpy as np

RTOL = 1e-6
"""the relative error every check asserts"""


def fd_gradient(f, x: np.ndarray, h: float) -> np.ndarray:
    """Central-difference gradient of the scalar f at x (any shape), same shape as x."""
    x = np.asarray(x, np.float64)
    g = np.zeros(x.size)
    flat = x.reshape(-1)
    for i in range(x.size):
        xp, xm = flat.copy(), flat.copy()
        xp[i] += h
        xm[i] -= h
        g[i] = (f(xp.reshape(x.shape)) - f(xm.reshape(x.shape))) / (2.0 * h)
    return g.reshape(x.shape)


def fd_jacobian(g, x: np.ndarray, h: float) -> np.ndarray:
    """Central-difference Jacobian (x.size, x.size) of the vector function g (flattened) at x."""
    x = np.asarray(x, np.float64)
    flat = x.reshape(-1)
    J = np.zeros((x.size, x.size))
    for i in range(x.size):
        xp, xm = flat.copy(), flat.copy()
        xp[i] += h
        xm[i] -= h
        J[:, i] = (np.asarray(g(xp.reshape(x.shape))).reshape(-1) - np.asarray(g(xm.reshape(x.shape))).reshape(-1)) / (2.0 * h)
    return J


def relative_error(fd: np.ndarray, exact: np.ndarray) -> float:
    """||fd - exact|| / ||exact|| (exact must not vanish: a test of nothing)."""
    fd, exact = np.asarray(fd, np.float64).reshape(-1), np.asarray(exact, np.float64).reshape(-1)
    n = np.linalg.norm(exact)
    assert n > 0, "the analytic quantity vanishes: nothing is checked"
    return float(np.linalg.norm(fd - exact) / n)


def check_chain(energy, gradient, hessian, x: np.ndarray, h: float, rtol: float = RTOL) -> tuple[float, float]:
    """Assert that ``gradient`` is the derivative of ``energy`` and ``hessian`` (a dense or
    scipy matrix over x's flattened coordinates) that of ``gradient`` at x, to ``rtol``; returns
    the two relative errors."""
    e_g = relative_error(fd_gradient(energy, x, h), gradient(x))
    H = hessian(x)
    H = H.toarray() if hasattr(H, "toarray") else np.asarray(H)
    e_h = relative_error(fd_jacobian(gradient, x, h), H)
    assert e_g < rtol, f"energy -> gradient: relative error {e_g:.3g} (allowed {rtol:g})"
    assert e_h < rtol, f"gradient -> Hessian: relative error {e_h:.3g} (allowed {rtol:g})"
    return e_g, e_h
