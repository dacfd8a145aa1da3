"""rbadv.bench.impacts: the first impact's restitution read off centre-of-mass samples, and one
construct-stage run as the impact benchmarks take it."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from rbadv.bench.impacts import MEASURED, restitution, run_stage

from tinyscene import write_tiny_scene

G = np.array([0.0, 0.0, -9.8])


def _bounce(e: float, t_c: float, h: float = 0.01, n: int = 12, z0: float = 0.5, u0=(0.3, 0.0, -2.0)):
    """Samples every h of a point mass flying under G that bounces off a floor at t_c (normal +z,
    instantaneous, tangential speed kept, normal speed times e)."""
    t = h * np.arange(n)
    u0 = np.asarray(u0, float)
    v_in = u0 + G * t_c
    p_c = np.array([0.0, 0.0, z0]) + u0 * t_c + 0.5 * G * t_c**2
    v_out = v_in * [1.0, 1.0, -e]
    before = t[:, None] <= t_c
    dt_b, dt_a = t[:, None], t[:, None] - t_c
    com = np.where(before, np.array([0.0, 0.0, z0]) + u0 * dt_b + 0.5 * G * dt_b**2, p_c + v_out * dt_a + 0.5 * G * dt_a**2)
    vel = np.where(before, u0 + G * dt_b, v_out + G * dt_a)
    return SimpleNamespace(times=t, com=com, lin_vel=vel)


@pytest.mark.parametrize("e, t_c", [(0.9, 0.0537), (0.5, 0.0511), (0.99, 0.0599)])
def test_restitution_of_an_impact_inside_one_output_step(e, t_c):
    """The parabolas before and after meet at the contact instant: the normal speeds there give e
    exactly, wherever in the step the contact falls."""
    assert restitution(_bounce(e, t_c), G) == pytest.approx(e, rel=1e-9)


def test_restitution_without_an_impact_is_nan():
    free = _bounce(0.9, 10.0)  # the contact after the last sample: free flight throughout
    assert np.isnan(restitution(free, G))
    rest = SimpleNamespace(times=np.arange(5) * 0.01, com=np.zeros((5, 3)), lin_vel=np.zeros((5, 3)))
    assert np.isnan(restitution(rest, None))  # no gravity and no acceleration: nothing happened


def test_run_stage_on_the_tiny_scene(tmp_path):
    """One construct stage (the 80-tet ball's bounce, 0.05 s): the bounce is found and the
    figures the impact benchmarks read are there. The ball is undamped and the floor frictionless, so
    it rebounds at about its impact speed (e measured 1.003: the com's reading includes the
    vibration the impact leaves) and makes no energy."""
    from rbadv.scene import load_scene

    scene = load_scene(write_tiny_scene(tmp_path))
    assert scene.name not in MEASURED  # the attacked body is the measured one
    r = run_stage(scene, "small", "reference", {})
    assert "failed" not in r
    assert r["restitution"] == pytest.approx(1.0, abs=0.05)
    assert r["energy_gain"] <= 1e-3 and r["energy_gain_ke"] <= 1e-3  # no mechanical energy made
    assert r["internal_steps"] >= 5 and r["newton_iterations"] > 0 and r["wall_s"] > 0
    assert len(r["final_com"]) == 3 and len(r["final_quat"]) == 4
