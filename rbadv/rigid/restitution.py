"""Measure a body's first rebound and calibrate an engine's contact parameter to it.

Neither rigid engine takes a restitution the way the FEM produces it, so each engine's
contact parameter is calibrated per scene (on the uniform reference object only) so that
its first rebound matches the stiff FEM baseline's. The measurement works on any
:class:`~rbadv.recording.trajectory.RigidTrajectory` (rigid engine or read off an FEM body), from the
centre-of-mass velocity alone:

- the impact is the first run of sample intervals whose mean acceleration departs from
  gravity by more than ``accel_tol``, from sample t_in to sample t_out;
- the contact impulse per unit mass is J = v(t_out) − v(t_in) − g (t_out − t_in), its
  direction n = J/|J| the impact normal;
- the instant t* of an equivalent instantaneous impulse follows from the positions,
  x(t_out) = x(t_in) + v(t_in) τ + ½ g τ² + J (t_out − t*), so that coarse samples
  (the scenes' 0.01 s) do not bias the result by gravity: v_in = v(t_in) + g (t* − t_in),
  v_out = v_in + J;
- e_normal = −v_out·n / v_in·n and tangential_ratio = v_out·t / |v_in,t|, with t the unit
  tangential part of v_in (None when v_in has no tangential part);
- a body still in contact at the last sample with no normal velocity left (it came to rest
  on the surface or slides along it) has e_normal = 0.

The impact normal n should be given when there is friction (it tilts the impulse).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from rbadv.runtime.errors import check_finite
from rbadv.rigid.engines import ENGINES, get_engine
from rbadv.rigid.spec import Plane, RigidScene
from rbadv.recording.trajectory import RigidTrajectory


@dataclass(frozen=True)
class ImpactMeasure:
    """The first impact of a trajectory (see the module docstring for the definitions)."""

    e_normal: float
    """normal restitution of the com velocity (0: no rebound, 1: elastic)"""
    tangential_ratio: float | None
    """outgoing / incoming tangential com velocity (signed; None if no tangential part)"""
    normal: np.ndarray
    """impact normal (direction of the contact impulse), unit, shape (3,)"""
    t_in: float
    """last sample time before the contact [s]"""
    t_out: float
    """first sample time after the contact [s]"""
    t_impact: float
    """instant of the equivalent instantaneous impulse, in [t_in, t_out] [s]"""
    v_in: np.ndarray
    """com velocity just before the impact (free flight from t_in to t_impact) [m/s], (3,)"""
    v_out: np.ndarray
    """com velocity just after the impact (v_in + J) [m/s], shape (3,)"""
    ang_vel_in: np.ndarray
    """angular velocity at t_in [rad/s], shape (3,)"""
    ang_vel_out: np.ndarray
    """angular velocity at t_out [rad/s], shape (3,)"""


def first_impact(
    traj: RigidTrajectory,
    gravity,
    *,
    normal=None,
    accel_tol: float = 0.5,
    max_gap: int = 0,
) -> ImpactMeasure:
    """The first impact in ``traj`` (ValueError if there is none).

    gravity: (3,) [m/s²]; normal: (3,) the surface normal at the impact if known (pointing
    away from the obstacle); None: the direction of the contact impulse, which is the
    normal only for frictionless contact (friction tilts it); accel_tol: departure of an
    interval's mean acceleration from gravity that marks contact [m/s²]; max_gap: flagged
    intervals separated by at most this many unflagged ones belong to the same impact.
    """
    if normal is not None:
        normal = np.asarray(normal, dtype=np.float64)
        if normal.shape != (3,) or not np.isfinite(normal).all() or np.linalg.norm(normal) < 1e-12:
            raise ValueError("normal: expected a finite nonzero direction of shape (3,)")
        normal = normal / np.linalg.norm(normal)
    g = np.asarray(gravity, dtype=np.float64)
    if g.shape != (3,):
        raise ValueError(f"gravity: expected shape (3,), got {g.shape}")
    if not accel_tol > 0:
        raise ValueError(f"accel_tol: must be > 0 m/s², got {accel_tol}")
    t = np.asarray(traj.times, dtype=np.float64)
    v = np.asarray(traj.lin_vel, dtype=np.float64)
    check_finite("traj.lin_vel", v)
    if t.ndim != 1 or v.shape != (t.size, 3) or t.size < 3:
        raise ValueError("traj: need at least 3 samples with lin_vel of shape (S, 3)")
    dt = np.diff(t)
    acc = np.diff(v, axis=0) / dt[:, None] - g
    flag = np.linalg.norm(acc, axis=1) > accel_tol
    idx = np.flatnonzero(flag)
    if idx.size == 0:
        raise ValueError("traj: no impact found (com acceleration never departs from gravity)")
    k0 = k1 = int(idx[0])
    for k in idx[1:]:
        if k - k1 - 1 <= max_gap:
            k1 = int(k)
        else:
            break
    w = np.asarray(traj.ang_vel, dtype=np.float64)
    if k1 == t.size - 2:
        # still in contact at the last sample: a body that came to rest on (or slides
        # along) the surface has e = 0; anything else is not a finished impact
        J0 = v[k0 + 1] - v[k0] - g * dt[k0]
        n = J0 / np.linalg.norm(J0) if normal is None else normal
        v_in = v[k0]
        vn_in = float(v_in @ n)
        if vn_in >= 0 or abs(float(v[-1] @ n)) > 1e-3 * abs(vn_in):
            raise ValueError("traj: the first impact has not ended by the last sample")
        vt = v_in - vn_in * n
        nvt = np.linalg.norm(vt)
        ratio = float(v[-1] @ (vt / nvt)) / nvt if nvt > 1e-9 * np.linalg.norm(v_in) else None
        return ImpactMeasure(0.0, ratio, n, float(t[k0]), float(t[-1]), float(t[k0]),
                             v_in.copy(), v[-1].copy(), w[k0].copy(), w[-1].copy())
    v_in, v_out = v[k0], v[k1 + 1]
    t_in, t_out = float(t[k0]), float(t[k1 + 1])
    tau = t_out - t_in
    J = v_out - v_in - g * tau
    n = J / np.linalg.norm(J) if normal is None else normal
    # impact instant t* of an equivalent instantaneous impulse, from the positions:
    # x_out = x_in + v_in τ + ½ g τ² + J (t_out − t*)
    x = np.asarray(traj.com, dtype=np.float64)
    check_finite("traj.com", x)
    miss = x[k1 + 1] - x[k0] - v_in * tau - 0.5 * g * tau**2
    t_star = t_out - float(miss @ J) / float(J @ J)
    t_star = min(max(t_star, t_in), t_out)
    v_before = v_in + g * (t_star - t_in)
    vn_in = float(v_before @ n)
    if vn_in >= 0:
        raise ValueError("traj: the impact's incoming velocity does not approach the surface")
    v_after = v_before + J
    e = -float(v_after @ n) / vn_in
    vt = v_before - vn_in * n
    nvt = np.linalg.norm(vt)
    ratio = float(v_after @ (vt / nvt)) / nvt if nvt > 1e-9 * np.linalg.norm(v_before) else None
    return ImpactMeasure(
        e_normal=e,
        tangential_ratio=ratio,
        normal=n,
        t_in=t_in,
        t_out=t_out,
        t_impact=t_star,
        v_in=v_before,
        v_out=v_after,
        ang_vel_in=w[k0].copy(),
        ang_vel_out=w[k1 + 1].copy(),
    )


def simulate(engine: str, scene: RigidScene, params=None) -> dict[str, RigidTrajectory]:
    """Run ``scene`` in ``engine`` ("mujoco" or "pybullet"; ``rbadv.rigid.engines``)."""
    return get_engine(engine).simulate(scene, params)


def measure_restitution(
    engine: str,
    scene_factory: Callable[[], RigidScene],
    params=None,
    *,
    body: str | None = None,
    normal=None,
    accel_tol: float = 0.5,
) -> tuple[float, float | None]:
    """(e_normal, tangential_ratio) of the first impact of ``body`` (default: the scene's
    first body) in ``scene_factory()`` run by ``engine`` with ``params``.

    normal: (3,) surface normal of the impact; None: the normal of the scene's only plane if
    it has exactly one obstacle and that is a plane, else the impulse direction (see
    :func:`first_impact`)."""
    scene = scene_factory()
    trajs = simulate(engine, scene, params)
    name = body if body is not None else scene.bodies[0].name
    if name not in trajs:
        raise ValueError(f"body: {name!r} is not a body of the scene ({sorted(trajs)})")
    if normal is None and len(scene.obstacles) == 1 and isinstance(scene.obstacles[0], Plane):
        normal = scene.obstacles[0].normal
    m = first_impact(trajs[name], scene.gravity, normal=normal, accel_tol=accel_tol)
    return m.e_normal, m.tangential_ratio


KNOBS = {name: e.knob for name, e in ENGINES.items()}
"""the contact parameter each engine's calibration varies (``Engine.knob``)"""


def knob_params(engine: str, x: float, base=None):
    """Contact parameters at knob position x in [0, 1] (e falls as x grows), others as in
    ``base`` (default: the engine's defaults): MuJoCo damping = 2x · 2√stiffness (damping ratio
    ζ from 0 to 2; larger ζ stops being monotone, damping·h too large for the step), PyBullet
    restitution = 1 − x (each engine's ``at_knob``)."""
    x = float(x)
    if not 0.0 <= x <= 1.0:
        raise ValueError(f"x: knob position must lie in [0, 1], got {x}")
    return get_engine(engine).knob_params(x, base)


@dataclass
class Calibration:
    """What :func:`calibrate_contact` chose for one engine."""

    params: object
    """the contact parameters (MujocoContactParams or PybulletContactParams)"""
    x: float
    """knob position in [0, 1] (:func:`knob_params`)"""
    e_normal: float
    """first-rebound normal restitution measured with ``params``"""
    tangential_ratio: float | None
    status: str
    """"ok" (target met), "not_converged", "out_of_reach" (target outside ``reach``; the closest
    setting that gains no energy is used), "energy_limited" (the setting that meets the target
    gains energy; the closest one that does not is used) or "energy_gain_everywhere" (even the
    most dissipative setting gains energy: it is used, and the runs are flagged)"""
    reach: list
    """[e at the dissipative end or None (no measurable rebound), e at the elastic end]"""
    evaluations: int
    """engine runs made"""
    energy: dict
    """``rbadv.rigid.energy.first_contact_energy`` of the chosen setting's run (no series)"""
    note: str | None = None
    """one line for the user when the target could not be used as it is (None when "ok")"""


def calibrate_contact(engine: str, target: float, rs: RigidScene, *, body: str | None = None, normal=None,
                      base=None, tol: float = 1e-4, max_iter: int = 40, energy_tol: float | None = None,
                      x_tol: float = 1e-3) -> Calibration:
    """The knob position (:func:`knob_params`) at which ``body``'s first rebound in ``rs`` has
    normal restitution ``target``, by bisection accelerated by secant steps (e falls as x grows).

    A run whose first impact cannot be measured (the body still in contact and moving at the end:
    a strongly damped landing) counts as below any target; a target of 0 (within ``tol``) is then
    the dissipative end itself. A target outside what the engine reaches uses the nearest end.
    Then the energy: a setting whose run gains mechanical energy (``rbadv.rigid.energy``, more
    than ``energy_tol`` of its largest kinetic energy, over the first contact or over the run) is
    never returned while a more dissipative one gains none: the boundary is bisected (to
    ``x_tol``) and its dissipative side used; ``note`` says so in one line. Scenes with a driven
    body are not energy-checked (it does work on the others).
    """
    from rbadv.rigid.energy import ENERGY_GAIN_TOL, energy_summary, first_contact_energy

    knob = get_engine(engine).knob
    target = float(target)
    check_finite("target_e", target)
    energy_tol = ENERGY_GAIN_TOL if energy_tol is None else float(energy_tol)
    name = body if body is not None else rs.bodies[0].name
    kinematic = bool(rs.kinematic_bodies())
    runs: dict[float, tuple] = {}

    def run(x):
        """(e, ratio) or None, and the energy record, of knob position x (cached)."""
        if x not in runs:
            trajs = simulate(engine, rs, knob_params(engine, x, base))
            if name not in trajs:
                raise ValueError(f"body: {name!r} is not a body of the scene ({sorted(trajs)})")
            try:
                m = first_impact(trajs[name], rs.gravity, normal=normal)
                meas = (m.e_normal, m.tangential_ratio)
            except ValueError as exc:
                if "has not ended" not in str(exc):
                    raise
                meas = None
            runs[x] = (meas, energy_summary(first_contact_energy(trajs, rs.bodies, rs.gravity, kinematic=kinematic,
                                                                 tol=energy_tol)))
        return runs[x]

    def e_of(x):
        return run(x)[0]

    lo, hi = 0.0, 1.0
    m_lo = e_of(lo)
    if m_lo is None:
        raise ValueError(f"calibration of {engine}: no measurable rebound even at the elastic end")
    m_hi = e_of(hi)
    reach = [None if m_hi is None else m_hi[0], m_lo[0]]
    if target >= m_lo[0] - tol:
        x, m = lo, m_lo
        status = "ok" if abs(m_lo[0] - target) <= tol else "out_of_reach"
    elif m_hi is not None and target <= m_hi[0] + tol:
        x, m = hi, m_hi
        status = "ok" if abs(m_hi[0] - target) <= tol else "out_of_reach"
    elif target <= tol and m_hi is None:
        # e = 0 asked for and the dissipative end has no rebound at all: that end, not the first
        # knob position whose rebound rounds to 0 (PyBullet gives e = 0 at 0.1 m/s from a
        # restitution of 0.25 down; a struck stack still bounces at 0.25)
        x, m, status = hi, (0.0, None), "ok"
    else:
        best = (lo, m_lo)
        e_lo, e_hi = m_lo[0], (None if m_hi is None else m_hi[0])
        for _ in range(max_iter):
            if e_hi is not None and e_lo != e_hi:
                xn = lo + (hi - lo) * (e_lo - target) / (e_lo - e_hi)
                if not lo + 0.02 * (hi - lo) < xn < hi - 0.02 * (hi - lo):
                    xn = 0.5 * (lo + hi)
            else:
                xn = 0.5 * (lo + hi)
            mn = e_of(xn)
            if mn is not None and abs(mn[0] - target) < abs(best[1][0] - target):
                best = (xn, mn)
            if mn is not None and abs(mn[0] - target) <= tol:
                break
            if mn is not None and mn[0] > target:
                lo, e_lo = xn, mn[0]
            else:
                hi, e_hi = xn, None if mn is None else mn[0]
        x, m = best
        status = "ok" if abs(m[0] - target) <= 10 * tol else "not_converged"
    value = lambda x_: float(getattr(knob_params(engine, x_, base), knob))  # noqa: E731
    note = None
    reach_words = (f"target e = {target:.4f} is out of reach here (e = {_fmt(reach[0])} to {reach[1]:.4f} at the"
                   f" ends of the {knob} range)")
    if status == "out_of_reach":
        note = f"{engine}: {reach_words}; {knob} = {value(x):.6g} (e = {m[0]:.4f}), the closest setting, gains no energy"
    energy = run(x)[1]
    if energy["physical"] is False:
        gain0 = max(energy["energy_gain"] or 0.0, energy["energy_gain_run"] or 0.0)
        x0 = x
        if run(1.0)[1]["physical"] is False:
            x = 1.0
            status = "energy_gain_everywhere"
        else:
            a, b = x, 1.0  # a gains energy, b does not
            while b - a > x_tol:
                mid = 0.5 * (a + b)
                if run(mid)[1]["physical"] is False:
                    a = mid
                else:
                    b = mid
            x = b
            status = "out_of_reach" if status == "out_of_reach" else "energy_limited"
        m = e_of(x) or (0.0, None)
        energy = run(x)[1]
        why = (f"{reach_words}; the closest end, {knob} = {value(x0):.6g}," if note is not None
               else f"target e = {target:.4f} needs {knob} = {value(x0):.6g}, which")
        if status == "energy_gain_everywhere":
            gain1 = max(energy["energy_gain"] or 0.0, energy["energy_gain_run"] or 0.0)
            note = (f"{engine}: {why} gains {gain0:.1%} energy, and so does every setting up to {knob} ="
                    f" {value(x):.6g} (gain {gain1:.1%}): that one is used and its runs are flagged")
        else:
            note = (f"{engine}: {why} gains {gain0:.1%} energy; using {knob} = {value(x):.6g} (e = {m[0]:.4f}),"
                    " the closest setting that gains none")
    return Calibration(knob_params(engine, x, base), float(x), float(m[0]), m[1], status, reach, len(runs),
                       energy, note)


def _fmt(e) -> str:
    return "no rebound" if e is None else f"{e:.4f}"


def calibrate_restitution(
    engine: str,
    target_e: float,
    make_scene: Callable[[], RigidScene],
    *,
    base_params=None,
    body: str | None = None,
    normal=None,
    tol: float = 1e-4,
    max_iter: int = 60,
    return_measure: bool = False,
):
    """Contact parameters for ``engine`` whose first rebound in ``make_scene()`` has normal
    restitution ``target_e`` (to ``tol``): :func:`calibrate_contact` (the evaluation's own
    calibration) on one knob, others as in ``base_params``:

    - mujoco: ``damping`` (as a damping ratio of ``stiffness``, ζ in [0, 2]);
    - pybullet: ``restitution`` in [0, 1].

    normal: as in :func:`measure_restitution` (None: the scene's only plane's, if that is all it
    has). Returns the params (``(params, e_measured)`` with ``return_measure=True``); a setting
    that would gain energy is replaced by the closest one that does not (see
    :func:`calibrate_contact`). ValueError if target_e is out of reach.
    """
    target_e = float(target_e)
    check_finite("target_e", target_e)
    if not 0.0 <= target_e <= 1.0:
        raise ValueError(f"target_e: must lie in [0, 1], got {target_e}")
    scene = make_scene()
    if normal is None and len(scene.obstacles) == 1 and isinstance(scene.obstacles[0], Plane):
        normal = scene.obstacles[0].normal
    cal = calibrate_contact(engine, target_e, scene, body=body, normal=normal, base=base_params, tol=tol,
                            max_iter=max_iter)
    if cal.status == "out_of_reach":
        lo = "no rebound" if cal.reach[0] is None else f"{cal.reach[0]:.4f}"
        raise ValueError(f"target_e: {target_e} is outside what {engine} reaches here, [{lo}, {cal.reach[1]:.4f}]")
    return (cal.params, cal.e_normal) if return_measure else cal.params
