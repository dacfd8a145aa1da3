"""Each rigid engine's one contact knob, calibrated to the FEM's first rebound (never an
adversarial object).

Per scene, size and engine the knob (``rbadv.rigid.engines``: MuJoCo's damping, PyBullet's
restitution) is set so that the uniform reference object's first rebound in the scene's
calibration stage (``construct``, or the demo with ``[calibration] stage = "demo"``) has the
normal restitution the stiff FEM baseline shows there, or the one the scene states
(``[calibration] restitution``). The search is :func:`rbadv.rigid.restitution.calibrate_contact`;
results are cached (:mod:`rbadv.evaluation.cache`).
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from rbadv.runtime.errors import SimulationError
from rbadv.evaluation.cache import CACHE_DIR, CALIBRATION_VERSION, cache_file, cache_key, read_cache, write_cache
from rbadv.rigid.engines import ENGINE_NAMES, ENGINES, get_engine
from rbadv.scene import check_size
from rbadv.recording.trajectory import Trajectory

RIGID_CALIBRATION_SPAN = 3.0
"""the rigid calibration runs last this many construct-stage durations"""


def calibration_body(scene, stage: str = "construct") -> str:
    """The body whose first rebound is calibrated: the first unswung body of the attacked
    template in ``stage``, else its first unswung body (the bat scene: the ball)."""
    insts = [b for b in scene.stage(stage).bodies if b.swing is None]
    if not insts:
        raise ValueError(f"{scene.path}: stage {stage} has no free body to calibrate on")
    for b in insts:
        if scene.templates[b.template].attacked:
            return b.name
    return insts[0].name


def calibration_normal(scene, stage: str = "construct"):
    """The impact normal used by the calibration: the normal of the stage's only obstacle when
    that is a plane, else None (the direction of the contact impulse, which is the normal for
    frictionless contact)."""
    obs = scene.stage(stage).obstacles
    if len(obs) == 1 and obs[0].type == "plane":
        return np.asarray(obs[0].params["normal"], float)
    return None


def _plane_hit_time(points: np.ndarray, v: np.ndarray, g: np.ndarray, normal, point) -> float:
    """First time [s] a set of points (n, 3) moving rigidly with velocity v (3,) under gravity
    g (3,) (no rotation) reaches the plane, inf if never."""
    n = np.asarray(normal, float)
    d0 = float(((points - np.asarray(point, float)) @ n).min())
    a, b, c = 0.5 * float(g @ n), float(v @ n), d0
    if abs(a) < 1e-300:
        return c / -b if b < 0 else np.inf
    disc = b * b - 4 * a * c
    if disc < 0:
        return np.inf
    roots = sorted(((-b - np.sqrt(disc)) / (2 * a), (-b + np.sqrt(disc)) / (2 * a)))
    pos = [r for r in roots if r >= 0]
    return pos[0] if pos else np.inf


def calibration_scene(scene, size: str = "small", stage: str = "construct"):
    """``scene`` with its ``stage`` reduced to a clean first rebound: when the stage has
    several obstacles, all planes, only the plane the calibration body reaches first
    (ballistically, from the stage start) is kept — the star's floor and wall contacts
    overlap in time in the FEM, which would make one blurred 'impact' of both. Returns
    (scene, kept obstacle names)."""
    from rbadv.scene.build import build_stage

    st = scene.stage(stage)
    names = [o.name for o in st.obstacles] + [f"{b.name} (swung)" for b in st.bodies if b.swing is not None]
    if len(st.obstacles) <= 1 or any(o.type != "plane" for o in st.obstacles):
        return scene, names
    body = calibration_body(scene, stage)
    sm = build_stage(scene, stage, size=size)
    b = next(x for x in sm.bodies if x.instance.name == body)
    pts = b.mesh.vertices[b.mesh.surface_vertices]
    v = b.velocity.mean(0)
    g = np.zeros(3) if scene.gravity is None else np.asarray(scene.gravity, float)
    times = [_plane_hit_time(pts, v, g, o.params["normal"], o.params["point"]) for o in st.obstacles]
    k = int(np.argmin(times))
    reduced = dataclasses.replace(scene, **{stage: dataclasses.replace(st, obstacles=[st.obstacles[k]])})
    return reduced, [names[k]]


def default_calibration(scene) -> dict:
    """The calibration record of the engines' default contact parameters (no calibration)."""
    out = dict(scene=scene.name, status="uncalibrated", target=None, cached=False, obstacles=[])
    for name, engine in ENGINES.items():
        params = engine.params()
        out[name] = dict(knob=engine.knob, value=float(getattr(params, engine.knob)),
                         params=dataclasses.asdict(params), e_normal=None, tangential_ratio=None,
                         status="uncalibrated", reach=None, note=None, energy=None)
    return out


def params_from_dict(engine: str, d: dict):
    """Engine contact parameters from their dict (``dataclasses.asdict``)."""
    return get_engine(engine).params_from_dict(d)


def _impact_dict(m) -> dict:
    return dict(e_normal=float(m.e_normal),
                tangential_ratio=None if m.tangential_ratio is None else float(m.tangential_ratio),
                normal=m.normal.tolist(), t_in_s=m.t_in, t_out_s=m.t_out, t_impact_s=m.t_impact,
                v_in=m.v_in.tolist(), v_out=m.v_out.tolist())


def _concat(a: Trajectory, b: Trajectory) -> Trajectory:
    """``a`` followed by ``b`` (a rollout continued from ``a``'s last state; b's sample 0 is a's last)."""
    return dataclasses.replace(
        a, times=np.concatenate([a.times, b.times[1:]]), positions=np.concatenate([a.positions, b.positions[1:]]),
        velocities=np.concatenate([a.velocities, b.velocities[1:]]),
        diagnostics={k: np.concatenate([v, b.diagnostics[k]]) for k, v in a.diagnostics.items() if k in b.diagnostics})


def fem_first_rebound(sim, max_steps: int, body: str, gravity, *, normal=None, chunk: int = 4,
                      settle: int = 3):
    """Run ``sim`` (a Simulator) in chunks until ``body``'s first impact is over — ``settle``
    samples of free motion after it, so BDF-2's history has died down to (1/3)^settle of the
    jump — or ``max_steps``; returns (trajectory, ImpactMeasure of ``first_impact``)."""
    from rbadv.rigid.restitution import first_impact
    from rbadv.scene.outcome import rigid_motion

    traj, done, st = None, 0, None
    while done < max_steps:
        n = min(chunk, max_steps - done)
        part = sim.rollout(n, state=st)
        st = sim.final_state
        traj = part if traj is None else _concat(traj, part)
        done += n
        try:
            m = first_impact(rigid_motion(traj, body), gravity, normal=normal)
        except ValueError:
            continue
        if m.t_out + (settle - 0.5) * (traj.times[1] - traj.times[0]) <= traj.times[-1] and m.t_out < traj.times[-1]:
            return traj, first_impact(rigid_motion(traj, body), gravity, normal=normal)
    if traj is None:
        raise ValueError("max_steps: must be >= 1")
    return traj, first_impact(rigid_motion(traj, body), gravity, normal=normal)


def calibrate_knob(engine: str, target: float, rs, *, body: str, normal=None, tol: float = 1e-4,
                   max_iter: int = 40):
    """The calibration of one engine (:func:`rbadv.rigid.restitution.calibrate_contact`: first
    rebound of ``body`` in the rigid scene ``rs`` at normal restitution ``target``, never a
    setting that gains energy while a more dissipative one does not)."""
    from rbadv.rigid.restitution import calibrate_contact

    return calibrate_contact(engine, target, rs, body=body, normal=normal, tol=tol, max_iter=max_iter)


def _fem_target(cscene, stage: str, size: str, sm, body: str, g, normal):
    """The stiff FEM baseline's first rebound on the calibration stage, or the uniform
    reference's when the stiff run fails (flagged as the target's source) — never an
    adversarial object. Returns (trajectory, ImpactMeasure, source, wall [s], errors); the
    measure is None when both runs failed."""
    from rbadv.scene.build import build_stage

    errors, traj, fem, source, t0 = {}, None, None, None, time.perf_counter()
    for which in ("stiff", "reference"):
        t0 = time.perf_counter()
        try:
            traj, fem = fem_first_rebound(build_stage(cscene, stage, size=size).simulator(which), sm.steps,
                                          body, g, normal=normal)
            source = f"fem_{which}"
            break
        except (SimulationError, ValueError) as exc:
            errors[f"fem_{which}"] = str(exc)
    return traj, fem, source, time.perf_counter() - t0, errors


def _rigid_duration(cscene, stage: str, t_out: float | None) -> float:
    """How long the rigid calibration runs go: longer than the construct stage, so that a slow
    (damped) rebound ends in them; on the demo stage (its first rebound, not all of it) as long
    as that needs (``t_out``: the FEM rebound's end; None: the whole demo)."""
    if stage == "construct":
        return RIGID_CALIBRATION_SPAN * cscene.construct.duration
    if t_out is None:
        return cscene.demo.duration
    return min(cscene.demo.duration, RIGID_CALIBRATION_SPAN * t_out + 4 * cscene.demo.h)


def calibrate_scene(scene, size: str = "small", *, cache_dir: str | Path | None = CACHE_DIR,
                    refresh: bool = False, progress: bool = False) -> dict:
    """Per engine, the contact parameters whose first rebound of the uniform reference object
    in the scene's calibration stage (``construct``, or the demo with ``[calibration] stage =
    "demo"``) matches the stiff FEM baseline's normal restitution there.

    The stage is :func:`calibration_scene`'s (first-hit plane only when it has several), the
    body :func:`calibration_body`'s, the normal :func:`calibration_normal`'s; the FEM runs
    only until the rebound is over (:func:`fem_first_rebound`). Knobs: MuJoCo's contact
    damping (stiffness fixed), PyBullet's restitution (:func:`calibrate_knob`).

    Returns a JSON-ready dict: ``target`` (the FEM measure: e_normal, tangential_ratio,
    normal, ...; ``body``, ``fem_wall_s``, ``source`` "fem_stiff", or "fem_reference" when the
    stiff run failed — its error is in ``errors``), per engine ``{knob, value, params, e_normal,
    tangential_ratio, status, reach, note, energy}`` (status and note as
    :class:`rbadv.rigid.restitution.Calibration`'s: "ok"; "out_of_reach" with the engine's
    ``reach`` [e_min, e_max], the closest setting that gains no energy used; "energy_limited";
    "energy_gain_everywhere"; ``energy`` the chosen setting's run's energy record), and
    ``cached``. Results are cached in ``cache_dir/<scene>_<size>.json`` (None: no cache)
    keyed by the scene file's bytes, the size, :data:`CALIBRATION_VERSION` and the text of
    the simulator, scene, rigid-engine and mesh sources (``cache.KEYED_SOURCES``).
    """
    from rbadv.rigid.from_scene import rigid_scene_from_stage
    from rbadv.scene.build import build_stage

    check_size(size)
    key = cache_key(scene, size)
    cache = cache_file(cache_dir, scene, size)
    if not refresh and (hit := read_cache(cache, key)) is not None:
        return hit
    stage = scene.calibration_stage
    body = calibration_body(scene, stage)
    cscene, kept = calibration_scene(scene, size, stage)
    normal = calibration_normal(cscene, stage)
    g = np.zeros(3) if scene.gravity is None else np.asarray(scene.gravity, float)
    sm = build_stage(cscene, stage, size=size)
    head = dict(key=key, version=CALIBRATION_VERSION, scene=scene.name, size=size, stage=stage, status="ok",
                obstacles=kept)
    if scene.calibration_restitution is not None:
        # the engines tuned to the scene's stated restitution (no FEM run)
        e = float(scene.calibration_restitution)
        rs = rigid_scene_from_stage(sm, "reference", duration=_rigid_duration(cscene, stage, None))
        out = dict(head, rigid_duration_s=float(rs.duration), errors={},
                   target=dict(source="scene", body=body, e_normal=e, reason=scene.calibration_reason,
                               normal_given=None if normal is None else normal.tolist()))
    else:
        traj, fem, source, fem_wall, errors = _fem_target(cscene, stage, size, sm, body, g, normal)
        if fem is None:
            # no target to calibrate on: the engines keep their defaults, and the report says why
            out = default_calibration(scene)
            out.update(status="fem_failed", error=f"FEM on the {stage} stage: {errors}", obstacles=kept,
                       key=key, version=CALIBRATION_VERSION, size=size)
            for engine in ENGINE_NAMES:
                out[engine]["status"] = "fem_failed"
            write_cache(cache, out)
            return out
        e = fem.e_normal
        rs = rigid_scene_from_stage(sm, "reference", duration=_rigid_duration(cscene, stage, fem.t_out))
        out = dict(head, rigid_duration_s=float(rs.duration), errors=errors,
                   target=dict(source=source, body=body, fem_steps=traj.num_samples - 1, stage_steps=sm.steps,
                               fem_wall_s=fem_wall,
                               normal_given=None if normal is None else normal.tolist(), **_impact_dict(fem)))
    _calibrate_engines(out, e, rs, body, normal)
    write_cache(cache, out)
    return out


def _calibrate_engines(out: dict, target_e: float, rs, body: str, normal) -> None:
    for name in ENGINE_NAMES:
        t1 = time.perf_counter()
        c = calibrate_knob(name, target_e, rs, body=body, normal=normal)
        knob = ENGINES[name].knob
        out[name] = dict(knob=knob, value=float(getattr(c.params, knob)), params=dataclasses.asdict(c.params),
                         e_normal=float(c.e_normal),
                         tangential_ratio=None if c.tangential_ratio is None else float(c.tangential_ratio),
                         status=c.status, reach=c.reach, evaluations=c.evaluations, note=c.note,
                         energy=c.energy, wall_s=time.perf_counter() - t1)
