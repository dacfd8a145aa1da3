"""The normalised parameterisation (rbadv.field.material_field): the differentiable
``from_normalised_torch`` against ``MaterialField.from_normalised`` / ``to_normalised`` and its
Jacobian against central finite differences of its own forward value.

Four bound sets cover the column layouts: the paper's defaults (E, nu, rho, alpha), alpha not
optimised (E, nu, rho), a log-scaled viscosity (lower bound > 0) with alpha, and a linear
viscosity (lower bound 0) without alpha. The map is per tet and per column, so the Jacobian of
the (T, F) action onto the (T,) fields is block diagonal; it is built row by row with autograd
(T = 9 tets: 45 rows at most) and compared with central differences over every coordinate
(step 1e-5 in normalised units: truncation ~ (1e-5 ln(hi/lo) / 2)^2 / 6 < 1e-9, round-off
~ 1e-11, both far below the 1e-8 asserted).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rbadv.field.material_field import MaterialBounds, MaterialField, from_normalised_torch

BOUNDS = {
    "default": MaterialBounds(),
    "no_alpha": MaterialBounds(optimise_alpha=False),
    "visc_log": MaterialBounds(viscosity_min=1e2, viscosity_max=1e5),
    "visc_lin": MaterialBounds(optimise_alpha=False, viscosity_min=0.0, viscosity_max=1e3),
}
T = 9
H = 1e-5
TOL = 1e-8
EPS = np.finfo(np.float64).eps


def _names(b: MaterialBounds) -> tuple[str, ...]:
    """The fields the torch map returns."""
    return ("E", "nu", "rho", "alpha") + (("viscosity",) if b.optimise_viscosity else ())


def _log(b: MaterialBounds, field: str) -> bool:
    """Whether ``field`` maps on a log scale under ``b`` (E; the viscosity when its lower bound is > 0)."""
    return field == "E" or (field == "viscosity" and b.viscosity_min > 0)


def _action(b: MaterialBounds, seed: int, ends: bool = True) -> np.ndarray:
    """(T, F) inside [-1, 1]; with ``ends`` the first rows are -1, +1 and 0 exactly."""
    x = np.random.default_rng(seed).uniform(-0.95, 0.95, (T, b.num_fields))
    if ends:
        x[0], x[1], x[2] = -1.0, 1.0, 0.0
    return x


def _torch_values(x: np.ndarray, b: MaterialBounds) -> dict:
    """from_normalised_torch's values at x as numpy arrays."""
    with torch.no_grad():
        out = from_normalised_torch(torch.from_numpy(x), b)
    return {k: v.numpy() for k, v in out.items()}


@pytest.fixture(params=list(BOUNDS), ids=list(BOUNDS))
def bounds(request) -> MaterialBounds:
    """Each of the four column layouts of BOUNDS."""
    return BOUNDS[request.param]


def test_torch_map_equals_numpy_map(bounds):
    """from_normalised_torch returns the fields of MaterialField.from_normalised (every column,
    alpha = 1 where it is not optimised, the viscosity only where it is a field) to 2 ulp, and
    x = -1 / +1 give the bounds exactly, x = 0 the (geometric, for log columns) middle."""
    x = _action(bounds, 0)
    tv = _torch_values(x, bounds)
    ref = MaterialField.from_normalised(x, bounds)
    assert set(tv) == set(_names(bounds))
    for k in _names(bounds):
        np.testing.assert_allclose(tv[k], getattr(ref, k), rtol=2 * EPS, atol=0)
    if not bounds.optimise_alpha:
        assert (tv["alpha"] == 1.0).all()
    for j, k in enumerate(bounds.field_names):
        lo, hi = bounds.range(k)
        assert tv[k][0] == lo and tv[k][1] == hi, k
        mid = math.sqrt(lo * hi) if _log(bounds, k) else 0.5 * (lo + hi)
        assert tv[k][2] == pytest.approx(mid, rel=4 * EPS), k


def test_round_trips(bounds):
    """to_normalised(from_normalised(x)) == x to round-off (a few ulp of the column's log range)
    and from_normalised(to_normalised(f)) == f to round-off, for a random field f; the torch map
    of to_normalised(f) also gives f back."""
    x = _action(bounds, 1)
    f = MaterialField.from_normalised(x, bounds)
    np.testing.assert_allclose(f.to_normalised(bounds), x, rtol=0, atol=32 * EPS)
    g = MaterialField.random(T, bounds, seed=2)
    xg = g.to_normalised(bounds)
    back = MaterialField.from_normalised(xg, bounds)
    tv = _torch_values(xg, bounds)
    for k in _names(bounds):
        np.testing.assert_allclose(getattr(back, k), getattr(g, k), rtol=32 * EPS, atol=0)
        np.testing.assert_allclose(tv[k], getattr(g, k), rtol=32 * EPS, atol=0)


def _jacobian(x: np.ndarray, b: MaterialBounds) -> np.ndarray:
    """(len(names) * T, T * F) autograd Jacobian of the stacked fields w.r.t. the flattened x."""
    xt = torch.from_numpy(x.copy()).requires_grad_(True)
    out = from_normalised_torch(xt, b)
    rows = []
    for k in _names(b):
        for i in range(T):
            y = out[k][i]
            if not y.requires_grad:  # alpha = 1 without optimisation: a constant
                rows.append(np.zeros(x.size))
                continue
            (g,) = torch.autograd.grad(y, xt, retain_graph=True)
            rows.append(g.numpy().reshape(-1))
    return np.array(rows)


def _stacked(x: np.ndarray, b: MaterialBounds) -> np.ndarray:
    """The torch map's fields at x, concatenated in the order of ``_names``."""
    tv = _torch_values(x, b)
    return np.concatenate([tv[k] for k in _names(b)])


def test_jacobian_matches_central_differences(bounds):
    """The autograd Jacobian of from_normalised_torch equals the central difference of its own
    forward value over every coordinate (relative 2-norm < 1e-8; the FD is resolved far above its
    round-off), is block diagonal (a field of tet i reads only x[i, its column]: zero elsewhere on
    both sides), and matches the closed form: E (and a viscosity with a positive lower bound)
    log-scaled, dv/dx = v ln(hi/lo) / 2; the others linear, (hi - lo) / 2. The same FD rejects the
    analytic Jacobian times 1.01 and a log column differentiated as if it were linear."""
    x = _action(bounds, 3, ends=False)
    J = _jacobian(x, bounds)
    F = bounds.num_fields
    fd = np.zeros_like(J)
    noise = np.zeros(J.shape[0])  # per row: round-off of the difference quotient
    for c in range(x.size):
        e = np.zeros(x.size)
        e[c] = H
        fp, fm = _stacked(x + e.reshape(x.shape), bounds), _stacked(x - e.reshape(x.shape), bounds)
        fd[:, c] = (fp - fm) / (2 * H)
        noise = np.maximum(noise, 4 * EPS * np.maximum(np.abs(fp), np.abs(fm)) / H)
    names = _names(bounds)
    for n, k in enumerate(names):
        blk, fd_blk = J[n * T:(n + 1) * T], fd[n * T:(n + 1) * T]
        if k == "alpha" and not bounds.optimise_alpha:
            assert (blk == 0).all() and (fd_blk == 0).all()
            continue
        j = bounds.field_names.index(k)
        mask = np.zeros((T, T * F), bool)
        mask[np.arange(T), np.arange(T) * F + j] = True
        assert (blk[~mask] == 0).all() and (fd_blk[~mask] == 0).all(), k  # block diagonal
        err = np.linalg.norm(blk - fd_blk) / np.linalg.norm(fd_blk)
        assert err < TOL, f"{k}: relative error {err:.3g}"
        assert (noise[n * T:(n + 1) * T] < 0.1 * TOL * np.abs(fd_blk[mask])).all(), k  # resolved
        vals = _torch_values(x, bounds)[k]
        lo, hi = bounds.range(k)
        closed = vals * math.log(hi / lo) / 2 if _log(bounds, k) else np.full(T, (hi - lo) / 2)
        np.testing.assert_allclose(blk[mask], closed, rtol=1e-13)
        assert np.linalg.norm(1.01 * blk - fd_blk) / np.linalg.norm(fd_blk) > 100 * TOL
        if _log(bounds, k):
            linear = np.full(T, (hi - lo) / 2)
            assert np.linalg.norm(linear - fd_blk[mask]) / np.linalg.norm(fd_blk[mask]) > 0.1


def test_gradient_at_the_bounds_is_the_one_sided_derivative(bounds):
    """At x = -1 and x = +1 (values clipped exactly onto the bounds) the straight-through
    gradient is the smooth map's: it equals the one-sided difference into the box (forward at -1,
    backward at +1; step 1e-7, truncation ~1e-7 relative) to 1e-6, and is not zero."""
    h = 1e-7
    x = np.tile(np.array([[-1.0], [1.0]]), (1, bounds.num_fields))
    xt = torch.from_numpy(x.copy()).requires_grad_(True)
    out = from_normalised_torch(xt, bounds)
    base = _torch_values(x, bounds)
    inward = np.array([[h], [-h]]) * np.ones((1, bounds.num_fields))
    moved = _torch_values(x + inward, bounds)
    for j, k in enumerate(bounds.field_names):
        (g,) = torch.autograd.grad(out[k].sum(), xt, retain_graph=True)
        g = g.numpy()[:, j]
        one_sided = (moved[k] - base[k]) / inward[:, j]
        assert (np.abs(g) > 0).all(), k
        np.testing.assert_allclose(g, one_sided, rtol=1e-6, err_msg=k)
        assert np.abs(1.01 * g - one_sided).max() > 1e-4 * np.abs(one_sided).max(), k
