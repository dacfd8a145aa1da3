"""The attack problem's gradient (``rbadv.attack.problem``) at actions on the box bounds: the
adjoint's directional derivative against a one-sided finite difference that stays in the box, on
the step schedule of the base evaluation, at a tight Newton tolerance (issue 33, item 1)."""
from __future__ import annotations

import numpy as np
import pytest

from rbadv.attack.problem import AttackProblem

H = 1e-5
"""one-sided step in normalised units (second-order one-sided difference)"""
NEWTON_TOL = 1e-11
"""[m/s]: the FD then measures the adjoint, not the forward's convergence"""


def _bound_action(p: AttackProblem, seed: int, frac: float = 0.4, values=(-1.0, 1.0), alpha_values=None):
    """An action with ``frac`` of its rho and alpha entries on a bound (``values``; alpha's from
    ``alpha_values`` when given), the rest interior, and a random direction (max norm 1) that
    points into the box wherever the action is on a bound."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-0.6, 0.6, p.shape)
    for j, n in enumerate(p.bounds.field_names):
        if n in ("rho", "alpha"):
            on = rng.random(p.num_tets) < frac
            x[on, j] = rng.choice(alpha_values if (n == "alpha" and alpha_values) else values, on.sum())
    d = rng.standard_normal(p.shape)
    d[x >= 1.0] = -np.abs(d[x >= 1.0])
    d[x <= -1.0] = np.abs(d[x <= -1.0])
    return x, d / np.abs(d).max()


def _slopes(p: AttackProblem, x, d):
    """(the adjoint's d reward . d, the one-sided second-order FD, its first-order companion)."""
    ev = p.evaluate(x, gradients=True)
    adj = float((ev.gradient * d).sum())
    f = [p.evaluate(x + k * H * d, schedule=ev.schedule).reward for k in (1, 2)]
    fd = (-3.0 * ev.reward + 4.0 * f[0] - f[1]) / (2.0 * H)
    assert abs(fd) > 1e-3 * max(abs(ev.reward), 1e-12), (fd, ev.reward)  # the direction matters
    assert abs((f[0] - ev.reward) / H - fd) < 1e-3 * abs(fd)  # the FD is converged
    return adj, fd, ev


def test_gradient_at_bound_actions_in_project_mode(tiny_scene):
    """Project mode, 40 % of rho and alpha entries at -1 or +1 (near-void tets included): the
    adjoint's slope matches the FD to 1e-5. Before issue 33 the tets the projection holds on a
    mass bound counted as free (their derivative is 0): this check then erred by 1e-3 (the
    projection alone by 0.06-0.41, tests/moments/test_jacobian.py)."""
    p = AttackProblem(tiny_scene, size="small", newton_tol=NEWTON_TOL, step_control="frozen")
    x, d = _bound_action(p, seed=5)
    adj, fd, ev = _slopes(p, x, d)
    assert abs(adj - fd) <= 1e-5 * abs(fd), (adj, fd)
    assert abs(1.001 * adj - fd) > 1e-5 * abs(fd)  # a 0.1 % wrong gradient would be caught


@pytest.mark.parametrize("mode", ["penalty", "none"])
def test_gradient_at_bound_actions_without_projection(tiny_scene, mode):
    """Penalty and none modes, 40 % of rho entries at -1 or +1 and of alpha at +1 (no near-void
    tet): the adjoint's slope matches the FD to 1e-4."""
    p = AttackProblem(tiny_scene, size="small", moment_mode=mode, newton_tol=NEWTON_TOL, step_control="frozen")
    x, d = _bound_action(p, seed=5, alpha_values=(1.0,))
    adj, fd, ev = _slopes(p, x, d)
    assert ev.diagnostics["min_det_F"] > 0
    assert abs(adj - fd) <= 1e-4 * abs(fd), (adj, fd)
    assert abs(1.01 * adj - fd) > 1e-4 * abs(fd)


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="known issue (issue 33): tets at alpha_min = 1e-3 invert (min det F < 0) and the "
                          "adjoint's slope then differs from the FD (measured 14 % on this case)")
def test_gradient_with_inverted_near_void_tets():
    """None mode, 40 % of alpha entries at -1 (occupancy 1e-3, stiffness x 1e-9): the thin soft
    tets invert in the bounce, and the adjoint's slope should still match the FD to 1e-3."""
    import tempfile
    from pathlib import Path

    from tinyscene import write_tiny_scene

    p = AttackProblem(write_tiny_scene(Path(tempfile.mkdtemp())), size="small", moment_mode="none",
                      newton_tol=NEWTON_TOL, step_control="frozen")
    rng = np.random.default_rng(5)
    x = rng.uniform(-0.6, 0.6, p.shape)
    x[rng.random(p.num_tets) < 0.4, p.bounds.field_names.index("alpha")] = -1.0
    d = rng.standard_normal(p.shape)
    d[x <= -1.0] = np.abs(d[x <= -1.0])
    adj, fd, ev = _slopes(p, x, d / np.abs(d).max())
    assert ev.diagnostics["min_det_F"] < 0  # the case is what it says
    assert abs(adj - fd) <= 1e-3 * abs(fd), (adj, fd)


@pytest.mark.slow
def test_gradient_at_bound_actions_on_the_small_star():
    """The small star (490 tets, alpha = 1), project mode, 40 % of rho at +-1, the whole 0.3 s
    construct stage: the adjoint's slope matches the FD to 1e-4 (the tiny scene's test covers the
    same code; this is the production geometry, ~20 s)."""
    p = AttackProblem("star", size="small", newton_tol=1e-9, step_control="frozen")
    x, d = _bound_action(p, seed=6)
    adj, fd, _ = _slopes(p, x, d)
    assert abs(adj - fd) <= 1e-4 * abs(fd), (adj, fd)
