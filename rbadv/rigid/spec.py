"""Engine-neutral description of a rigid-body scene for MuJoCo and PyBullet.

A :class:`RigidScene` holds dynamic :class:`RigidBody` objects (surface mesh + the mass,
centre of mass and inertia from the ten moments, given explicitly, never recomputed by an
engine), static obstacles (:class:`Plane`, :class:`Box`, :class:`Torus`, :class:`StaticMesh`)
and :class:`KinematicBody` objects that follow a prescribed motion (the bat's swing).
Every engine maps the same description; engine-specific contact modelling lives in
:class:`MujocoContactParams` and :class:`PybulletContactParams`.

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

from rbadv.errors import check_finite
from rbadv.rigid.kinematics import (
    quat_from_axis_angle,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    rigid_from_moments,
    validate_inertia,
)


# ----------------------------------------------------------------------------- helpers
def _vec(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.array(value, dtype=np.float64, copy=True)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    check_finite(name, arr)
    arr.setflags(write=False)
    return arr


def _unit(name: str, value) -> np.ndarray:
    arr = np.array(value, dtype=np.float64, copy=True)
    if arr.shape != (3,):
        raise ValueError(f"{name}: expected shape (3,), got {arr.shape}")
    check_finite(name, arr)
    n = np.linalg.norm(arr)
    if n < 1e-12:
        raise ValueError(f"{name}: must be a nonzero direction vector")
    arr = arr / n
    arr.setflags(write=False)
    return arr


def _quat(name: str, value) -> np.ndarray:
    arr = np.array(value, dtype=np.float64, copy=True)
    if arr.shape != (4,):
        raise ValueError(f"{name}: expected shape (4,) (w, x, y, z), got {arr.shape}")
    check_finite(name, arr)
    n = np.linalg.norm(arr)
    if abs(n - 1.0) > 1e-6:
        raise ValueError(f"{name}: quaternion must have unit norm (got norm {n})")
    arr = arr / n
    arr.setflags(write=False)
    return arr


def _positive(name: str, value) -> float:
    v = float(value)
    check_finite(name, v)
    if not v > 0:
        raise ValueError(f"{name}: must be > 0, got {v}")
    return v


def _mesh(name: str, vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.array(vertices, dtype=np.float64, copy=True)
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 4:
        raise ValueError(f"{name}.vertices: expected shape (n >= 4, 3), got {v.shape}")
    check_finite(f"{name}.vertices", v)
    f = np.array(faces, copy=True)
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 4:
        raise ValueError(f"{name}.faces: expected shape (m >= 4, 3), got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"{name}.faces: must be integers, got dtype {f.dtype}")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise ValueError(f"{name}.faces: indices must lie in [0, {v.shape[0] - 1}]")
    extent = np.ptp(v, axis=0)
    if np.sort(extent)[0] <= 0:
        raise ValueError(f"{name}.vertices: flat point set (extent {extent}); a solid is needed")
    v.setflags(write=False)
    f.setflags(write=False)
    return v, f


def _parts(name: str, parts) -> tuple[tuple[np.ndarray, np.ndarray], ...] | None:
    if parts is None:
        return None
    out = tuple(_mesh(f"{name}.convex_parts[{i}]", pv, pf) for i, (pv, pf) in enumerate(parts))
    if not out:
        raise ValueError(f"{name}.convex_parts: empty list (pass None to use the convex hull)")
    return out


# ----------------------------------------------------------------------------- bodies
@dataclass(frozen=True, eq=False)
class RigidBody:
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
        if not isinstance(self.name, str) or not self.name:
            raise ValueError("name: must be a non-empty string")
        v, f = _mesh(self.name, self.vertices, self.faces)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        object.__setattr__(self, "mass", _positive(f"{self.name}.mass", self.mass))
        object.__setattr__(self, "com", _vec(f"{self.name}.com", self.com, (3,)))
        inertia = validate_inertia(self.inertia, f"{self.name}.inertia").copy()
        inertia.setflags(write=False)
        object.__setattr__(self, "inertia", inertia)
        object.__setattr__(self, "position", _vec(f"{self.name}.position", self.position, (3,)))
        object.__setattr__(self, "quat", _quat(f"{self.name}.quat", self.quat))
        object.__setattr__(self, "lin_vel", _vec(f"{self.name}.lin_vel", self.lin_vel, (3,)))
        object.__setattr__(self, "ang_vel", _vec(f"{self.name}.ang_vel", self.ang_vel, (3,)))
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

    def collision_parts(self) -> tuple[np.ndarray, ...]:
        """Vertex sets (k, 3) in the mesh frame whose convex hulls form the collision shape."""
        if self.convex_parts is None:
            return (self.vertices,)
        return tuple(pv for pv, _ in self.convex_parts)


# ----------------------------------------------------------------------------- obstacles
@dataclass(frozen=True, eq=False)
class Plane:
    """A static infinite plane (half-space below it is solid)."""

    normal: np.ndarray
    """outward unit normal, shape (3,) (normalised here)"""
    point: np.ndarray
    """a point on the plane [m], shape (3,)"""
    name: str = "plane"

    def __post_init__(self):
        object.__setattr__(self, "normal", _unit(f"{self.name}.normal", self.normal))
        object.__setattr__(self, "point", _vec(f"{self.name}.point", self.point, (3,)))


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
        object.__setattr__(self, "center", _vec(f"{self.name}.center", self.center, (3,)))
        he = _vec(f"{self.name}.half_extents", self.half_extents, (3,))
        if np.any(he <= 0):
            raise ValueError(f"{self.name}.half_extents: each must be > 0 m, got {he}")
        object.__setattr__(self, "half_extents", he)
        object.__setattr__(self, "quat", _quat(f"{self.name}.quat", self.quat))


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
        object.__setattr__(self, "center", _vec(f"{self.name}.center", self.center, (3,)))
        object.__setattr__(self, "axis", _unit(f"{self.name}.axis", self.axis))
        r2 = _positive(f"{self.name}.minor_radius", self.minor_radius)
        r1 = _positive(f"{self.name}.major_radius", self.major_radius)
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
        v, f = _mesh(self.name, self.vertices, self.faces)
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
        object.__setattr__(self, "pivot", _vec("motion.pivot", self.pivot, (3,)))
        object.__setattr__(self, "axis", _unit("motion.axis", self.axis))
        om = float(self.omega)
        check_finite("motion.omega", om)
        object.__setattr__(self, "omega", om)
        object.__setattr__(self, "position", _vec("motion.position", self.position, (3,)))
        object.__setattr__(self, "quat", _quat("motion.quat", self.quat))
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
            _vec("motion.position", p, (3,)),
            quat_normalize(_vec("motion.quat", q, (4,))),
            _vec("motion.lin_vel", v, (3,)),
            _vec("motion.ang_vel", w, (3,)),
        )


@dataclass(frozen=True, eq=False)
class KinematicBody:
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
        if not isinstance(self.name, str) or not self.name:
            raise ValueError("name: must be a non-empty string")
        v, f = _mesh(self.name, self.vertices, self.faces)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)
        if not hasattr(self.motion, "frame_state") or not hasattr(self.motion, "mesh_offset"):
            raise ValueError(
                f"{self.name}.motion: needs frame_state(t) and mesh_offset "
                "(use ConstantSpin or PrescribedMotion)"
            )
        object.__setattr__(self, "convex_parts", _parts(self.name, self.convex_parts))

    def collision_parts(self) -> tuple[np.ndarray, ...]:
        if self.convex_parts is None:
            return (self.vertices,)
        return tuple(pv for pv, _ in self.convex_parts)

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
        object.__setattr__(self, "gravity", _vec("gravity", self.gravity, (3,)))
        dt = _positive("dt", self.dt)
        object.__setattr__(self, "dt", dt)
        if int(self.substeps) != self.substeps or int(self.substeps) < 1:
            raise ValueError(f"substeps: must be an integer >= 1, got {self.substeps}")
        object.__setattr__(self, "substeps", int(self.substeps))
        duration = _positive("duration", self.duration)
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


# ----------------------------------------------------------------------------- engine parameters
@dataclass(frozen=True)
class MujocoContactParams:
    """MuJoCo contact model and integrator settings (MuJoCo has no restitution coefficient).

    Defaults: a direct-format spring–damper contact, ``solref = (-stiffness, -damping)``
    with a constant impedance, so a contact behaves as r'' + damping r' + stiffness r = 0
    in constraint space and e ≈ exp(−ζπ/√(1−ζ²)), ζ = damping / (2√stiffness).
    """

    stiffness: float = 1.0e7
    """contact stiffness per unit effective mass [1/s²] (solref[0] = −stiffness)"""
    damping: float = 220.0
    """contact damping per unit effective mass [1/s] (solref[1] = −damping), >= 0; the
    restitution calibration varies this. 220 is ζ ≈ 0.035 at the default stiffness, a lightly
    damped contact (e ≈ 0.9; measurements in docs/reliability.md §5)."""
    friction_damping: float | None = None
    """damping of the friction rows [1/s] (pair ``solreffriction``): slip decays at about
    this rate while inside the cone. None: 1 / (engine step). MuJoCo would otherwise use
    ``damping`` for them, which makes a bouncy contact's friction far too weak."""
    impedance: float = 0.99
    """constant constraint impedance d in (0, 1) (solimp = (d, d, 0.001, 0.5, 2))"""
    integrator: str = "RK4"
    """"RK4", "implicitfast", "Euler" (MuJoCo's names)"""
    cone: str = "elliptic"
    """friction cone: "elliptic" or "pyramidal" """
    torus_mode: str = "capsules"
    """"capsules": the rim as a ring of capsules (same geometry in both engines);
    "sdf": MuJoCo's mujoco.sdf.torus plugin"""
    torus_segments: int = 128
    """number of capsules in the ring"""
    static_mesh_mode: str = "triangles"
    """"triangles": each triangle a thin convex prism (keeps concavity); "hull": one convex
    hull (what MuJoCo does to any mesh geom)"""
    prism_thickness: float = 0.002
    """inward thickness of each triangle prism [m]"""
    kinematic_mass: float = 1.0e8
    """mass [kg] (and inertia 1e8 kg m²) of the driven body standing in for a kinematic one"""
    solver_iterations: int = 200
    solver_tolerance: float = 1e-12

    def __post_init__(self):
        _positive("stiffness", self.stiffness)
        if not (np.isfinite(self.damping) and self.damping >= 0):
            raise ValueError(f"damping: must be >= 0 1/s, got {self.damping}")
        if self.friction_damping is not None:
            _positive("friction_damping", self.friction_damping)
        if not 0.0001 <= self.impedance <= 0.9999:
            raise ValueError(f"impedance: must lie in [0.0001, 0.9999], got {self.impedance}")
        if self.integrator not in ("RK4", "implicitfast", "implicit", "Euler"):
            raise ValueError(f"integrator: one of RK4, implicitfast, implicit, Euler; got {self.integrator!r}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise ValueError(f"cone: 'elliptic' or 'pyramidal', got {self.cone!r}")
        if self.torus_mode not in ("capsules", "sdf"):
            raise ValueError(f"torus_mode: 'capsules' or 'sdf', got {self.torus_mode!r}")
        if self.torus_segments < 8:
            raise ValueError(f"torus_segments: need >= 8, got {self.torus_segments}")
        if self.static_mesh_mode not in ("triangles", "hull"):
            raise ValueError(f"static_mesh_mode: 'triangles' or 'hull', got {self.static_mesh_mode!r}")
        _positive("prism_thickness", self.prism_thickness)
        _positive("kinematic_mass", self.kinematic_mass)


@dataclass(frozen=True)
class PybulletContactParams:
    """PyBullet contact settings. Restitution combines as the product of both objects'
    coefficients; every object gets √restitution so that every pair's product is
    ``restitution`` (likewise friction)."""

    restitution: float = 0.9
    """restitution coefficient of every contact pair, in [0, 1]; the calibration varies this"""
    contact_stiffness: float | None = None
    """optional contact stiffness [N/m] (with contact_damping; None: rigid LCP contact with ERP)"""
    contact_damping: float | None = None
    """optional contact damping [N s/m]"""
    erp: float = 0.0
    """contactERP: fraction of the penetration removed per step, in [0, 1]. Bullet's
    multibody solver turns that correction into velocity (its split impulse is disabled),
    which adds ≈ erp·depth/h to every rebound (+0.025 in e at 3.9 m/s for erp = 0.2). With
    0 a penetration (≈ v·h after an impact) stays as it is instead. (Maximal coordinates,
    whose split impulse works, mishandled the inertial frame: not offered.)"""
    restitution_velocity_threshold: float = 1e-3
    """normal speed [m/s] under which no restitution is applied"""
    contact_breaking_threshold: float = 1e-7
    """distance [m] under which Bullet keeps (speculative) contact points; it is a
    process-wide global in Bullet, so every call sets it. A speculative contact at distance
    d rebounds with e·v − d/h instead of e·v, so it must be small: Bullet's default 0.02 m
    stopped a falling body at the surface with no bounce at all. Exactly 0 lost contacts
    between a rotated convex hull and a plane (the body fell through)."""
    solver_iterations: int = 200
    torus_mode: str = "capsules"
    """"capsules": the rim as a ring of capsules; "mesh": a static concave triangle mesh"""
    torus_segments: int = 128
    torus_tube_segments: int = 24
    kinematic_mass: float = 1.0e8
    """mass [kg] of the driven body standing in for a kinematic one"""

    def __post_init__(self):
        if not (np.isfinite(self.restitution) and 0.0 <= self.restitution <= 1.0):
            raise ValueError(f"restitution: must lie in [0, 1], got {self.restitution}")
        if (self.contact_stiffness is None) != (self.contact_damping is None):
            raise ValueError("contact_stiffness, contact_damping: give both or neither")
        if self.contact_stiffness is not None:
            _positive("contact_stiffness", self.contact_stiffness)
            if not self.contact_damping >= 0:
                raise ValueError(f"contact_damping: must be >= 0, got {self.contact_damping}")
        if not 0.0 <= self.erp <= 1.0:
            raise ValueError(f"erp: must lie in [0, 1], got {self.erp}")
        if not self.contact_breaking_threshold >= 0:
            raise ValueError("contact_breaking_threshold: must be >= 0 m")
        if not self.restitution_velocity_threshold >= 0:
            raise ValueError("restitution_velocity_threshold: must be >= 0 m/s")
        if self.torus_mode not in ("capsules", "mesh"):
            raise ValueError(f"torus_mode: 'capsules' or 'mesh', got {self.torus_mode!r}")
        if self.torus_segments < 8 or self.torus_tube_segments < 6:
            raise ValueError("torus_segments >= 8 and torus_tube_segments >= 6 are needed")
        _positive("kinematic_mass", self.kinematic_mass)


RigidContactParams = Union[MujocoContactParams, PybulletContactParams]
