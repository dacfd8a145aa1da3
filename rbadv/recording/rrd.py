"""Rerun recordings (``.rrd``, rerun-sdk 0.41) of FEM and rigid trajectories.

Entity layout (timelines: ``step`` = sample index k of each trajectory, a sequence, and
``sim_time`` = ``times[k]`` as a duration; align different trajectories by ``sim_time``):

- ``/obstacles/<name>``: static ``Mesh3D`` (planes drawn as a square).
- ``/fem/<key>/<body>``: ``Mesh3D``; triangle indices and vertex colours (the material
  field, else one colour) static, vertex positions per step (every vertex of the body,
  float32), plus ``velocities`` (float32, flattened (3n,)) per step.
- ``/rigid/<key>``: ``Transform3D`` per step (translation = centre of mass, rotation =
  ``quat``); ``/rigid/<key>/mesh``: static ``Mesh3D`` of the same surface in the body frame.
- ``/plots/com_<x|y|z>/fem/<key>/<body>``, ``/plots/com_<x|y|z>/rigid/<key>``: ``Scalars``.
- ``/diagnostics/<name>/<key>``: ``Scalars`` (float64) at step k for the step that made sample k.
- ``/rbadv/...``: what reading back needs, as ``AnyValues``: ``/rbadv/run`` (static run
  metadata JSON), ``/rbadv/fem/<key>`` (static JSON + tets, surface faces, vertex masses,
  colours; per step ``time_s`` float64), ``/rbadv/rigid/<key>`` (static JSON + body-frame
  mesh; per step ``time_s``, ``com``, ``quat`` (w, x, y, z), ``lin_vel``, ``ang_vel`` float64).

So an rrd gives back times, diagnostics and rigid states exactly and FEM positions and
velocities to float32. A blueprint puts the FEM and the rigid engines side by side.
"""
from __future__ import annotations

import json
import warnings
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from rbadv.recording.schema import LogContents, obstacle_mesh, plane_half_size, to_jsonable, versions
from rbadv.recording.sink import LogSink
from rbadv.recording.trajectory import RigidTrajectory, Trajectory

FEM_COLOR = (170, 180, 200, 255)
SOURCE_COLORS = {"mujoco": (230, 120, 40, 255), "pybullet": (60, 160, 90, 255), "fem": (90, 120, 220, 255)}
OTHER_COLOR = (180, 80, 180, 255)
OBSTACLE_COLOR = (140, 140, 140, 255)
_AXES = "xyz"


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    return np.asarray(q_wxyz)[..., [1, 2, 3, 0]]


class RrdWriter(LogSink):
    """Stream a rerun recording to ``path`` (written as ``NAME.partial.rrd``, renamed on ``close``).

    ``add_fem``/``add_rigid`` log a trajectory's static parts and every sample it holds
    (batched); ``add_step``/``add_rigid_step`` append one sample. Every ``flush_every``
    appended samples the recording is flushed to disk, so the partial file stays readable.
    Used as a context manager, an exception leaves the flushed partial file and no final file
    (sequencing, checks and closing: ``rbadv.recording.sink.LogSink``).
    """

    container = "recording"

    def __init__(
        self,
        path,
        *,
        recording_name: str | None = None,
        application_id: str = "rbadv",
        metadata: Mapping | None = None,
        flush_every: int = 25,
        blueprint: bool = True,
        fsync: bool = True,
    ):
        import rerun as rr

        self._rr = rr
        self._recording_name = recording_name
        self._application_id = application_id
        self._blueprint = blueprint
        self._diag_names: set[str] = set()
        super().__init__(path, metadata=metadata, flush_every=flush_every, fsync=fsync)

    def _open(self, metadata: dict) -> None:
        rr = self._rr
        rec = rr.RecordingStream(self._application_id)
        if not rec.is_enabled():
            raise RuntimeError("rerun logging is disabled in this process (RERUN=off?); cannot write an .rrd")
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        rec.save(str(self.partial))
        self._rec = rec
        if self._recording_name:
            rec.send_recording_name(str(self._recording_name))
        rec.log("rbadv/run", rr.AnyValues(meta_json=json.dumps(metadata), versions_json=json.dumps(versions())),
                static=True)

    # -- helpers -----------------------------------------------------------------------
    def _index(self, steps, times):
        rr = self._rr
        return [rr.TimeColumn("step", sequence=np.asarray(steps, np.int64)),
                rr.TimeColumn("sim_time", duration=np.asarray(times, np.float64))]

    def _any(self, name: str, arr: np.ndarray):
        """AnyValues column with one flattened row per leading index."""
        import pyarrow as pa

        a = np.ascontiguousarray(arr)
        rows = a.shape[0]
        width = int(np.prod(a.shape[1:])) if a.ndim > 1 else 1
        # a pyarrow array skips AnyValues' per-element Python conversion of numpy input
        return self._rr.AnyValues.columns(**{name: pa.array(a.reshape(-1))}).partition(np.full(rows, width))

    def _flush(self) -> None:
        self._rec.flush()

    # -- FEM ---------------------------------------------------------------------------
    def _fem_static(self, key, traj, arrs, bodies, obstacles, colors) -> None:
        rr = self._rr
        n = arrs["positions"].shape[1]
        meta = {
            "key": key,
            "body_names": [b.name for b in bodies],
            "body_vertex_ranges": [[b.start, b.stop] for b in bodies],
            "num_vertices": n,
            "obstacles": to_jsonable(obstacles),
            "metadata": to_jsonable(traj.metadata),
        }
        static = dict(
            meta_json=json.dumps(meta),
            tets=arrs["tets"].reshape(-1),
            surface_faces=np.asarray(traj.surface_faces, np.int64).reshape(-1),
            vertex_masses=arrs["vertex_masses"],
        )
        if colors is not None:
            static["vertex_colors"] = colors.reshape(-1).astype(np.int64)
        self._rec.log(f"rbadv/fem/{key}", rr.AnyValues(**static), static=True)
        half = plane_half_size(arrs["positions"][0], obstacles)
        for ob in self._claim_obstacles(obstacles):
            v, f = obstacle_mesh(ob, half)
            self._rec.log(f"obstacles/{ob['name']}", rr.Mesh3D(
                vertex_positions=v, triangle_indices=f, albedo_factor=OBSTACLE_COLOR), static=True)
        for b in bodies:
            kw = dict(triangle_indices=b.faces)
            if colors is not None:
                kw["vertex_colors"] = colors[b.start:b.stop]
            else:
                kw["albedo_factor"] = FEM_COLOR
            self._rec.log(f"fem/{key}/{b.name}", rr.Mesh3D.from_fields(**kw), static=True)

    def _fem_samples(self, key, steps, times, pos, vel, dsteps, dtimes, diagnostics) -> None:
        rr = self._rr
        st = self._fem[key]
        s = len(steps)
        idx = self._index(steps, times)
        self._rec.send_columns(f"rbadv/fem/{key}", indexes=idx, columns=self._any("time_s", times))
        masses = st["masses"]
        for b in st["bodies"]:
            p = pos[:, b.start:b.stop]
            nb = b.stop - b.start
            cols = [*rr.Mesh3D.columns(vertex_positions=p.reshape(-1, 3)).partition(np.full(s, nb)),
                    *self._any("velocities", vel[:, b.start:b.stop].astype(np.float32))]
            self._rec.send_columns(f"fem/{key}/{b.name}", indexes=idx, columns=cols)
            m = masses[b.start:b.stop]
            com = np.einsum("n,snk->sk", m, p) / m.sum()
            for a in range(3):
                self._rec.send_columns(f"plots/com_{_AXES[a]}/fem/{key}/{b.name}", indexes=idx,
                                       columns=rr.Scalars.columns(scalars=com[:, a]))
        # diagnostics[name][i] belongs to the step that produced sample dsteps[i]
        for name, vals in diagnostics.items():
            self._diag_names.add(name)
            if len(vals):
                self._rec.send_columns(f"diagnostics/{name}/{key}", indexes=self._index(dsteps, dtimes),
                                       columns=rr.Scalars.columns(scalars=vals))

    # -- rigid -------------------------------------------------------------------------
    def _rigid_static(self, key, traj, arrs, mesh) -> None:
        rr = self._rr
        meta = {"key": key, "name": traj.name, "source": traj.source, "has_mesh": mesh is not None}
        static = dict(meta_json=json.dumps(meta))
        if mesh is not None:
            mv, mf = mesh
            static.update(mesh_vertices=mv.reshape(-1), mesh_faces=mf.reshape(-1))
            color = SOURCE_COLORS.get(traj.source, OTHER_COLOR)
            self._rec.log(f"rigid/{key}/mesh", rr.Mesh3D(vertex_positions=mv, triangle_indices=mf,
                                                        albedo_factor=color), static=True)
        else:
            self._rec.log(f"rigid/{key}", rr.TransformAxes3D(0.1), static=True)
        self._rec.log(f"rbadv/rigid/{key}", rr.AnyValues(**static), static=True)

    def _rigid_samples(self, key, steps, times, com, quat, lin_vel, ang_vel) -> None:
        rr = self._rr
        idx = self._index(steps, times)
        self._rec.send_columns(f"rigid/{key}", indexes=idx,
                               columns=rr.Transform3D.columns(translation=com, quaternion=_xyzw(quat)))
        cols = [*self._any("time_s", times), *self._any("com", com), *self._any("quat", quat),
                *self._any("lin_vel", lin_vel), *self._any("ang_vel", ang_vel)]
        self._rec.send_columns(f"rbadv/rigid/{key}", indexes=idx, columns=cols)
        for a in range(3):
            self._rec.send_columns(f"plots/com_{_AXES[a]}/rigid/{key}", indexes=idx,
                                   columns=rr.Scalars.columns(scalars=com[:, a]))

    # -- closing -----------------------------------------------------------------------
    def _send_blueprint(self):
        import rerun.blueprint as rrb

        views = [rrb.Spatial3DView(origin="/", contents=["/obstacles/**", f"/fem/{k}/**"], name=f"FEM {k}")
                 for k in self._fem]
        sources = sorted({k.split("/")[0] for k in self._rigid})
        views += [rrb.Spatial3DView(origin="/", contents=["/obstacles/**", f"/rigid/{s}/**"], name=s)
                  for s in sources]
        plots = [rrb.TimeSeriesView(origin=f"/plots/com_{a}", name=f"com {a} [m]") for a in _AXES]
        diags = [rrb.TimeSeriesView(origin=f"/diagnostics/{d}", name=d) for d in sorted(self._diag_names)]
        lower = [rrb.Horizontal(*plots)]
        if diags:
            lower.append(rrb.Tabs(*diags))
        bp = rrb.Blueprint(rrb.Vertical(rrb.Horizontal(*views) if views else rrb.Spatial3DView(origin="/"),
                                        rrb.Horizontal(*lower), row_shares=[3, 2]), collapse_panels=True)
        self._rec.send_blueprint(bp, make_active=True, make_default=True)

    def _finish(self) -> None:
        """Send the blueprint (when anything was logged), flush and close the recording."""
        try:
            if self._blueprint and (self._fem or self._rigid):
                self._send_blueprint()
        finally:
            self._release()

    def _release(self) -> None:
        try:
            self._rec.flush()
        finally:
            self._rec.disconnect()


def write_rrd(path, fem, rigid=None, **options):
    """Write finished trajectories to a rerun recording ``path`` (atomically); returns the path.

    fem: a Trajectory (key "fem"), a dict key -> Trajectory ("final", "best", ...) or None.
    rigid: key -> RigidTrajectory ("mujoco/ball"), or a list keyed "<source>/<name>".
    Options (keywords): material_colors, per FEM key (or one value for a single one): (N, 3|4)
    uint8 colours or a per-tet scalar (T,) (e.g. log10 E [log Pa]) shown through a colormap;
    rigid_meshes, key -> (vertices in body frame (n, 3), faces (m, 3)) (default: the FEM body of
    the same name); and :class:`RrdWriter`'s: metadata (run metadata: scene, material hash,
    versions), recording_name, application_id, flush_every, fsync.
    """
    return RrdWriter.write(path, fem, rigid, **options)


# ------------------------------------------------------------------------------------------
# reading back


def _list_rows(col) -> list:
    """A list<...> arrow column -> per row a flat numpy array (None for a null row)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
    valid = col.is_valid().to_numpy(zero_copy_only=False)
    width = 1
    inner = col.type.value_type
    while isinstance(inner, pa.FixedSizeListType):
        width *= inner.list_size
        inner = inner.value_type
    flat = col.flatten()
    while isinstance(flat.type, pa.FixedSizeListType):
        flat = flat.flatten()
    vals = flat.to_numpy(zero_copy_only=False)
    out, pos = [], 0
    for ok, ln in zip(valid, lengths):
        if not ok:
            out.append(None)
            continue
        m = int(ln) * width
        out.append(vals[pos:pos + m])
        pos += m
    return out


RRD_MAGIC = b"RRF2"
_FILE_HEADER = 12  # b"RRF2", 4 bytes version, 4 bytes options
_FRAME_HEADER = 16  # kind u64 LE, payload length u64 LE


def complete_frames_end(data: bytes) -> int | None:
    """Byte offset where the last complete frame of .rrd bytes ends, if they end inside one.

    Returns None for bytes that are not an RRF2 stream or have no torn tail (rerun-sdk 0.41's
    framing: a 12-byte file header, then frames of (kind u64, length u64, payload); the last,
    kind 0, carries the footer).
    """
    import struct

    size = len(data)
    if data[:4] != RRD_MAGIC:
        return None
    pos = _FILE_HEADER
    while pos < size:
        if pos + _FRAME_HEADER > size:
            return pos
        kind, length = struct.unpack_from("<QQ", data, pos)
        if pos + _FRAME_HEADER + length > size:
            return pos
        if kind == 0:
            return None
        pos += _FRAME_HEADER + length
    return None


def _collect(path):
    """entity path -> {"static": {component: flat array}, "temporal": {component: {step: flat}}},
    and whether the file lacks rerun's footer (it was never closed)."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            chunks = RrdReader(str(path)).stream().to_chunks()
            torn = False
        except RuntimeError:
            # a recording being written (or killed mid-write) can end inside a frame, and
            # RrdReader then rejects the whole file. Snapshot the bytes once (the file may
            # still be growing) and read their complete frames.
            import tempfile

            data = Path(path).read_bytes()
            if data[:4] != RRD_MAGIC:
                raise
            cut = complete_frames_end(data)
            with tempfile.TemporaryDirectory() as tmp:
                head = Path(tmp) / "prefix.rrd"
                head.write_bytes(data if cut is None else data[:cut])
                chunks = RrdReader(str(head)).stream().to_chunks()
            torn = True
    footerless = torn or any("no footer" in str(w.message) for w in caught)
    for w in caught:
        if "no footer" not in str(w.message):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    ents: dict[str, dict] = {}
    for ch in chunks:
        e = ents.setdefault(ch.entity_path, {"static": {}, "temporal": {}})
        rb = ch.to_record_batch()
        names = [n for n in rb.schema.names if n not in ("rerun.controls.RowId", "step", "sim_time", "log_time")]
        if ch.is_static:
            for n in names:
                rows = _list_rows(rb.column(n))
                if rows and rows[-1] is not None:
                    e["static"][n] = rows[-1]
            continue
        if "step" not in rb.schema.names:
            continue
        steps = rb.column("step").to_numpy()
        for n in names:
            d = e["temporal"].setdefault(n, {})
            for k, r in zip(steps, _list_rows(rb.column(n))):
                if r is not None:
                    d[int(k)] = r
    return ents, footerless


def _prefix(d: dict, start: int = 0) -> int:
    """Number of consecutive keys start, start+1, ... present in d."""
    k = start
    while k in d:
        k += 1
    return k - start


def _rbadv_streams(ents: dict, kind: str):
    """(static, metadata, temporal) of each ``/rbadv/<kind>/<key>`` entity that has its metadata."""
    for ep, e in ents.items():
        if ep.startswith(f"/rbadv/{kind}/") and "meta_json" in e["static"]:
            yield e["static"], json.loads(str(e["static"]["meta_json"][0])), e["temporal"]


def _complete(streams) -> tuple[int, bool]:
    """(samples that every stream holds from sample 0 on, whether some stream holds more)."""
    full = max((max(d) + 1 for d in streams if d), default=0)
    s_eff = min(_prefix(d) for d in streams)
    return s_eff, s_eff < full


def _read_fem(ents: dict) -> tuple[dict, dict, bool]:
    """FEM trajectories, their vertex colours and whether any was cut short."""
    fem: dict[str, Trajectory] = {}
    colors: dict[str, np.ndarray] = {}
    truncated = False
    for st, meta, temporal in _rbadv_streams(ents, "fem"):
        key = meta["key"]
        n = int(meta["num_vertices"])
        times_d = temporal.get("time_s", {})
        streams = [times_d]
        bodies = []
        for name, (s, t) in zip(meta["body_names"], meta["body_vertex_ranges"]):
            be = ents.get(f"/fem/{key}/{name}", {"temporal": {}})["temporal"]
            bodies.append((s, t, be.get("Mesh3D:vertex_positions", {}), be.get("velocities", {})))
            streams += [bodies[-1][2], bodies[-1][3]]
        diag_d = {}
        for dep, de in ents.items():
            parts = dep.split("/")
            if len(parts) >= 4 and parts[1] == "diagnostics" and "/".join(parts[3:]) == key:
                diag_d[parts[2]] = de["temporal"].get("Scalars:scalars", {})
        s_all, cut = _complete(streams)
        s_eff = min([s_all] + [1 + _prefix(d, 1) for d in diag_d.values()])  # diagnostics start at step 1
        truncated |= cut or s_eff < s_all
        if s_eff == 0:
            continue
        times = np.array([times_d[k][0] for k in range(s_eff)], np.float64)
        pos = np.empty((s_eff, n, 3))
        vel = np.empty((s_eff, n, 3))
        for s, t, pd, vd in bodies:
            pos[:, s:t] = np.stack([pd[k] for k in range(s_eff)]).reshape(s_eff, t - s, 3)
            vel[:, s:t] = np.stack([vd[k] for k in range(s_eff)]).reshape(s_eff, t - s, 3)
        diagnostics = {nm: np.array([d[k][0] for k in range(1, s_eff)], np.float64) for nm, d in diag_d.items()}
        fem[key] = Trajectory(
            times=times, positions=pos, velocities=vel,
            tets=np.asarray(st["tets"], np.int64).reshape(-1, 4),
            surface_faces=np.asarray(st["surface_faces"], np.int64).reshape(-1, 3),
            body_names=list(meta["body_names"]),
            body_vertex_ranges=[tuple(r) for r in meta["body_vertex_ranges"]],
            vertex_masses=np.asarray(st["vertex_masses"], np.float64),
            diagnostics=diagnostics, obstacles=meta["obstacles"], metadata=meta["metadata"])
        if "vertex_colors" in st:
            colors[key] = np.asarray(st["vertex_colors"]).astype(np.uint8).reshape(n, 4)
    return fem, colors, truncated


def _read_rigid(ents: dict) -> tuple[dict, dict, bool]:
    """Rigid trajectories, their body-frame meshes and whether any was cut short."""
    rigid: dict[str, RigidTrajectory] = {}
    meshes: dict[str, tuple] = {}
    truncated = False
    fields = ("time_s", "com", "quat", "lin_vel", "ang_vel")
    for st, meta, temporal in _rbadv_streams(ents, "rigid"):
        key = meta["key"]
        ds = [temporal.get(f, {}) for f in fields]
        s_eff, cut = _complete(ds)
        truncated |= cut
        if s_eff == 0:
            continue
        arr = {f: np.stack([d[k] for k in range(s_eff)]).astype(np.float64) for f, d in zip(fields, ds)}
        rigid[key] = RigidTrajectory(times=arr["time_s"][:, 0], com=arr["com"], quat=arr["quat"],
                                     lin_vel=arr["lin_vel"], ang_vel=arr["ang_vel"],
                                     name=meta["name"], source=meta["source"])
        if meta.get("has_mesh"):
            meshes[key] = (np.asarray(st["mesh_vertices"], np.float64).reshape(-1, 3),
                           np.asarray(st["mesh_faces"], np.int64).reshape(-1, 3))
    return rigid, meshes, truncated


def read_rrd(path) -> LogContents:
    """Read a recording written by ``write_rrd``/``RrdWriter`` back into trajectories.

    Positions and velocities come back as float64 copies of the float32 values logged;
    times, diagnostics and rigid states exactly. A partial file (no footer) is read as far
    as every stream of a trajectory is complete (``truncated`` is then True).
    """
    ents, footerless = _collect(path)
    if "/rbadv/run" not in ents:
        if footerless:  # a partial file before its first flush
            return LogContents(path=str(path), format="rrd", fem={}, rigid={}, metadata={},
                               material_colors={}, rigid_meshes={}, truncated=True)
        raise ValueError(f"{path}: not an rbadv recording (no /rbadv/run entity)")
    run_static = ents["/rbadv/run"]["static"]
    run_meta = json.loads(str(run_static["meta_json"][0]))
    if "versions_json" in run_static and "versions" not in run_meta:
        run_meta["versions"] = json.loads(str(run_static["versions_json"][0]))
    fem, colors, fem_cut = _read_fem(ents)
    rigid, meshes, rigid_cut = _read_rigid(ents)
    truncated = footerless or fem_cut or rigid_cut  # footerless: a recording never closed (a partial file)
    return LogContents(path=str(path), format="rrd", fem=fem, rigid=rigid, metadata=run_meta,
                       material_colors=colors, rigid_meshes=meshes, truncated=truncated)
