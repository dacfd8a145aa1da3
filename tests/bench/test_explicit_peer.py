"""The explicit peer (rbadv.bench.explicit_peer): the reference explicit integrator of the drop test
behind docs/speed-accuracy.md's and docs/peers.md's converged answer."""
from __future__ import annotations

import numpy as np
import pytest

from rbadv.bench.explicit_peer import explicit_peer

G = 9.8
SPEED = 5.0


@pytest.fixture(autouse=True)
def one_torch_thread():
    """The peer evaluates a 300-tet force ~10^4 times: torch's small kernels run ~20x slower on two
    threads of a busy 2-core machine than on one (10 s against 0.5 s for 3 ms of flight)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_free_flight_keeps_momentum_and_energy():
    """Before the contact (the lowest vertex reaches z = 0 at 3.98 ms) the sphere flies free: internal
    forces sum to zero and the undeformed body stays undeformed, so the centre of mass follows
    symplectic Euler's ballistic sequence (v_k = -5 - g k dt, z_n = z_0 + dt sum v_k), the lowest
    vertex moves with it, and the com's mechanical energy changes only by the integrator's
    -g^2 dt t / 2 per unit mass."""
    dt, duration = 2e-6, 3e-3
    p = explicit_peer(300, dt, duration=duration)
    start = explicit_peer(300, dt, duration=dt)  # one step: the initial com, read back
    assert "failed" not in p and p["steps"] == 1500
    n = p["steps"]
    t = n * dt
    v_end = -SPEED - G * t
    np.testing.assert_allclose(p["final_vel"], [0.0, 0.0, v_end], rtol=0, atol=1e-10)
    z0 = start["final_com"][2] - dt * (-SPEED - G * dt)  # back out the one step taken
    z_end = z0 + dt * sum(-SPEED - G * k * dt for k in range(1, n + 1))
    np.testing.assert_allclose(p["final_com"], [0.0, 0.0, z_end], rtol=0, atol=1e-10)
    assert p["min_z"] == pytest.approx(0.02 + (z_end - z0), abs=1e-10)  # the lowest point started 2 cm up
    e0 = 0.5 * SPEED**2 + G * z0
    e1 = 0.5 * v_end**2 + G * z_end
    assert e1 - e0 == pytest.approx(-0.5 * G**2 * dt * t, rel=1e-3)  # symplectic Euler's drift, nothing more
    assert p["restitution"] == pytest.approx(-(SPEED + G * dt) / SPEED)  # still falling: no rebound


def test_matches_rbadv_on_the_drop_within_the_documented_tolerance():
    """The drop of docs/speed-accuracy.md (304 tets, 5 m/s, both read off the same 10 ms samples),
    cut at 0.02 s, 6 ms after the bounce ends (the sampled rebound is the first sample's, as in the
    0.25 s run): the peer gives its documented rebound 0.9962, and rbadv at its defaults lies within
    the 1 % / 1 cm target of it (measured: 0.9870, 0.93 %; com 0.5 mm apart at 0.02 s)."""
    from rbadv.scene.outcome import rigid_motion
    from rbadv.sim.drop import drop_simulator
    from rbadv.sim.model import SimOptions

    peer = explicit_peer(300, 2e-6, duration=0.02, sample_dt=0.01)
    assert peer["restitution_sampled"] == pytest.approx(0.9962, abs=1e-4)
    tr = drop_simulator(target_tets=300, options=SimOptions(h=0.01)).rollout(2)
    rm = rigid_motion(tr, 0)
    e = float(rm.lin_vel[:, 2].max()) / SPEED
    assert abs(e - peer["restitution_sampled"]) / peer["restitution_sampled"] <= 0.01
    assert np.linalg.norm(rm.com[-1] - np.asarray(peer["final_com"])) <= 0.01


def test_a_step_above_the_stability_limit_is_reported_as_diverged():
    """Explicit stepping is stable below ~3e-6 s for these 1.5 cm tets at 65 GPa; far above, the run
    says it diverged instead of returning numbers."""
    p = explicit_peer(300, 1e-4, duration=0.01)
    assert p["failed"] == "diverged (NaN)"
