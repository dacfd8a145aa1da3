"""Sparse SPD solvers behind one interface: CHOLMOD (scikit-sparse), cholespy, scipy splu.

``make_solver("auto")`` picks the fastest present (CHOLMOD > cholespy > scipy) and says
once on stderr when it had to fall back. Each solver keeps its symbolic analysis while
the pattern version is unchanged and redoes only the numeric factorisation; ``count`` numbers
its factorisations (a factor's identity, for sharing snapshots of it).

CHOLMOD's triangular solves run their BLAS on one thread (:func:`serial_blas`): they are a chain of
small calls, for which waking a second thread costs more than it gives (docs/threads.md). Its
factorisations run on the thread policy's BLAS count, 1 unless ``RBADV_BLAS_THREADS`` says otherwise
(``rbadv.runtime.threads``).
"""
from __future__ import annotations

import sys

import numpy as np
import scipy.sparse as sp

BACKENDS = ("cholmod", "cholespy", "scipy")
_warned = set()
_blas = None


def _blas_libraries() -> list:
    """threadpoolctl's controllers of the loaded BLAS libraries (found once, after sksparse has
    loaded CHOLMOD's OpenBLAS; empty without threadpoolctl)."""
    global _blas
    if _blas is None:
        try:
            from threadpoolctl import ThreadpoolController
        except ImportError:  # pragma: no cover - threadpoolctl is a requirement
            _blas = []
        else:
            _blas = [lib for lib in ThreadpoolController().lib_controllers if lib.user_api == "blas"]
    return _blas


def serial_blas(fn):
    """fn(b) with the BLAS libraries on one thread for the call, their counts restored after (a
    ctypes call per library: threadpoolctl's ``limit`` context is slower,
    docs/speed-accuracy.md#one-factorisation-for-many-steps-2026-12-24-issue-17). The libraries
    are those loaded at the first call, CHOLMOD's among them (sksparse loads it before any
    factorisation)."""
    return lambda b: _one_blas_thread(fn, b)


def _one_blas_thread(fn, b):
    """fn(b) with the BLAS libraries on one thread (``serial_blas``)."""
    libs = _blas_libraries()
    before = [lib.get_num_threads() for lib in libs]
    for lib, n in zip(libs, before):
        if n != 1:
            lib.set_num_threads(1)
    try:
        return fn(b)
    finally:
        for lib, n in zip(libs, before):
            if n != 1:
                lib.set_num_threads(n)


def available_backends() -> list[str]:
    out = []
    try:
        import sksparse.cholmod  # noqa: F401

        out.append("cholmod")
    except Exception:
        pass
    try:
        import cholespy  # noqa: F401

        out.append("cholespy")
    except Exception:
        pass
    out.append("scipy")
    return out


def make_solver(name: str = "auto"):
    if name not in BACKENDS + ("auto",):
        raise ValueError(f"linear_solver: {name!r} is not one of {BACKENDS + ('auto',)}")
    avail = available_backends()
    if name == "auto":
        name = avail[0]
        if name != "cholmod" and "auto" not in _warned:
            _warned.add("auto")
            print(f"rbadv: CHOLMOD (scikit-sparse) not available; using {name}", file=sys.stderr)
    elif name not in avail:
        raise ValueError(f"linear_solver: {name!r} is not installed here (available: {avail})")
    return {"cholmod": CholmodSolver, "cholespy": CholespySolver, "scipy": ScipySolver}[name]()


class CholmodSolver:
    name = "cholmod"
    count = 0

    def __init__(self):
        self._factor = None
        self._version = None

    def factorize(self, A: sp.csc_matrix, pattern_version: int) -> None:
        from sksparse.cholmod import analyze

        if self._factor is None or self._version != pattern_version:
            self._factor = analyze(A, mode="supernodal", ordering_method="metis")
            self._version = pattern_version
        self._factor.cholesky_inplace(A)
        self._n = A.shape[0]
        self.count += 1

    def has_factor(self, n: int) -> bool:
        """a factorisation of an n x n matrix is held (usable as a preconditioner)"""
        return self._factor is not None and getattr(self, "_n", None) == n

    def solve(self, b: np.ndarray) -> np.ndarray:
        return _one_blas_thread(self._factor, b)

    def snapshot(self):
        """A solve b -> A^-1 b with the current factor that survives the next factorisation (None: no factor)."""
        return None if self._factor is None else serial_blas(self._factor.copy())


class CholespySolver:
    name = "cholespy"
    count = 0

    def factorize(self, A: sp.csc_matrix, pattern_version: int) -> None:
        from cholespy import CholeskySolverD, MatrixType

        A = sp.tril(A, format="csc")  # cholespy reads the lower triangle
        self._s = CholeskySolverD(A.shape[0], A.indptr.astype(np.int32), A.indices.astype(np.int32),
                                  A.data.astype(np.float64), MatrixType.CSC)
        self._n = A.shape[0]
        self.count += 1

    def has_factor(self, n: int) -> bool:
        return getattr(self, "_n", None) == n

    def solve(self, b: np.ndarray) -> np.ndarray:
        x = np.zeros_like(b)
        self._s.solve(np.ascontiguousarray(b), x)
        return x

    def snapshot(self):
        """A solve with the current factor that survives the next factorisation (None: no factor):
        each factorisation makes a new cholespy object, so the current one is kept."""
        s = getattr(self, "_s", None)
        if s is None:
            return None

        def solve(b):
            x = np.zeros_like(b)
            s.solve(np.ascontiguousarray(b), x)
            return x

        return solve


class ScipySolver:
    name = "scipy"
    count = 0

    def factorize(self, A: sp.csc_matrix, pattern_version: int) -> None:
        from scipy.sparse.linalg import splu

        self._lu = splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                        options=dict(SymmetricMode=True))
        self._n = A.shape[0]
        self.count += 1

    def has_factor(self, n: int) -> bool:
        return getattr(self, "_n", None) == n

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._lu.solve(b)

    def snapshot(self):
        """A solve with the current factor that survives the next factorisation (None: no factor)."""
        lu = getattr(self, "_lu", None)
        return None if lu is None else lu.solve
