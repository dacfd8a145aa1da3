"""Resolved impacts as the impact benchmarks read them: the first impact's restitution off the
centre-of-mass samples, and one construct-stage run with its figures.

Moved here unchanged from ``scripts/bench_impacts.py``, which runs every scene through
:func:`run_stage`; ``scripts/bench_step_tol.py`` reads the drop's bounce with :func:`restitution`
and ``scripts/calibrate_damping.py`` bisects the viscosity on :func:`run_stage`'s restitution.
"""
from __future__ import annotations

import time

import numpy as np

MEASURED = dict(bat="ball")
"""the body whose bounce a scene's outcome hinges on (default: the attacked one)"""


def restitution(rm, g, threshold: float = 0.5) -> float:
    """Normal restitution of the stage's first impact, from the com samples around it. The
    impact is the first run of output steps whose mean acceleration departs from gravity by more
    than ``threshold`` [m/s^2]; its normal is along that acceleration (gravity removed). In one
    output step: the contact instant is where the ballistic parabolas before and after meet, and
    the normal speeds in and out are taken there. Over several steps (a contact the output step
    does not separate): the speeds at the run's ends, gravity's share over the run split evenly."""
    g = np.zeros(3) if g is None else np.asarray(g, float)
    t, c, v = rm.times, rm.com, rm.lin_vel
    a = np.diff(v, axis=0) / np.diff(t)[:, None] - g
    hit = np.linalg.norm(a, axis=1) > threshold
    if not hit.any():
        return float("nan")
    k0 = int(np.argmax(hit))
    k1 = k0
    while k1 + 1 < len(hit) and hit[k1 + 1]:
        k1 += 1
    dv = v[k1 + 1] - v[k0] - g * (t[k1 + 1] - t[k0])
    n = dv / np.linalg.norm(dv)
    gn = g @ n
    u0, u1 = v[k0] @ n, v[k1 + 1] @ n
    h = t[k1 + 1] - t[k0]
    if k1 > k0:
        return float(-(u1 - gn * h / 2) / (u0 + gn * h / 2))
    p0, p1 = c[k0] @ n, c[k1 + 1] @ n
    # p0 + u0 tau + gn tau^2 / 2 = p1 - u1 (h - tau) + gn (h - tau)^2 / 2, for tau in [0, h]
    B, C = u0 - u1 + gn * h, p0 - p1 + u1 * h - 0.5 * gn * h * h
    tau = -C / B if B != 0 else 0.5 * h
    tau = min(max(tau, 0.0), h)
    return float(-(u1 - gn * (h - tau)) / (u0 + gn * tau))


def run_stage(scene, size: str, material: str, options: dict) -> dict:
    """The construct stage of ``scene`` at ``size`` with ``material`` ("reference", "stiff", ...) and
    the SimOptions overrides ``options``: the measured body's (:data:`MEASURED`) first-impact
    restitution, final centre of mass and orientation, the largest gain of mechanical energy with the
    dissipated energy counted back (relative to the initial energy, and to the largest kinetic
    energy), step counts and wall time; ``failed`` (and the wall time) when the simulator raises."""
    from rbadv.runtime.errors import SimulationError
    from rbadv.scene.build import build_stage
    from rbadv.scene.outcome import rigid_motion

    sm = build_stage(scene, "construct", size=size, options=options)
    sim = sm.simulator(material)
    body = MEASURED.get(scene.name, scene.attacked_template)
    t0 = time.perf_counter()
    try:
        tr = sim.rollout(sm.steps)
    except SimulationError as e:
        return dict(failed=str(e)[:300], wall_s=time.perf_counter() - t0)
    wall = time.perf_counter() - t0
    names = [b.instance.name for b in sm.bodies]
    rm = rigid_motion(tr, names.index(next(b.instance.name for b in sm.bodies if b.instance.template == body)))
    E = tr.diagnostics["energy_J"] + np.cumsum(tr.diagnostics["dissipated_J"])  # dissipated energy counted back
    E0 = sim.mechanical_energy(tr.positions[0], tr.velocities[0])
    d = tr.diagnostics
    ke = max(sim.kinetic_energy(v) for v in tr.velocities)
    return dict(wall_s=wall, restitution=restitution(rm, scene.gravity), final_com=rm.com[-1].tolist(),
                final_velocity=rm.lin_vel[-1].tolist(),
                final_quat=rm.quat[-1].tolist(), energy_gain=float((E.max() - E0) / abs(E0)),
                energy_gain_ke=float((E.max() - E0) / ke),
                internal_steps=int(d["substeps"].sum()), rejected=int(d["rejected"].sum()),
                retries=int(d["retries"].sum()), newton_iterations=int(d["newton_iterations"].sum()),
                h_min=float(np.nanmin(d["h_min"])), dissipated_J=float(d["dissipated_J"].sum()))
