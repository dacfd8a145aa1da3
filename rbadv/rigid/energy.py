"""Mechanical energy of rigid runs, and the check that a run does not gain any.

With only static obstacles, the mechanical energy of a scene's free bodies,

    E = Σ_b ½ m_b |v_b|² + ½ ω_bᵀ R_b I_b R_bᵀ ω_b − m_b g·c_b,

never grows: contacts and friction only take energy away. A contact model tuned outside
what it can do physically (MuJoCo with no contact damping, PyBullet with restitution 1 on a
spinning, rubbing box) can add energy at an impact (docs/reliability.md §1).
:func:`first_contact_energy` measures the gain over a run's first
contact and over the whole run, relative to the run's largest kinetic energy; a gain above
:data:`ENERGY_GAIN_TOL` makes the run unphysical. A driven (kinematic) body such as the bat
does work on the others, so scenes with one are not checked (``physical`` None).

The contact is found from the centre-of-mass accelerations, as in
:func:`rbadv.rigid.restitution.first_impact`: the first run of sample intervals in which any
body's acceleration departs from gravity by more than ``accel_tol``.
"""
from __future__ import annotations

import numpy as np

from rbadv.rigid.kinematics import quat_to_matrix

ENERGY_GAIN_TOL = 0.02
"""largest energy gain (over the first contact, or over the run) as a fraction of the run's largest
kinetic energy that still counts as physical: well above the measure's own noise on runs without a
real gain (docs/reliability.md §1)."""


def body_energy(traj, mass: float, inertia, gravity) -> tuple[np.ndarray, np.ndarray]:
    """(mechanical energy E (S,) [J], kinetic energy K (S,) [J]) of one rigid trajectory.

    ``inertia`` (3, 3) [kg m²] about the com in the mesh frame at sample 0 (the frame
    ``traj.quat`` rotates from); ``gravity`` (3,) [m/s²]; the potential is −m g·com, so E's
    zero is the world origin."""
    R = quat_to_matrix(np.asarray(traj.quat, np.float64))
    I = np.asarray(inertia, np.float64)
    w = np.asarray(traj.ang_vel, np.float64)
    v = np.asarray(traj.lin_vel, np.float64)
    Iw = np.einsum("sij,jk,slk->sil", R, I, R)
    K = 0.5 * mass * (v * v).sum(1) + 0.5 * np.einsum("si,sij,sj->s", w, Iw, w)
    U = -mass * np.asarray(traj.com, np.float64) @ np.asarray(gravity, np.float64)
    return K + U, K


def scene_energy(trajs: dict, bodies, gravity) -> tuple[np.ndarray, np.ndarray]:
    """Total (E, K) (S,) [J] of the free bodies ``bodies`` (RigidBody list: mass, inertia)
    in the run ``trajs`` ({name: RigidTrajectory})."""
    E = K = 0.0
    for b in bodies:
        e, k = body_energy(trajs[b.name], b.mass, b.inertia, gravity)
        E, K = E + e, K + k
    return np.asarray(E, float), np.asarray(K, float)


def first_contact(trajs: dict, gravity, *, accel_tol: float = 0.5) -> tuple[int, int] | None:
    """(k_in, k_out) sample indices bracketing the first contact of any body in ``trajs``
    (k_out the first sample after it; the last sample if it has not ended), or None."""
    g = np.asarray(gravity, np.float64)
    first = None
    for rt in trajs.values():
        t = np.asarray(rt.times, np.float64)
        if t.size < 2:
            continue
        acc = np.diff(np.asarray(rt.lin_vel, np.float64), axis=0) / np.diff(t)[:, None] - g
        idx = np.flatnonzero(np.linalg.norm(acc, axis=1) > accel_tol)
        if idx.size == 0:
            continue
        k0 = k1 = int(idx[0])
        for k in idx[1:]:
            if k != k1 + 1:
                break
            k1 = int(k)
        if first is None or k0 < first[0]:
            first = (k0, k1 + 1)
        elif k0 == first[0]:
            first = (k0, max(first[1], k1 + 1))
    return first


def first_contact_energy(trajs: dict, bodies, gravity, *, kinematic: bool = False,
                         tol: float = ENERGY_GAIN_TOL, accel_tol: float = 0.5) -> dict:
    """The energy record of one rigid run ({name: RigidTrajectory}; ``bodies`` its free
    RigidBody list, for masses and inertias).

    Gains are fractions of K_ref, the largest total kinetic energy in the run (the energy the
    contacts have to work with; a body at rest from the start has none before it is struck):

    - ``energy_gain``: (E(t_out) − E(t_in)) / K_ref over the first contact [t_in, t_out];
    - ``energy_gain_run``: max over samples of (E(t) − E(0)) / K_ref (a later contact);

    ``physical``: both <= ``tol``; None when not checked (``note`` says why: a driven body does
    work, or there was no contact). Also ``energy_J`` (S,) total mechanical energy [J],
    ``energy_initial_J``, ``kinetic_ref_J``, ``contact_t_in_s`` / ``contact_t_out_s``,
    ``energy_in_J`` / ``energy_out_J``, ``energy_gain_tol``."""
    E, K = scene_energy(trajs, bodies, gravity)
    t = np.asarray(next(iter(trajs.values())).times, np.float64)
    out = dict(energy_J=E, energy_initial_J=float(E[0]), kinetic_ref_J=None, energy_gain=None,
               energy_gain_run=None, energy_gain_tol=float(tol), physical=None, note=None,
               contact_t_in_s=None, contact_t_out_s=None, energy_in_J=None, energy_out_J=None)
    if not (np.isfinite(E).all() and np.isfinite(K).all()):
        out.update(physical=False, note="non-finite energy")
        return out
    win = first_contact({b.name: trajs[b.name] for b in bodies}, gravity, accel_tol=accel_tol)
    if win is None:
        out["note"] = "not checked: no contact in the run"
        return out
    k_in, k_out = win
    K_ref = float(K.max())
    scale = K_ref if K_ref > 0 else 1.0
    gain = (float(E[k_out]) - float(E[k_in])) / scale
    gain_run = float((E - E[0]).max()) / scale
    out.update(kinetic_ref_J=K_ref, contact_t_in_s=float(t[k_in]), contact_t_out_s=float(t[k_out]),
               energy_in_J=float(E[k_in]), energy_out_J=float(E[k_out]), energy_gain=gain, energy_gain_run=gain_run)
    if kinematic:
        out["note"] = "not checked: a driven (kinematic) body does work on the free bodies"
    else:
        out["physical"] = bool(gain <= tol and gain_run <= tol)
    return out


def energy_summary(record: dict) -> dict:
    """``record`` (:func:`first_contact_energy`) without its time series: the JSON part."""
    return {k: v for k, v in record.items() if k != "energy_J"}
