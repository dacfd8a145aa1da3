"""Trajectory logs: rerun recordings (``.rrd``) and MCAP files (``.mcap``), and reading them back.

One call each writes finished trajectories::

    from rbadv.recording.rrd import write_rrd
    from rbadv.recording.mcap_log import write_mcap
    write_rrd("logs/run/run.rrd", {"fem": traj}, {"mujoco/ball": rt, "pybullet/ball": rt2})
    write_mcap("logs/run/run.mcap", {"fem": traj}, {"mujoco/ball": rt}, metadata=run_metadata(scene="ball"))

and ``RrdWriter`` / ``McapWriter`` stream long runs (``add_fem`` / ``add_step`` /
``add_rigid`` / ``add_rigid_step`` / ``close``). ``rbadv.recording.replay.read_log`` reads
either format back into the in-memory containers of ``rbadv.recording.trajectory``.

Both writers write to ``NAME.partial.EXT`` and rename to ``NAME.EXT`` only when the file is
complete (``rbadv.recording.atomic``). This module holds what both formats share: input
normalisation and validation, the split of an FEM vertex array into bodies, material
colours and run metadata. It imports numpy only; rerun and mcap load in their own modules.
"""
from __future__ import annotations

import hashlib
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rbadv.recording.trajectory import RigidTrajectory, Trajectory

_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$")
_PART_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")
DEFAULT_FEM_KEY = "fem"


def check_name(field: str, name: str, *, single: bool = False) -> str:
    """A log key: letters, digits, ``_ . -``, parts separated by ``/``; ``single``: one part
    (body, obstacle and diagnostic names)."""
    if not isinstance(name, str) or not (_PART_RE if single else _NAME_RE).match(name):
        raise ValueError(
            f"{field}: {name!r} is not a valid name (allowed: letters, digits, '_', '.', '-'"
            + ("" if single else ", with '/' between parts") + ")"
        )
    return name


def normalise_fem(fem: Trajectory | Mapping[str, Trajectory] | None) -> dict[str, Trajectory]:
    """``Trajectory`` -> ``{"fem": traj}``; a mapping is kept (keys checked); None -> {}."""
    if fem is None:
        return {}
    if isinstance(fem, Trajectory):
        return {DEFAULT_FEM_KEY: fem}
    if not isinstance(fem, Mapping):
        raise ValueError(f"fem: expected a Trajectory or a dict of them, got {type(fem).__name__}")
    out = {}
    for k, t in fem.items():
        check_name("fem key", k)
        if not isinstance(t, Trajectory):
            raise ValueError(f"fem[{k!r}]: expected a Trajectory, got {type(t).__name__}")
        out[k] = t
    return out


def rigid_key(traj: RigidTrajectory) -> str:
    """Default key of a rigid trajectory: ``"<source>/<name>"`` (``"rigid/<name>"`` without source)."""
    return f"{traj.source or 'rigid'}/{traj.name}"


def normalise_rigid(
    rigid: RigidTrajectory | Mapping[str, RigidTrajectory] | Sequence[RigidTrajectory] | None,
) -> dict[str, RigidTrajectory]:
    """A single trajectory or a list -> keyed ``"<source>/<name>"``; a mapping keeps its keys."""
    if rigid is None:
        return {}
    if isinstance(rigid, RigidTrajectory):
        rigid = [rigid]
    if isinstance(rigid, Mapping):
        items = list(rigid.items())
    elif isinstance(rigid, Sequence):
        items = [(rigid_key(r) if isinstance(r, RigidTrajectory) else "?", r) for r in rigid]
    else:
        raise ValueError(f"rigid: expected RigidTrajectory, a list or a dict of them, got {type(rigid).__name__}")
    out: dict[str, RigidTrajectory] = {}
    for k, r in items:
        check_name("rigid key", k)
        if not isinstance(r, RigidTrajectory):
            raise ValueError(f"rigid[{k!r}]: expected a RigidTrajectory, got {type(r).__name__}")
        if k in out:
            raise ValueError(f"rigid: two trajectories share the key {k!r} (allowed: unique keys)")
        out[k] = r
    return out


def _array(field: str, value, shape: tuple, dtype=np.float64) -> np.ndarray:
    """Convert and check a shape; ``None`` entries in ``shape`` match any length."""
    a = np.asarray(value)
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{field}: shape {a.shape}, expected {want}")
    if np.issubdtype(dtype, np.floating):
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
            raise ValueError(f"{field}: dtype {a.dtype}, expected real numbers")
        a = a.astype(dtype, copy=False)
        if not np.isfinite(a).all():
            raise ValueError(f"{field}: contains NaN or Inf (allowed: finite values)")
    else:
        if not np.issubdtype(a.dtype, np.integer):
            raise ValueError(f"{field}: dtype {a.dtype}, expected integers")
        a = a.astype(dtype, copy=False)
    return a


def check_times(field: str, times) -> np.ndarray:
    """Sample times [s], (S,), finite and strictly increasing, S >= 1."""
    t = _array(field, times, (None,))
    if t.shape[0] < 1:
        raise ValueError(f"{field}: no samples (allowed: at least one)")
    if t.shape[0] > 1 and not (np.diff(t) > 0).all():
        raise ValueError(f"{field}: not strictly increasing (allowed: increasing sample times)")
    return t


def check_diagnostics(field: str, diagnostics: Mapping, length: int | None) -> dict[str, np.ndarray]:
    """Per-step diagnostics as float64 arrays of ``length``; NaN refused, +-Inf kept."""
    out = {}
    for name, v in diagnostics.items():
        check_name(f"{field} name", name, single=True)
        a = np.asarray(v)
        if a.ndim != 1 or (length is not None and a.shape[0] != length):
            raise ValueError(f"{field}[{name!r}]: shape {a.shape}, expected ({length},) (one value per step)")
        if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)
                or a.dtype == bool):
            raise ValueError(f"{field}[{name!r}]: dtype {a.dtype}, expected real numbers")
        a = a.astype(np.float64)
        if np.isnan(a).any():
            raise ValueError(f"{field}[{name!r}]: contains NaN (allowed: real values or +-Inf)")
        out[name] = a
    return out


@dataclass
class FemBody:
    """One body of an FEM vertex array, as the loggers show it."""

    name: str
    start: int
    """first vertex id in the global array"""
    stop: int
    """one past the last vertex id"""
    faces: np.ndarray
    """surface triangles in body-local vertex ids (global id - start), (F_b, 3) int64"""
    surface_vertices: np.ndarray
    """body-local ids of the vertices the surface uses, sorted, (n_s,) int64"""
    surface_faces: np.ndarray
    """faces re-indexed into ``surface_vertices``, (F_b, 3) int64"""


def fem_bodies(traj: Trajectory, field: str = "fem") -> list[FemBody]:
    """Split a trajectory's surface into its bodies (checks ranges and faces)."""
    n = traj.positions.shape[1]
    names = list(traj.body_names)
    ranges = [tuple(int(x) for x in r) for r in traj.body_vertex_ranges]
    if len(names) != len(ranges) or not names:
        raise ValueError(f"{field}.body_names: {len(names)} names for {len(ranges)} ranges (allowed: one name per range, at least one)")
    if len(set(names)) != len(names):
        raise ValueError(f"{field}.body_names: duplicate names {names}")
    for nm in names:
        check_name(f"{field}.body_names", nm, single=True)
    order = sorted(range(len(ranges)), key=lambda i: ranges[i][0])
    pos = 0
    for i in order:
        s, e = ranges[i]
        if s != pos or e <= s:
            raise ValueError(
                f"{field}.body_vertex_ranges: {ranges} do not split the {n} vertices into "
                "contiguous non-empty ranges (allowed: ranges that tile [0, N))")
        pos = e
    if pos != n:
        raise ValueError(f"{field}.body_vertex_ranges: {ranges} cover {pos} of {n} vertices (allowed: ranges that tile [0, N))")
    faces = _array(f"{field}.surface_faces", traj.surface_faces, (None, 3), np.int64)
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise ValueError(f"{field}.surface_faces: vertex ids outside [0, {n})")
    owner = np.empty(n, np.int64)
    for b, (s, e) in enumerate(ranges):
        owner[s:e] = b
    fo = owner[faces] if faces.size else np.zeros((0, 3), np.int64)
    if faces.size and not (fo == fo[:, :1]).all():
        raise ValueError(f"{field}.surface_faces: a triangle joins vertices of two bodies")
    out = []
    for b, (s, e) in enumerate(ranges):
        fb = faces[fo[:, 0] == b] - s if faces.size else np.zeros((0, 3), np.int64)
        used, inv = np.unique(fb.ravel(), return_inverse=True)
        out.append(FemBody(names[b], s, e, fb, used, inv.reshape(-1, 3).astype(np.int64)))
    return out


def validate_fem(traj: Trajectory, field: str = "fem") -> dict:
    """Check a Trajectory for logging; returns the float64 arrays and checked diagnostics."""
    times = check_times(f"{field}.times", traj.times)
    s = times.shape[0]
    pos = _array(f"{field}.positions", traj.positions, (s, None, 3))
    n = pos.shape[1]
    vel = _array(f"{field}.velocities", traj.velocities, (s, n, 3))
    tets = _array(f"{field}.tets", traj.tets, (None, 4), np.int64)
    if tets.size and (tets.min() < 0 or tets.max() >= n):
        raise ValueError(f"{field}.tets: vertex ids outside [0, {n})")
    masses = _array(f"{field}.vertex_masses", traj.vertex_masses, (n,))
    if (masses <= 0).any():
        raise ValueError(f"{field}.vertex_masses: non-positive masses (allowed: > 0 kg)")
    diag = check_diagnostics(f"{field}.diagnostics", traj.diagnostics, s - 1)
    return dict(times=times, positions=pos, velocities=vel, tets=tets, vertex_masses=masses, diagnostics=diag)


def check_quat(field: str, quat) -> np.ndarray:
    """Unit quaternions (w, x, y, z), (S, 4): |q| within 1e-6 of 1."""
    q = _array(field, quat, (None, 4))
    norm = np.linalg.norm(q, axis=1)
    if (np.abs(norm - 1.0) > 1e-6).any():
        raise ValueError(f"{field}: quaternion norms in [{norm.min():.3g}, {norm.max():.3g}] (allowed: 1 +- 1e-6)")
    return q


def validate_rigid(traj: RigidTrajectory, field: str = "rigid") -> dict:
    """Check a RigidTrajectory for logging; returns its float64 arrays."""
    times = check_times(f"{field}.times", traj.times)
    s = times.shape[0]
    check_name(f"{field}.name", traj.name, single=True)
    q = check_quat(f"{field}.quat", traj.quat)
    if q.shape[0] != s:
        raise ValueError(f"{field}.quat: shape {q.shape}, expected ({s}, 4)")
    return dict(
        times=times,
        com=_array(f"{field}.com", traj.com, (s, 3)),
        quat=q,
        lin_vel=_array(f"{field}.lin_vel", traj.lin_vel, (s, 3)),
        ang_vel=_array(f"{field}.ang_vel", traj.ang_vel, (s, 3)),
    )


def prevalidate(fem: Mapping[str, Trajectory], rigid: Mapping[str, RigidTrajectory], *,
                nonnegative_times: bool = False) -> None:
    """Check every input of a one-shot write before a file is opened (bad input leaves no file).

    ``nonnegative_times``: also refuse times < 0 (MCAP log times are unsigned nanoseconds).
    """
    for field, t0 in [(f"fem[{k!r}]", validate_fem(t, f"fem[{k!r}]")["times"][0]) for k, t in fem.items()] + \
            [(f"rigid[{k!r}]", validate_rigid(r, f"rigid[{k!r}]")["times"][0]) for k, r in rigid.items()]:
        if nonnegative_times and t0 < 0:
            raise ValueError(f"{field}.times: starts at {t0} (allowed: >= 0 s in MCAP)")
    for k, t in fem.items():
        fem_bodies(t, f"fem[{k!r}]")
        check_obstacles(f"fem[{k!r}].obstacles", t.obstacles)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z), (3, 3)."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rigid_body_mesh(fem: Mapping[str, Trajectory], rigid: RigidTrajectory):
    """The surface of the FEM body named like ``rigid.name``, in the rigid body frame.

    Body frame: origin at the FEM body's centre of mass at sample 0, axes such that the
    rigid pose (com, quat) at sample 0 maps it onto the FEM body's sample-0 surface:
    ``local = R(quat[0])^T (x_0 - com_fem_0)``. Returns (vertices (n, 3), faces (m, 3)) or
    None when no FEM body has that name.
    """
    for traj in fem.values():
        if rigid.name in traj.body_names:
            b = list(traj.body_names).index(rigid.name)
            body = fem_bodies(traj)[b]
            x0 = np.asarray(traj.positions[0, body.start:body.stop], np.float64)[body.surface_vertices]
            com0 = traj.centre_of_mass(b)[0]
            r0 = quat_to_matrix(np.asarray(rigid.quat[0], np.float64))
            return (x0 - com0) @ r0, body.surface_faces
    return None


def vertex_colors_from_tet_field(
    values: np.ndarray,
    tets: np.ndarray,
    num_vertices: int,
    *,
    cmap: str = "viridis",
    vmin: float | None = None,
    vmax: float | None = None,
) -> np.ndarray:
    """Per-vertex RGBA colours (N, 4) uint8 of a per-tet scalar field (T,), e.g. log10 E.

    Each vertex takes the mean of its tets' values, mapped linearly from [vmin, vmax]
    (default: the field's range) through a matplotlib colormap. Vertices in no tet are grey.
    """
    v = _array("material values", values, (tets.shape[0],))
    tets = np.asarray(tets, np.int64)
    acc = np.zeros(num_vertices)
    cnt = np.zeros(num_vertices)
    np.add.at(acc, tets.ravel(), np.repeat(v, 4))
    np.add.at(cnt, tets.ravel(), 1.0)
    lo = float(v.min()) if vmin is None else float(vmin)
    hi = float(v.max()) if vmax is None else float(vmax)
    if not hi >= lo:
        raise ValueError(f"material colour range: vmin {lo} > vmax {hi} (allowed: vmin <= vmax)")
    mean = np.divide(acc, cnt, out=np.zeros_like(acc), where=cnt > 0)
    u = (mean - lo) / (hi - lo) if hi > lo else np.full_like(mean, 0.5)
    from matplotlib import colormaps

    rgba = (colormaps[cmap](np.clip(u, 0.0, 1.0)) * 255.0 + 0.5).astype(np.uint8)
    rgba[cnt == 0] = (128, 128, 128, 255)
    return rgba


def resolve_colors(material_colors, fem: Mapping[str, Trajectory]) -> dict[str, np.ndarray]:
    """Per FEM key, RGBA (N, 4) uint8 vertex colours.

    ``material_colors``: None; or one value for a single FEM key; or a dict key -> value.
    A value is either per-vertex colours (N, 3|4) uint8 or a per-tet scalar field (T,)
    float (e.g. log10 E), mapped by ``vertex_colors_from_tet_field``.
    """
    if material_colors is None:
        return {}
    if not isinstance(material_colors, Mapping):
        if len(fem) != 1:
            raise ValueError("material_colors: one array given for several FEM trajectories (allowed: a dict key -> array)")
        material_colors = {next(iter(fem)): material_colors}
    out = {}
    for k, c in material_colors.items():
        if k not in fem:
            raise ValueError(f"material_colors: key {k!r} is not an FEM trajectory (allowed: {sorted(fem)})")
        t = fem[k]
        n = t.positions.shape[1]
        a = np.asarray(c)
        if a.ndim == 2 and a.shape[0] == n and a.shape[1] in (3, 4) and a.dtype == np.uint8:
            out[k] = a if a.shape[1] == 4 else np.concatenate([a, np.full((n, 1), 255, np.uint8)], 1)
        elif a.ndim == 1 and a.shape[0] == len(t.tets):
            out[k] = vertex_colors_from_tet_field(a, np.asarray(t.tets), n)
        else:
            raise ValueError(
                f"material_colors[{k!r}]: shape {a.shape} dtype {a.dtype} (allowed: ({n}, 3|4) uint8 "
                f"vertex colours or ({len(t.tets)},) per-tet values)")
    return out


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file (e.g. the material field a run used)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


VERSIONED = ("rbadv", "numpy", "torch", "scipy", "mujoco", "pybullet", "ipctk", "rerun-sdk", "mcap",
             "mcap-protobuf-support", "foxglove-schemas-protobuf")


def versions() -> dict[str, str]:
    """Installed versions of rbadv and its main dependencies (absent ones left out).

    Read from package metadata, so nothing heavy (torch, mujoco) is imported.
    """
    from importlib import metadata

    out = {}
    for name in VERSIONED:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def run_metadata(*, scene: str | None = None, material_file: str | Path | None = None, **extra) -> dict:
    """Run metadata for the logs: scene name, the material file and its SHA-256, versions, extras."""
    md: dict = {}
    if scene is not None:
        md["scene"] = str(scene)
    if material_file is not None:
        md["material_file"] = str(material_file)
        md["material_sha256"] = file_sha256(material_file)
    md.update(extra)
    md["versions"] = versions()
    return md


def to_jsonable(value, field: str = "metadata"):
    """Metadata/obstacles -> plain JSON types (arrays to nested lists, numpy scalars to Python).

    NaN or Inf anywhere raises ValueError naming the entry; unknown objects become ``str``.
    """
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v, f"{field}[{k!r}]") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v, f"{field}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist(), field)
    if isinstance(value, np.generic):
        return to_jsonable(value.item(), field)
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not np.isfinite(value):
        raise ValueError(f"{field}: {value} (allowed: finite numbers in metadata)")
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def check_obstacles(field: str, obstacles) -> list[dict]:
    """Obstacles as dicts: {"name", "kind": "plane", "normal" (3,), "point" (3,)} or
    {"name", "kind": "mesh", "vertices" (n, 3), "faces" (m, 3)}; names unique."""
    out = []
    names = set()
    for i, ob in enumerate(obstacles or []):
        if not isinstance(ob, Mapping):
            raise ValueError(f"{field}[{i}]: expected a dict, got {type(ob).__name__}")
        name = check_name(f"{field}[{i}].name", str(ob.get("name", f"obstacle{i}")), single=True)
        if name in names:
            raise ValueError(f"{field}: duplicate obstacle name {name!r}")
        names.add(name)
        kind = ob.get("kind")
        if kind == "plane":
            nrm = _array(f"{field}[{name}].normal", ob.get("normal"), (3,))
            if np.linalg.norm(nrm) == 0:
                raise ValueError(f"{field}[{name}].normal: zero vector (allowed: a non-zero normal)")
            _array(f"{field}[{name}].point", ob.get("point"), (3,))
        elif kind == "mesh":
            v = _array(f"{field}[{name}].vertices", ob.get("vertices"), (None, 3))
            f = _array(f"{field}[{name}].faces", ob.get("faces"), (None, 3), np.int64)
            if f.size and (f.min() < 0 or f.max() >= len(v)):
                raise ValueError(f"{field}[{name}].faces: vertex ids outside [0, {len(v)})")
        else:
            raise ValueError(f"{field}[{name}].kind: {kind!r} (allowed: 'plane', 'mesh')")
        out.append({**ob, "name": name})
    return out


def obstacle_mesh(ob: Mapping, half_size: float) -> tuple[np.ndarray, np.ndarray]:
    """Triangles to draw an obstacle: a mesh as is, a plane as a square of ``half_size`` [m]
    around its point (normal out of the front face). Returns (vertices (n, 3), faces (m, 3))."""
    if ob["kind"] == "mesh":
        return np.asarray(ob["vertices"], np.float64), np.asarray(ob["faces"], np.int64)
    n = np.asarray(ob["normal"], np.float64)
    n = n / np.linalg.norm(n)
    p = np.asarray(ob["point"], np.float64)
    a = np.eye(3)[int(np.argmin(np.abs(n)))]
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    h = float(half_size)
    verts = np.array([p - h * u - h * v, p + h * u - h * v, p + h * u + h * v, p - h * u + h * v])
    return verts, np.array([[0, 1, 2], [0, 2, 3]], np.int64)


def plane_half_size(positions: np.ndarray, obstacles: list[dict]) -> float:
    """Half side [m] of the square drawn for planes: covers the bodies' sample-0 extent."""
    pos = np.asarray(positions).reshape(-1, 3)
    if not pos.size:
        return 1.0
    ext = float(np.ptp(pos, axis=0).max())
    far = max((float(np.linalg.norm(pos - np.asarray(o["point"], float), axis=1).max())
               for o in obstacles if o["kind"] == "plane"), default=0.0)
    return max(1.0, 5.0 * ext, 1.5 * far)


@dataclass
class LogContents:
    """What a log file gives back (``rbadv.recording.replay.read_log``)."""

    path: str
    format: str
    """"rrd" or "mcap" """
    fem: dict[str, Trajectory]
    """FEM trajectories by key; an rrd gives float32-rounded positions/velocities"""
    rigid: dict[str, RigidTrajectory]
    """rigid trajectories by key ("mujoco/ball", ...)"""
    metadata: dict
    """run metadata (scene, material hash, versions ...)"""
    material_colors: dict[str, np.ndarray]
    """per FEM key, the RGBA (N, 4) uint8 vertex colours logged, if any"""
    rigid_meshes: dict[str, tuple[np.ndarray, np.ndarray]]
    """per rigid key, (vertices in body frame (n, 3), faces (m, 3)) if logged"""
    truncated: bool = False
    """True when the file ended early (a partial file) and only its complete prefix was read"""
