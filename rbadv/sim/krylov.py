"""Krylov solvers on a matrix-free operator: preconditioned CG (the forward's lagged-factor Newton
solves and the adjoint's exact-Hessian solves) and the adjoint's GMRES fallback."""
from __future__ import annotations

import numpy as np

from rbadv.runtime.errors import SimulationError


CG_RTOL = 1e-10
"""CG stops when sqrt(r^T P^-1 r / g^T P^-1 g) is below this"""
CG_MAX_ITERATIONS = 200


class CGFailure(np.linalg.LinAlgError):
    """``pcg`` stopped without a solution; ``iterations`` it had done"""

    def __init__(self, message: str, iterations: int):
        super().__init__(message)
        self.iterations = iterations


def pcg(b: np.ndarray, precond, matvec, rtol: float = CG_RTOL, max_iter: int = CG_MAX_ITERATIONS):
    """Preconditioned CG on the exact H; matvec(p) -> (H p, extra) and the solution's
    extra = sum_k alpha_k extra_k (the fused parameter VJPs) is returned with x.

    Returns (x, extra, iterations, rel_residual_after_one_iteration) or raises ``CGFailure``
    (a np.linalg.LinAlgError) on negative curvature (H not SPD) or no convergence.
    """
    x = np.zeros_like(b)
    extra = None
    r = b.copy()
    z = precond(r)
    rz0 = rz = float(r @ z)
    if rz0 == 0.0:
        return x, None, 0, 0.0
    p = z.copy()
    tmp = np.empty_like(b)  # the updates in place, each the same IEEE operations as x += a * p
    first = None
    rel = np.inf
    for k in range(1, max_iter + 1):
        Hp, ex = matvec(p)
        pHp = float(p @ Hp)
        if not (pHp > 0):
            raise CGFailure(f"CG: non-positive curvature p^T H p = {pHp:.3g}", k)
        a = rz / pHp
        x += np.multiply(a, p, out=tmp)
        if ex:
            extra = [a * e for e in ex] if extra is None else [acc + a * e for acc, e in zip(extra, ex)]
        elif extra is None:
            extra = []
        r -= np.multiply(a, Hp, out=tmp)
        z = precond(r)
        rz_new = float(r @ z)
        rel = np.sqrt(max(rz_new, 0.0) / rz0)
        if first is None:
            first = rel
        if rel < rtol:
            return x, extra, k, first
        p *= rz_new / rz  # p = z + beta p
        p += z
        rz = rz_new
    raise CGFailure(f"CG: no convergence in {max_iter} iterations (relative residual {rel:.3g})", max_iter)


def gmres(b, precond, matvec, why):
    """Fallback when the exact H is not SPD at the solution (degenerate minimum)."""
    from scipy.sparse.linalg import LinearOperator
    from scipy.sparse.linalg import gmres as _gmres

    n = len(b)
    A = LinearOperator((n, n), matvec=lambda p: matvec(p)[0], dtype=np.float64)
    M = LinearOperator((n, n), matvec=precond, dtype=np.float64)
    x, info = _gmres(A, b, M=M, rtol=CG_RTOL, atol=0.0, restart=50, maxiter=20)
    if info != 0:
        raise SimulationError(f"adjoint: CG failed ({why}) and GMRES did not converge (info {info})")
    _, extra = matvec(x)
    return x, extra, -1, float("nan")
