"""rbadv.sim.linear: every installed backend solves an SPD system, reuses its analysis, and
re-analyses when the pattern changes."""
import os

import numpy as np
import pytest
import scipy.sparse as sp

from rbadv.sim.linear import available_backends, make_solver, serial_blas


def _spd(n: int, seed: int, density: float = 0.05) -> sp.csc_matrix:
    rng = np.random.default_rng(seed)
    B = sp.random(n, n, density=density, random_state=rng, format="csc")
    return (B @ B.T + sp.identity(n) * n * 1e-2).tocsc()


@pytest.mark.parametrize("name", available_backends())
def test_backend_solves_spd_systems(name):
    s = make_solver(name)
    rng = np.random.default_rng(0)
    A = _spd(200, 1)
    b = rng.standard_normal(200)
    s.factorize(A, 0)
    x = s.solve(b)
    assert np.linalg.norm(A @ x - b) <= 1e-10 * np.linalg.norm(b)
    # same pattern, new values (the Newton loop's case)
    A2 = A.copy()
    A2.data = A2.data * 3.0
    s.factorize(A2, 0)
    np.testing.assert_allclose(s.solve(b), x / 3.0, rtol=1e-9)
    # another pattern: a new version number
    A3 = _spd(200, 2)
    s.factorize(A3, 1)
    x3 = s.solve(b)
    assert np.linalg.norm(A3 @ x3 - b) <= 1e-10 * np.linalg.norm(b)


def test_auto_and_bad_names():
    assert make_solver("auto").name == available_backends()[0]
    with pytest.raises(ValueError, match="linear_solver"):
        make_solver("lapack")


def test_serial_blas_runs_on_one_thread_and_restores_the_count(monkeypatch):
    """serial_blas (CHOLMOD's solves): inside the call every BLAS loaded before its first call
    (CHOLMOD's: sksparse loads it before any solve) reports one thread; after it, the count set
    before; the result is the call's."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    pytest.importorskip("sksparse.cholmod")  # loads CHOLMOD's OpenBLAS
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one core: OpenBLAS clamps its threads to 1, nothing to limit")
    from rbadv.sim import linear

    monkeypatch.setattr(linear, "_blas", None)  # found afresh at the first call below
    blas = lambda: {i["filepath"]: i["num_threads"] for i in threadpoolctl.threadpool_info()  # noqa: E731
                    if i["user_api"] == "blas"}
    with threadpoolctl.threadpool_limits(limits=2, user_api="blas"):
        before = blas()
        seen = []

        def fn(b):
            seen.append(blas())
            return 2.0 * b

        out = serial_blas(fn)(np.ones(3))
        assert blas() == before
    np.testing.assert_array_equal(out, 2.0 * np.ones(3))
    assert set(seen[0]) == set(before) and all(n == 1 for n in seen[0].values()), seen
    assert any(n > 1 for n in before.values())  # the limit had something to change
