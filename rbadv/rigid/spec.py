"""Engine-neutral description of a rigid-body scene for MuJoCo and PyBullet.

A :class:`RigidScene` holds dynamic :class:`RigidBody` objects (surface mesh + the mass,
centre of mass and inertia from the ten moments, given explicitly, never recomputed by an
engine), static obstacles (:class:`Plane`, :class:`Box`, :class:`Torus`, :class:`StaticMesh`)
and :class:`KinematicBody` objects that follow a prescribed motion (the bat's swing).
Every engine maps the same description; engine-specific contact modelling lives in each
engine's parameters module (``rbadv.rigid.mujoco_params``, ``rbadv.rigid.pybullet_params``,
both named in the registry ``rbadv.rigid.engines``; re-exported here). The :class:`Plane`
is the one of ``rbadv.sim.plane``, which the simulator's model uses too.

Frames: each body's surface is given in its *mesh frame* (its rest frame). The body's
pose is that frame's world position and orientation (w, x, y, z); trajectories report the
centre of mass and that orientation. SI units throughout. All arrays are float64 (faces
int64) and are copied and validated on construction: bad input raises ValueError naming
the field.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence, Union

import numpy as np

from rbadv.runtime.checks import direction, positive, quaternion, surface_mesh, vector
from rbadv.runtime.errors import check_finite
from rbadv.sim.plane import Plane
from rbadv.rigid.kinematics import (
    quat_from_axis_angle,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    rigid_from_moments,
    validate_inertia,
)
from rbadv.rigid.mujoco_params import MujocoContactParams  # noqa: F401  (re-exported)
from rbadv.rigid.pybullet_params import PybulletContactParams  # noqa: F401  (re-exported)


def _parts(name: str, parts) -> tuple[tuple[np.ndarray, np.ndarray], ...] | None:
    if parts is None:
        return None
    out = tuple(surface_mesh(f"{name}.convex_parts[{i}]", pv, pf) for i, (pv, pf) in enumerate(parts))
    if not out:
        raise ValueError(f"{name}.convex_parts: empty list (pass None to use the convex hull)")
    return out


class _Surface:
    """What a named body with a surface mesh shares (RigidBody, KinematicBody)."""

    def _check_surface(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError("name: must be a non-empty string")
        v, f = surface_mesh(self.name, self.vertices, self.faces)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    def collision_parts(self) -> tuple[np.ndarray, ...]:
        """Vertex sets (k, 3) in the mesh frame whose convex hulls form the collision shape."""
        if self.convex_parts is None:
            return (self.vertices,)
        return tuple(pv for pv, _ in self.convex_parts)


# ----------------------------------------------------------------------------- bodies
@dataclass(frozen=True, eq=False)
class RigidBody(_Surface):
    """A dynamic rigid body: its surface and its ten moments, with an initial state."""

    name: str
    """unique name in the scene (trajectories are keyed by it)"""
    vertices: np.ndarray
    """surface vertices in the mesh (rest) frame [m], shape (n, 3)"""
    faces: np.ndarray
    """surface triangles, shape (m, 3), int64 indices into ``vertices``"""
    mass: float
    """mass m0 [kg], > 0"""
    com: np.ndarray
    """centre of mass in the mesh frame [m], shape (3,)"""
    inertia: np.ndarray
    """inertia tensor about the com, mesh-frame axes [kg m²], shape (3, 3), SPD"""
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """initial world position of the mesh-frame origin [m], shape (3,)"""
    quat: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    """initial orientation of the mesh frame, (w, x, y, z), unit, shape (4,)"""
    lin_vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """initial velocity of the centre of mass, world frame [m/s], shape (3,)"""
    ang_vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """initial angular velocity, world frame [rad/s], shape (3,)"""
    convex_parts: tuple | None = None
    """optional convex decomposition: sequence of (vertices (k, 3), faces (l, 3)) in the mesh
    frame; each part collides as its convex hull. None: the whole surface's convex hull."""

    def __post_init__(self):
        self._check_surface()
        object.__setattr__(self, "mass", positive(f"{self.name}.mass", self.mass))
        object.__setattr__(self, "com", vector(f"{self.name}.com", self.com, (3,)))
        inertia = validate_inertia(self.inertia, f"{self.name}.inertia").copy()
        inertia.setflags(write=False)
        object.__setattr__(self, "inertia", inertia)
        object.__setattr__(self, "position", vector(f"{self.name}.position", self.position, (3,)))
        object.__setattr__(self, "quat", quaternion(f"{self.name}.quat", self.quat))
        object.__setattr__(self, "lin_vel", vector(f"{self.name}.lin_vel", self.lin_vel, (3,)))
        object.__setattr__(self, "ang_vel", vector(f"{self.name}.ang_vel", self.ang_vel, (3,)))
        object.__setattr__(self, "convex_parts", _parts(self.name, self.convex_parts))

    @classmethod
    def from_moments(cls, name: str, vertices, faces, m0: float, m1, m2, **kwargs) -> "RigidBody":
        """Body from the ten moments about the mesh-frame origin (DESIGN §6 convention).

        m0 [kg], m1 (3,) [kg m], m2 (3, 3) = ∫ρ x xᵀ dV [kg m²]; other fields by keyword.
        """
        mass, com, inertia = rigid_from_moments(m0, m1, m2)
        return cls(name, vertices, faces, mass, com, inertia, **kwargs)

    def initial_com(self) -> np.ndarray:
        """World position of the centre of mass at t = 0 [m], shape (3,)."""
        return self.position + quat_to_matrix(self.quat) @ self.com


# ----------------------------------------------------------------------------- obstacles
@dataclass(frozen=True, eq=False)
class Box:
    """A static box."""

    center: np.ndarray
    """centre [m], shape (3,)"""
    half_extents: np.ndarray
    """half sizes along the box's own axes [m], shape (3,), each > 0"""
    quat: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    """orientation of the box axes, (w, x, y, z), shape (4,)"""
    name: str = "box"

    def __post_init__(self):
        object.__setattr__(self, "center", vector(f"{self.name}.center", self.center, (3,)))
        he = vector(f"{self.name}.half_extents", self.half_extents, (3,))
        if np.any(he <= 0):
            raise ValueError(f"{self.name}.half_extents: each must be > 0 m, got {he}")
        object.__setattr__(self, "half_extents", he)
        object.__setattr__(self, "quat", quaternion(f"{self.name}.quat", self.quat))


@dataclass(frozen=True, eq=False)
class Torus:
    """A static torus (the basketball rim): the set of points at ``minor_radius`` from the
    circle of ``major_radius`` about ``center`` in the plane normal to ``axis``."""

    center: np.ndarray
    """centre of the ring [m], shape (3,)"""
    axis: np.ndarray
    """unit normal of the ring's plane, shape (3,) (normalised here)"""
    major_radius: float
    """ring radius to the tube's centre line [m], > minor_radius"""
    minor_radius: float
    """tube radius [m], > 0"""
    name: str = "torus"

    def __post_init__(self):
        object.__setattr__(self, "center", vector(f"{self.name}.center", self.center, (3,)))
        object.__setattr__(self, "axis", direction(f"{self.name}.axis", self.axis))
        r2 = positive(f"{self.name}.minor_radius", self.minor_radius)
        r1 = positive(f"{self.name}.major_radius", self.major_radius)
        if r1 <= r2:
            raise ValueError(
                f"{self.name}.major_radius: must exceed minor_radius {r2} m, got {r1} m"
            )
        object.__setattr__(self, "major_radius", r1)
        object.__setattr__(self, "minor_radius", r2)

    def frame(self) -> np.ndarray:
        """Rotation (3, 3) whose third column is ``axis`` (the ring lies in the first two)."""
        a = self.axis
        t = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = np.cross(a, t)
        e1 /= np.linalg.norm(e1)
        return np.column_stack([e1, np.cross(a, e1), a])

    def centerline(self, segments: int) -> np.ndarray:
        """Ring of ``segments`` points [m], shape (segments, 3), for a polygonal centre line
        whose chords' mid-points and vertices straddle the true circle (the vertex radius is
        ``R / cos²(π/2n)``-corrected so the mean radial error is ~0)."""
        if segments < 8:
            raise ValueError(f"segments: need >= 8, got {segments}")
        half = np.pi / segments
        # vertices at R_v, chord mid-points at R_v cos(half): choose R_v so that the two
        # radii straddle R symmetrically, (R_v + R_v cos(half)) / 2 = R.
        rv = 2.0 * self.major_radius / (1.0 + np.cos(half))
        ang = 2.0 * np.pi * np.arange(segments) / segments
        frame = self.frame()
        return self.center + rv * (np.cos(ang)[:, None] * frame[:, 0] + np.sin(ang)[:, None] * frame[:, 1])

    def triangle_mesh(self, segments: int = 96, tube_segments: int = 24) -> tuple[np.ndarray, np.ndarray]:
        """Closed outward triangle mesh of the torus: vertices (n, 3) [m], faces (m, 3).

        Vertices sit on the exact surface; the tube polygon's radius is corrected like
        :meth:`centerline` so facets straddle the true surface."""
        if segments < 8 or tube_segments < 6:
            raise ValueError("segments >= 8 and tube_segments >= 6 are needed")
        frame = self.frame()
        rv = 2.0 * self.minor_radius / (1.0 + np.cos(np.pi / tube_segments))
        u = 2.0 * np.pi * np.arange(segments) / segments
        w = 2.0 * np.pi * np.arange(tube_segments) / tube_segments
        uu, ww = np.meshgrid(u, w, indexing="ij")
        radial = np.cos(uu)[..., None] * frame[:, 0] + np.sin(uu)[..., None] * frame[:, 1]
        pts = (
            self.center
            + (self.major_radius + rv * np.cos(ww))[..., None] * radial
            + (rv * np.sin(ww))[..., None] * frame[:, 2]
        )
        verts = pts.reshape(-1, 3)
        idx = np.arange(segments * tube_segments).reshape(segments, tube_segments)
        a = idx
        b = np.roll(idx, -1, axis=0)
        c = np.roll(np.roll(idx, -1, axis=0), -1, axis=1)
        d = np.roll(idx, -1, axis=1)
        faces = np.concatenate(
            [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
        )
        return verts, faces.astype(np.int64)


@dataclass(frozen=True, eq=False)
class StaticMesh:
    """A static, possibly concave, closed triangle mesh (world coordinates)."""

    vertices: np.ndarray
    """vertices [m], shape (n, 3)"""
    faces: np.ndarray
    """outward triangles, shape (m, 3), int64"""
    name: str = "mesh"

    def __post_init__(self):
        v, f = surface_mesh(self.name, self.vertices, self.faces)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)


# ----------------------------------------------------------------------------- kinematic bodies
class KinematicMotion(Protocol):
    """A prescribed rigid motion of a *motion frame* that carries a kinematic body's mesh.

    The motion frame's orientation is the mesh frame's; its origin may differ (a pivot):
    mesh vertex X is at ``origin(t) + R(t) (X + mesh_offset)`` in the world.
    """

    mesh_offset: np.ndarray
    """the mesh-frame origin in motion-frame coordinates [m], shape (3,)"""

    def frame_state(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(origin (3,) [m], quat (4,) (w,x,y,z), origin velocity (3,) [m/s],
        angular velocity (3,) world [rad/s]) of the motion frame at time t [s]."""
        ...


@dataclass(frozen=True, eq=False)
class ConstantSpin:
    """Rotation at constant angular speed about a fixed world axis through a pivot."""

    pivot: np.ndarray
    """a point on the rotation axis [m], shape (3,)"""
    axis: np.ndarray
    """unit rotation axis, shape (3,) (normalised here)"""
    omega: float
    """angular speed about ``axis`` [rad/s] (sign by the right-hand rule)"""
    position: np.ndarray
    """world position of the mesh-frame origin at t = 0 [m], shape (3,)"""
    quat: np.ndarray
    """orientation of the mesh frame at t = 0, (w, x, y, z), shape (4,)"""

    def __post_init__(self):
        object.__setattr__(self, "pivot", vector("motion.pivot", self.pivot, (3,)))
        object.__setattr__(self, "axis", direction("motion.axis", self.axis))
        om = float(self.omega)
        check_finite("motion.omega", om)
        object.__setattr__(self, "omega", om)
        object.__setattr__(self, "position", vector("motion.position", self.position, (3,)))
        object.__setattr__(self, "quat", quaternion("motion.quat", self.quat))
        offset = quat_to_matrix(self.quat).T @ (self.position - self.pivot)
        offset.setflags(write=False)
        object.__setattr__(self, "mesh_offset", offset)

    def frame_state(self, t: float):
        """Motion frame at the pivot: (pivot, q(t), 0, ω axis)."""
        q = quat_multiply(quat_from_axis_angle(self.axis, self.omega * t), self.quat)
        return self.pivot.copy(), q, np.zeros(3), self.omega * self.axis


@dataclass(frozen=True, eq=False)
class PrescribedMotion:
    """A motion given by a callable ``fn(t) -> (position (3,), quat (4,), lin_vel (3,),
    ang_vel (3,))`` of the mesh frame itself (velocity of the mesh-frame origin, world ω)."""

    fn: Callable[[float], tuple]
    mesh_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def frame_state(self, t: float):
        p, q, v, w = self.fn(t)
        return (
            vector("motion.position", p, (3,)),
            quat_normalize(vector("motion.quat", q, (4,))),
            vector("motion.lin_vel", v, (3,)),
            vector("motion.ang_vel", w, (3,)),
        )


@dataclass(frozen=True, eq=False)
class KinematicBody(_Surface):
    """A body following a prescribed motion, unaffected by contact (infinite mass).

    Collides with dynamic bodies only (not with static obstacles or other kinematic ones).
    """

    name: str
    vertices: np.ndarray
    """surface vertices in the mesh frame [m], shape (n, 3)"""
    faces: np.ndarray
    """surface triangles, shape (m, 3), int64"""
    motion: object
    """a :class:`KinematicMotion` (e.g. :class:`ConstantSpin`, :class:`PrescribedMotion`)"""
    convex_parts: tuple | None = None
    """optional convex decomposition, as for :class:`RigidBody`"""

    def __post_init__(self):
        self._check_surface()
        if not hasattr(self.motion, "frame_state") or not hasattr(self.motion, "mesh_offset"):
            raise ValueError(
                f"{self.name}.motion: needs frame_state(t) and mesh_offset "
                "(use ConstantSpin or PrescribedMotion)"
            )
        object.__setattr__(self, "convex_parts", _parts(self.name, self.convex_parts))

    def mesh_pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) of the mesh-frame origin and its orientation (4,) at t [s]."""
        o, q, _, _ = self.motion.frame_state(t)
        return o + quat_to_matrix(q) @ self.motion.mesh_offset, q


Obstacle = Union[Plane, Box, Torus, StaticMesh, KinematicBody]


# ----------------------------------------------------------------------------- scene
@dataclass(frozen=True, eq=False)
class RigidScene:
    """Bodies, obstacles, gravity, time stepping and the times at which to sample."""

    bodies: Sequence[RigidBody]
    """dynamic bodies (at least one)"""
    obstacles: Sequence[Obstacle] = ()
    """static obstacles and kinematic bodies"""
    gravity: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, -9.8]))
    """gravitational acceleration [m/s²], shape (3,)"""
    dt: float = 0.01
    """scene time step [s]; the engines integrate with dt / substeps"""
    substeps: int = 100
    """engine steps per scene step (>= 1)"""
    duration: float = 1.0
    """simulated time [s]"""
    sample_times: np.ndarray | None = None
    """times [s] at which states are recorded, shape (S,), strictly increasing, in
    [0, duration], each on the engine step grid k·dt/substeps. None: every dt from 0."""
    friction: float = 0.0
    """Coulomb friction coefficient of every contact pair (>= 0). One value per scene
    because the engines combine per-object coefficients differently (MuJoCo: max,
    PyBullet: product), so per-object values would not mean the same thing in both."""
    name: str = ""

    def __post_init__(self):
        bodies = tuple(self.bodies)
        obstacles = tuple(self.obstacles)
        if not bodies:
            raise ValueError("bodies: need at least one dynamic body")
        for b in bodies:
            if not isinstance(b, RigidBody):
                raise ValueError(f"bodies: expected RigidBody, got {type(b).__name__}")
        for o in obstacles:
            if not isinstance(o, (Plane, Box, Torus, StaticMesh, KinematicBody)):
                raise ValueError(f"obstacles: unsupported type {type(o).__name__}")
        names = [b.name for b in bodies] + [o.name for o in obstacles if isinstance(o, KinematicBody)]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"names: bodies and kinematic bodies need unique names, repeated: {sorted(dup)}")
        object.__setattr__(self, "bodies", bodies)
        object.__setattr__(self, "obstacles", obstacles)
        object.__setattr__(self, "gravity", vector("gravity", self.gravity, (3,)))
        dt = positive("dt", self.dt)
        object.__setattr__(self, "dt", dt)
        if int(self.substeps) != self.substeps or int(self.substeps) < 1:
            raise ValueError(f"substeps: must be an integer >= 1, got {self.substeps}")
        object.__setattr__(self, "substeps", int(self.substeps))
        duration = positive("duration", self.duration)
        object.__setattr__(self, "duration", duration)
        mu = float(self.friction)
        check_finite("friction", mu)
        if mu < 0:
            raise ValueError(f"friction: must be >= 0, got {mu}")
        object.__setattr__(self, "friction", mu)
        if self.sample_times is None:
            n = int(np.floor(duration / dt + 1e-9))
            times = dt * np.arange(n + 1)
        else:
            times = np.array(self.sample_times, dtype=np.float64, copy=True)
            if times.ndim != 1 or times.size < 1:
                raise ValueError(f"sample_times: expected shape (S >= 1,), got {times.shape}")
            check_finite("sample_times", times)
        if np.any(np.diff(times) <= 0):
            raise ValueError("sample_times: must be strictly increasing")
        if times[0] < 0 or times[-1] > duration * (1 + 1e-12):
            raise ValueError(f"sample_times: must lie in [0, duration={duration}] s")
        h = self.step
        k = np.rint(times / h)
        if np.any(np.abs(k * h - times) > 1e-6 * h):
            raise ValueError(
                f"sample_times: every time must be a multiple of the engine step dt/substeps = {h} s"
            )
        times.setflags(write=False)
        object.__setattr__(self, "sample_times", times)

    @property
    def step(self) -> float:
        """Engine step dt / substeps [s]."""
        return self.dt / self.substeps

    def sample_steps(self) -> np.ndarray:
        """Engine-step index of every sample time, shape (S,), int64."""
        return np.rint(self.sample_times / self.step).astype(np.int64)

    def kinematic_bodies(self) -> tuple[KinematicBody, ...]:
        return tuple(o for o in self.obstacles if isinstance(o, KinematicBody))


RigidContactParams = Union[MujocoContactParams, PybulletContactParams]
"""either engine's contact parameters (``rbadv.rigid.engines``)"""
