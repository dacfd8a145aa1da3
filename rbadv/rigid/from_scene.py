"""A scene stage (``rbadv.scene.build.build_stage``) as an engine-neutral :class:`RigidScene`.

Everything comes from the same :class:`~rbadv.scene.build.StageModel` the FEM runs, so the
rigid engines and the FEM start from one state:

- **bodies**: each body's surface is its TetMesh's outward surface at the stage start (after
  any pre-roll), in a *mesh frame* whose origin is the mesh's volume centroid at the stage
  start and whose axes are the world's (so every trajectory's quaternion is the rotation
  since the stage start, as ``rbadv.scene.outcome.rigid_motion`` reads it off an FEM body).
  Mass, centre of mass and inertia come from the ten moments of the body's per-tet mass
  ``rho * alpha * V`` — the very material the FEM gets from ``StageModel.material(which,
  field)`` — by :func:`rbadv.moments.matrix.moments`; no engine recomputes them. Collision shape:
  the surface's convex hull (both engines need convex dynamic shapes; every contact in the
  paper's scenes is against a plane, a box, the rim or the bat's barrel, where a hull's
  support points are the surface's own).
- **initial velocity**: the centre-of-mass velocity and angular velocity of the StageBody's
  per-vertex velocities (a rigid field; the mass-weighted least-squares fit is exact, and a
  non-rigid field raises ValueError).
- **swung bodies** (the bat): a :class:`KinematicBody` turning at the swing's constant
  rate about its pivot and axis (:class:`ConstantSpin`); the FEM pins only its handle.
- **obstacles**: plane -> :class:`Plane`, box -> :class:`Box`, torus -> :class:`Torus`, bin ->
  five :class:`Box` es (floor and four walls, the boxes of ``rbadv.scene.geometry.bin_mesh``),
  mesh -> :class:`StaticMesh`.
- **stepping**: scene dt = the stage's h; the engines take ``substeps`` steps per h
  (default: the engine step closest to :data:`ENGINE_STEP`, 1e-4 s); samples every h from 0
  to the stage duration — the FEM trajectory's times. Gravity as the scene's (zero when
  off), friction = the stage's.
"""
from __future__ import annotations

import numpy as np

from rbadv.runtime.errors import check_finite
from rbadv.moments.matrix import moments as tet_moments
from rbadv.moments.matrix import second_moment_matrix
from rbadv.rigid.kinematics import quat_from_matrix, rigid_from_moments
from rbadv.rigid.spec import (
    Box,
    ConstantSpin,
    KinematicBody,
    Plane,
    RigidBody,
    RigidScene,
    StaticMesh,
    Torus,
)

ENGINE_STEP = 1.0e-4
"""target engine step [s]: substeps = round(h / ENGINE_STEP), at least 1"""

RIGID_TOL = 1e-9
"""largest non-rigid part of a body's initial vertex velocities, relative to its largest
speed, that :func:`rigid_velocity` accepts"""


def default_substeps(h: float) -> int:
    """Engine steps per scene step h [s] so that the engine step is about ENGINE_STEP."""
    return max(1, int(round(float(h) / ENGINE_STEP)))


def lumped_weights(tets: np.ndarray, w: np.ndarray, num_vertices: int) -> np.ndarray:
    """Per-vertex mass [kg], shape (N,): each tet's mass ``w`` (T,) split equally over its
    four vertices (the consistent mass matrix's row sums)."""
    m = np.zeros(int(num_vertices))
    np.add.at(m, np.asarray(tets).ravel(), np.repeat(np.asarray(w, np.float64) / 4.0, 4))
    return m


def rigid_velocity(vertices, velocities, weights) -> tuple[np.ndarray, np.ndarray, float]:
    """(com velocity (3,) [m/s], angular velocity (3,) world [rad/s], residual [m/s]) of a
    per-vertex velocity field ``velocities`` (N, 3) at ``vertices`` (N, 3) [m] with vertex
    masses ``weights`` (N,) [kg]: v_c = Σ m v / Σ m, ω = I⁻¹ Σ m r × (v − v_c). The residual
    is the largest |v − v_c − ω × r| (0 for a rigid field)."""
    x = np.asarray(vertices, np.float64)
    v = np.asarray(velocities, np.float64)
    m = np.asarray(weights, np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or v.shape != x.shape or m.shape != (x.shape[0],):
        raise ValueError(f"vertices, velocities: expected (N, 3) each and weights (N,), got "
                         f"{x.shape}, {v.shape}, {m.shape}")
    check_finite("velocities", v)
    if not (m >= 0).all() or not m.sum() > 0:
        raise ValueError("weights: vertex masses must be >= 0 kg with a positive sum")
    M = m.sum()
    c = m @ x / M
    vc = m @ v / M
    r = x - c
    L = np.einsum("n,nk->k", m, np.cross(r, v - vc))
    I = np.einsum("n,n->", m, (r * r).sum(1)) * np.eye(3) - np.einsum("n,ni,nj->ij", m, r, r)
    w = np.linalg.solve(I, L)
    res = float(np.abs(v - vc - np.cross(w, r)).max()) if len(v) else 0.0
    return vc, w, res


def _centroid(mesh) -> np.ndarray:
    vol = mesh.volumes
    return (vol[:, None] * mesh.vertices[mesh.tets].mean(1)).sum(0) / vol.sum()


def _surface(mesh, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Surface vertices relative to ``origin`` (n, 3) [m] and faces (m, 3) re-indexed."""
    faces = np.asarray(mesh.faces)
    ids = np.unique(faces)
    remap = np.full(mesh.vertices.shape[0], -1, dtype=np.int64)
    remap[ids] = np.arange(len(ids))
    return mesh.vertices[ids] - origin, remap[faces]


def body_masses(stage_model, which: str = "reference", field=None) -> list[np.ndarray]:
    """Per body of ``stage_model``, its per-tet mass rho * alpha * V [kg], shape (T_b,), from
    exactly the material the FEM gets (``StageModel.material(which, field)``)."""
    mat = stage_model.material(which, field)
    rho = mat.rho.detach().cpu().numpy().astype(np.float64)
    alpha = mat.alpha.detach().cpu().numpy().astype(np.float64)
    out, start = [], 0
    for b in stage_model.bodies:
        T = b.mesh.num_tets
        out.append(rho[start:start + T] * alpha[start:start + T] * b.mesh.volumes)
        start += T
    if start != rho.shape[0]:  # pragma: no cover - StageModel.material concatenates all bodies
        raise ValueError(f"material: {rho.shape[0]} tets for bodies holding {start}")
    return out


def _box_quat(rotation_deg) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return quat_from_matrix(Rotation.from_euler("xyz", np.asarray(rotation_deg, float), degrees=True).as_matrix())


def stage_rigid_obstacles(scene, stage) -> list:
    """The stage's static obstacles as rigid-scene obstacles (see the module docstring)."""
    from rbadv.scene.geometry import bin_mesh

    out = []
    for o in stage.obstacles:
        p = o.params
        if o.type == "plane":
            out.append(Plane(p["normal"], p["point"], name=o.name))
        elif o.type == "box":
            out.append(Box(p["center"], 0.5 * np.asarray(p["size"], float), _box_quat(p["rotation_deg"]), name=o.name))
        elif o.type == "torus":
            out.append(Torus(p["center"], p["axis"], p["major_radius"], p["minor_radius"], name=o.name))
        elif o.type == "bin":
            V, _ = bin_mesh(p["center"], p["inner_size"], p["wall"])
            for k, part in enumerate(("floor", "wall_x-", "wall_x+", "wall_y-", "wall_y+")):
                c = V[8 * k:8 * k + 8]
                out.append(Box(c.mean(0), 0.5 * np.ptp(c, axis=0), name=f"{o.name}_{part}"))
        elif o.type == "mesh":
            from pathlib import Path

            from rbadv.mesh.io import read_surface

            path = Path(p["path"])
            if not path.is_absolute():
                path = Path(scene.path).parent / path
            V, F = read_surface(path)
            out.append(StaticMesh(np.asarray(V, float) * p["scale"] + p["translation"], F, name=o.name))
        else:
            raise ValueError(f"obstacles.{o.name}.type: {o.type!r} is not one of plane, box, torus, bin, mesh")
    return out


INPUT_DIGITS = 12
"""significant digits of the inertial parameters and initial velocities given to the engines"""


def _round_to(x, scale: float, digits: int):
    """x rounded to multiples of 10**(floor(log10(scale)) - digits + 1) (scale > 0).

    The decade of ``scale`` is read with a 1e-6 margin so that a round user value (a speed
    of 10 m/s) and its round-off neighbour (9.999999999999991) fall in the same decade."""
    quantum = 10.0 ** (np.floor(np.log10(scale * (1 + 1e-6))) - digits + 1)
    return np.round(np.asarray(x, dtype=np.float64) / quantum) * quantum


def canonical_inputs(mass, com, inertia, lin_vel, ang_vel, size: float, digits: int = INPUT_DIGITS):
    """The rigid inputs rounded to ``digits`` significant digits of their own scale.

    Two material fields with the same ten moments give the same moments only up to
    floating-point round-off (~1e-15 relative); a chaotic multi-contact run in an engine
    amplifies a 1e-16 input difference into a visible one (docs/reliability.md §5), and
    PyBullet's principal axes of a body with two equal principal moments
    (the star) are any orthonormal pair of that plane, so round-off picks different ones.
    Rounding each quantity to a grid far finer than anything physical (1e-12 of mass, of the
    largest inertia entry, of the body size for the com, of the largest speed) makes equal
    moments give bit-identical engine inputs, while any real difference of the moments
    (≥ 1e-11 relative) still reaches the engines. ``size`` [m]: the body's extent (> 0).
    Returns (mass, com (3,), inertia (3, 3), lin_vel (3,), ang_vel (3,)).
    """
    if not isinstance(digits, (int, np.integer)) or not 6 <= digits <= 15:
        raise ValueError(f"input_digits: must be an integer in [6, 15], got {digits!r}")
    if not size > 0:
        raise ValueError(f"size: must be > 0 m, got {size}")
    mass = float(_round_to(mass, mass, digits))
    com = _round_to(com, size, digits)
    inertia = np.asarray(inertia, dtype=np.float64)
    inertia = _round_to(0.5 * (inertia + inertia.T), np.abs(inertia).max(), digits)
    speed = max(float(np.abs(lin_vel).max()), float(np.abs(ang_vel).max()) * size)
    if speed > 0:
        lin_vel = _round_to(lin_vel, speed, digits)
        ang_vel = _round_to(ang_vel, speed / size, digits)
    return mass, com, inertia, np.asarray(lin_vel, float), np.asarray(ang_vel, float)


def rigid_scene_from_stage(
    stage_model,
    which: str = "reference",
    field=None,
    *,
    substeps: int | None = None,
    duration: float | None = None,
    name: str | None = None,
    input_digits: int | None = INPUT_DIGITS,
) -> RigidScene:
    """The :class:`RigidScene` of ``stage_model`` (a ``StageModel``) with the bodies' material
    ``which`` ("reference", "stiff" or "adversarial" with ``field``, a MaterialField on the
    attacked template's mesh), as described in the module docstring.

    substeps: engine steps per stage step h (default :func:`default_substeps`); duration [s]:
    simulated time (default the stage's; longer is allowed: the obstacles are static and
    the swing keeps turning), rounded down to whole steps h; samples every h.
    input_digits: significant digits the engines are given of each body's mass, centre of
    mass, inertia and initial velocities (:func:`canonical_inputs`; None: every bit).
    """
    scene = stage_model.scene
    stage = scene.stage(stage_model.stage_name)
    h = float(stage.h)
    steps = stage_model.steps
    if duration is not None:
        d = float(duration)
        check_finite("duration", d)
        if not d > 0:
            raise ValueError(f"duration: must be > 0 s, got {d}")
        steps = int(np.floor(d / h + 1e-9))
        if steps < 1:
            raise ValueError(f"duration: {d} s is shorter than one step h = {h} s")
    sub = default_substeps(h) if substeps is None else int(substeps)
    masses = body_masses(stage_model, which, field)
    bodies, kinematic = [], []
    for b, w in zip(stage_model.bodies, masses):
        inst = b.instance
        origin = _centroid(b.mesh)
        verts, faces = _surface(b.mesh, origin)
        if inst.swing is not None:
            sw = inst.swing
            motion = ConstantSpin(sw.pivot, sw.axis, sw.omega, origin, np.array([1.0, 0.0, 0.0, 0.0]))
            kinematic.append(KinematicBody(inst.name, verts, faces, motion))
            continue
        local = b.mesh.vertices - origin
        m = tet_moments(local, b.mesh.tets, w)
        vc, om, res = rigid_velocity(local, b.velocity, lumped_weights(b.mesh.tets, w, len(local)))
        vmax = float(np.abs(b.velocity).max()) if b.velocity.size else 0.0
        if res > RIGID_TOL * max(vmax, 1e-12) and res > 1e-12:
            raise ValueError(f"bodies.{inst.name}.velocity: initial vertex velocities are not a rigid motion"
                             f" (residual {res:.3g} m/s of {vmax:.3g} m/s)")
        mass, com, inertia = rigid_from_moments(m[0], m[1:4], second_moment_matrix(m))
        if input_digits is not None:
            size = float(np.abs(verts).max())
            mass, com, inertia, vc, om = canonical_inputs(mass, com, inertia, vc, om, size, input_digits)
        bodies.append(RigidBody(inst.name, verts, faces, mass, com, inertia,
                                position=origin, lin_vel=vc, ang_vel=om))
    if not bodies:
        raise ValueError(f"{scene.path}: stage {stage_model.stage_name} has no free (unswung) body")
    g = np.zeros(3) if scene.gravity is None else np.asarray(scene.gravity, float)
    return RigidScene(
        bodies=bodies,
        obstacles=stage_rigid_obstacles(scene, stage) + kinematic,
        gravity=g,
        dt=h,
        substeps=sub,
        duration=steps * h,
        sample_times=h * np.arange(steps + 1),
        friction=float(stage.friction),
        name=name or f"{scene.name}/{stage_model.stage_name}",
    )
