"""The explicit peer: a reference explicit integrator of the drop test.

A sphere (r 0.121 m, rbadv's ``sphere_mesh``; E = 65 GPa, nu = 0.3, rho = 2500 kg/m^3; its lowest
point 2 cm above z = 0, every vertex at -5 m/s, gravity -9.8 m/s^2) stepped by symplectic Euler with
rbadv's stable Neo-Hookean forces, lumped masses (the consistent mass matrix's row sums) and a
penalty plane at z = 0. It is a different model of the drop from rbadv's implicit one (no barrier,
no consistent mass matrix). At its finest step (2e-6 s; stable below ~3e-6 s for 1.5 cm tets at
65 GPa) it is the converged answer of docs/speed-accuracy.md and docs/peers.md; rbadv at
convergence ends 7.1 mm and 0.69 % (sampled rebound) away from it.

Moved here unchanged from ``scripts/bench_tradeoff.py``. ``scripts/bench_tradeoff.py``,
``bench_impacts.py``, ``bench_step_tol.py`` and ``bench_peers.py`` run it.
"""
from __future__ import annotations

import time

import numpy as np


def explicit_peer(base_tets: int, dt: float, *, k_penalty: float = 1e9, duration: float = 0.25,
                  sample_dt: float | None = None) -> dict:
    """Peer simulator: explicit symplectic-Euler FEM (same mesh, stable Neo-Hookean forces,
    consistent-mass lumped) with a penalty plane, on the drop test. Returns timings and
    the final centre-of-mass state; with ``sample_dt`` also the restitution read off samples
    every sample_dt [s] (``restitution_sampled``: largest sampled com rebound speed / 5 m/s,
    as the implicit runs' output samples give it)."""
    import torch

    from rbadv.sim.material import stable_neo_hookean_params
    from rbadv.sim.drop import sphere_mesh
    from rbadv.sim.energies import neo_hookean as nh

    m = sphere_mesh(0.121, base_tets)
    x = m.vertices - [0, 0, m.vertices[:, 2].min() - 0.02]
    rest = torch.tensor(x)
    tets = torch.tensor(m.tets)
    dmi, vol = nh.rest_shape_inverse(rest, tets)
    T = len(m.tets)
    mu, lam = stable_neo_hookean_params(torch.full((T,), 6.5e10), torch.full((T,), 0.3))
    one = torch.ones(T)
    mass = np.zeros(len(x))
    np.add.at(mass, m.tets.reshape(-1), np.repeat(2500 * vol.numpy() / 4, 4))
    v = np.zeros_like(x)
    v[:, 2] = -5.0
    q = x.copy()
    g = np.array([0, 0, -9.8])
    steps = int(round(duration / dt))
    vz_max = -np.inf
    every = None if sample_dt is None else int(round(sample_dt / dt))
    sampled = []
    t0 = time.perf_counter()
    for k in range(steps):
        f = -nh.gradient(torch.from_numpy(q), tets, dmi, vol, mu, lam, one, len(q)).numpy()
        pen = np.minimum(q[:, 2], 0.0)
        f[:, 2] -= k_penalty * pen
        v += dt * (f / mass[:, None] + g)
        q += dt * v
        vz_max = max(vz_max, float(mass @ v[:, 2]) / mass.sum())
        if every and (k + 1) % every == 0:
            sampled.append(float(mass @ v[:, 2]) / mass.sum())
        if not np.isfinite(q).all():
            return dict(dt=dt, steps=steps, failed="diverged (NaN)", wall_s=time.perf_counter() - t0)
    wall = time.perf_counter() - t0
    com = mass @ q / mass.sum()
    vel = mass @ v / mass.sum()
    out = dict(dt=dt, steps=steps, wall_s=wall, final_com=com.tolist(), final_vel=vel.tolist(),
               min_z=float(q[:, 2].min()), restitution=vz_max / 5.0)
    if every:
        out["restitution_sampled"] = max(sampled) / 5.0
    return out
