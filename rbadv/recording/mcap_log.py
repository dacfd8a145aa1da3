"""MCAP files of FEM and rigid trajectories: Foxglove scenes plus exact raw arrays.

Message log times are the simulation times in integer nanoseconds (``round(t * 1e9)``,
so times must be >= 0). Topics (``<key>`` as in ``write_rrd``):

Foxglove (protobuf, ``foxglove-schemas-protobuf``), for viewing:

- ``/fem/<key>/scene`` ``foxglove.SceneUpdate`` per sample: one entity ``fem/<key>/<body>``
  per body, frame ``world``, a ``TriangleListPrimitive`` of the body's surface (points =
  the surface vertices, float64; indices; per-vertex material colours when given).
- ``/obstacles`` ``foxglove.SceneUpdate`` once (planes drawn as a square).
- ``/tf`` ``foxglove.FrameTransform`` per rigid sample: ``world`` -> ``rigid/<key>``.
- ``/rigid/<key>/pose`` ``foxglove.PoseInFrame`` per rigid sample (com, quat; float64).
- ``/rigid/<key>/scene`` ``foxglove.SceneUpdate`` once: the body's surface in frame
  ``rigid/<key>`` (``frame_locked``), so it moves with ``/tf``.

Raw (JSON encoding, JSON-schema channels), to reproduce the trajectories exactly; arrays are
``{"dtype": "<f8" | "<i8" | "|u1", "shape": [...], "base64": "..."}`` (little-endian bytes)
and plain JSON numbers are Python ``repr`` floats (they round-trip float64 exactly):

- ``/rbadv/fem/<key>/static`` once: body_names, body_vertex_ranges, num_vertices, tets,
  surface_faces, vertex_masses, vertex_colors (optional), obstacles, metadata.
- ``/rbadv/fem/<key>/state`` per sample: step, time [s], positions (N, 3) [m] and
  velocities (N, 3) [m/s] float64, com {body: [x, y, z]} (for Foxglove plots).
- ``/rbadv/fem/<key>/diagnostics`` per step: step (the sample it produced), time,
  values {name: number; "inf"/"-inf" as strings}.
- ``/rbadv/rigid/<key>/static`` once: name, source, mesh (body frame) if any.
- ``/rbadv/rigid/<key>/state`` per sample: step, time, com, quat (w, x, y, z), lin_vel, ang_vel.

MCAP metadata records: ``rbadv.run`` (the run metadata; values that are not strings are
JSON-encoded and listed under ``_json_keys``) and ``rbadv.versions`` (package versions).
"""
from __future__ import annotations

import base64
import json
import struct
from collections.abc import Mapping

import numpy as np

from rbadv.recording.schema import LogContents, obstacle_mesh, plane_half_size, to_jsonable, versions
from rbadv.recording.sink import LogSink
from rbadv.recording.trajectory import RigidTrajectory, Trajectory

FEM_COLOR = (0.67, 0.71, 0.78, 1.0)
SOURCE_COLORS = {"mujoco": (0.9, 0.47, 0.16, 0.8), "pybullet": (0.24, 0.63, 0.35, 0.8), "fem": (0.35, 0.47, 0.86, 0.8)}
OTHER_COLOR = (0.7, 0.31, 0.7, 0.8)
OBSTACLE_COLOR = (0.55, 0.55, 0.55, 1.0)

_ARRAY_SCHEMA = {"type": "object", "properties": {
    "dtype": {"type": "string"}, "shape": {"type": "array", "items": {"type": "integer"}},
    "base64": {"type": "string", "contentEncoding": "base64"}}}
_VEC = {"type": "array", "items": {"type": "number"}}
SCHEMAS = {
    "rbadv.FemStatic": {"type": "object", "properties": {
        "key": {"type": "string"}, "body_names": {"type": "array", "items": {"type": "string"}},
        "body_vertex_ranges": {"type": "array"}, "num_vertices": {"type": "integer"},
        "tets": _ARRAY_SCHEMA, "surface_faces": _ARRAY_SCHEMA, "vertex_masses": _ARRAY_SCHEMA,
        "vertex_colors": _ARRAY_SCHEMA, "obstacles": {"type": "array"}, "metadata": {"type": "object"}}},
    "rbadv.FemState": {"type": "object", "properties": {
        "step": {"type": "integer"}, "time": {"type": "number"}, "positions": _ARRAY_SCHEMA,
        "velocities": _ARRAY_SCHEMA, "com": {"type": "object", "additionalProperties": _VEC}}},
    "rbadv.Diagnostics": {"type": "object", "properties": {
        "step": {"type": "integer"}, "time": {"type": "number"},
        "values": {"type": "object", "additionalProperties": {"type": ["number", "string"]}}}},
    "rbadv.RigidStatic": {"type": "object", "properties": {
        "key": {"type": "string"}, "name": {"type": "string"}, "source": {"type": "string"},
        "mesh_vertices": _ARRAY_SCHEMA, "mesh_faces": _ARRAY_SCHEMA}},
    "rbadv.RigidState": {"type": "object", "properties": {
        "step": {"type": "integer"}, "time": {"type": "number"}, "com": _VEC, "quat": _VEC,
        "lin_vel": _VEC, "ang_vel": _VEC}},
}


def encode_array(a: np.ndarray) -> dict:
    """numpy array -> {"dtype", "shape", "base64"} (little-endian)."""
    a = np.asarray(a)
    dt = {"f": "<f8", "i": "<i8", "u": "|u1" if a.dtype == np.uint8 else "<i8", "b": "|u1"}[a.dtype.kind]
    b = np.ascontiguousarray(a, dtype=np.dtype(dt))
    return {"dtype": dt, "shape": list(b.shape), "base64": base64.b64encode(b.tobytes()).decode("ascii")}


def decode_array(d: Mapping) -> np.ndarray:
    """Inverse of ``encode_array``."""
    a = np.frombuffer(base64.b64decode(d["base64"]), dtype=np.dtype(d["dtype"]))
    return a.reshape(d["shape"]).astype(a.dtype.newbyteorder("="), copy=True)


def _num(x: float):
    x = float(x)
    return x if np.isfinite(x) else ("inf" if x > 0 else "-inf")


def _unnum(x) -> float:
    return float(x)  # float("inf") / float("-inf") parse the strings


def _ns(t: float) -> int:
    return int(round(float(t) * 1e9))


class McapWriter(LogSink):
    """Stream an MCAP file to ``path`` (written as ``NAME.partial.mcap``, renamed on ``close``).

    Same methods as ``RrdWriter`` (``rbadv.recording.sink.LogSink``): ``add_fem``/``add_rigid`` log
    a trajectory's static parts and every sample it holds; ``add_step``/``add_rigid_step``
    append one sample. Every ``flush_every`` appended samples the open chunk is written out, so
    a reader of the partial file (``mcap.stream_reader``; ``read_mcap``) sees them. An exception
    inside ``with`` leaves the partial file (no footer) and no final file.
    """

    nonnegative_times = True

    def __init__(
        self,
        path,
        *,
        metadata: Mapping | None = None,
        flush_every: int = 25,
        chunk_size: int = 4 * 1024 * 1024,
        compression: str = "zstd",
        scene: bool = True,
        fsync: bool = True,
    ):
        from mcap.writer import CompressionType, Writer

        self._Writer = Writer
        self._compressions = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        self._compression = compression
        self._chunk_size = int(chunk_size)
        self._scene = bool(scene)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        super().__init__(path, metadata=metadata, flush_every=flush_every, fsync=fsync)

    def _check_options(self) -> None:
        if self._compression not in self._compressions:
            raise ValueError(f"compression: {self._compression!r} (allowed: {sorted(self._compressions)})")

    def _open(self, metadata: dict) -> None:
        self._file = open(self.partial, "wb")
        self._w = self._Writer(self._file, chunk_size=self._chunk_size,
                               compression=self._compressions[self._compression])
        v = versions()
        self._w.start(profile="", library=f"rbadv {v.get('rbadv', '?')} (mcap {v.get('mcap', '?')})")
        rec = {k: (x if isinstance(x, str) else json.dumps(x)) for k, x in metadata.items()}
        rec["_json_keys"] = json.dumps([k for k, x in metadata.items() if not isinstance(x, str)])
        self._w.add_metadata("rbadv.run", rec)
        self._w.add_metadata("rbadv.versions", v)

    # -- channels ----------------------------------------------------------------------
    def _proto_channel(self, topic: str, cls) -> int:
        if topic not in self._channels:
            from mcap_protobuf.schema import register_schema

            name = cls.DESCRIPTOR.full_name
            if name not in self._schemas:
                self._schemas[name] = register_schema(self._w, cls)
            self._channels[topic] = self._w.register_channel(topic=topic, message_encoding="protobuf",
                                                             schema_id=self._schemas[name])
        return self._channels[topic]

    def _json_channel(self, topic: str, schema: str) -> int:
        if topic not in self._channels:
            if schema not in self._schemas:
                self._schemas[schema] = self._w.register_schema(
                    name=schema, encoding="jsonschema", data=json.dumps(SCHEMAS[schema]).encode())
            self._channels[topic] = self._w.register_channel(topic=topic, message_encoding="json",
                                                             schema_id=self._schemas[schema])
        return self._channels[topic]

    def _proto(self, topic: str, msg, t_ns: int, seq: int = 0):
        cid = self._proto_channel(topic, type(msg))
        self._w.add_message(cid, log_time=t_ns, publish_time=t_ns, data=msg.SerializeToString(), sequence=seq)

    def _json(self, topic: str, schema: str, obj, t_ns: int, seq: int = 0):
        cid = self._json_channel(topic, schema)
        data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
        self._w.add_message(cid, log_time=t_ns, publish_time=t_ns, data=data, sequence=seq)

    def _flush(self) -> None:
        self._w.flush()

    # -- foxglove builders ---------------------------------------------------------------
    @staticmethod
    def _stamp(msg_ts, t_ns: int):
        msg_ts.seconds, msg_ts.nanos = divmod(t_ns, 1_000_000_000)

    def _triangles(self, entity, points: np.ndarray, faces: np.ndarray, colors=None, color=None):
        from foxglove_schemas_protobuf.Point3_pb2 import Point3

        prim = entity.triangles.add()
        prim.pose.orientation.w = 1.0
        prim.points.extend([Point3(x=a, y=b, z=c) for a, b, c in np.asarray(points, np.float64).tolist()])
        prim.indices.extend(np.asarray(faces, np.int64).reshape(-1).tolist())
        if colors is not None:
            prim.colors.extend(colors)
        elif color is not None:
            prim.color.r, prim.color.g, prim.color.b, prim.color.a = color
        return prim

    def _scene_entities(self, topic, t_ns, items):
        """items: (id, frame_id, frame_locked, points, faces, colors, color)."""
        from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

        upd = SceneUpdate()
        for eid, frame, locked, pts, faces, colors, color in items:
            ent = upd.entities.add()
            self._stamp(ent.timestamp, t_ns)
            ent.frame_id, ent.id, ent.frame_locked = frame, eid, locked
            self._triangles(ent, pts, faces, colors, color)
        self._proto(topic, upd, t_ns)

    # -- FEM ---------------------------------------------------------------------------
    def _fem_static(self, key, traj, arrs, bodies, obstacles, colors) -> dict:
        t0 = _ns(arrs["times"][0])
        static = {
            "key": key,
            "body_names": [b.name for b in bodies],
            "body_vertex_ranges": [[b.start, b.stop] for b in bodies],
            "num_vertices": arrs["positions"].shape[1],
            "tets": encode_array(arrs["tets"]),
            "surface_faces": encode_array(np.asarray(traj.surface_faces, np.int64)),
            "vertex_masses": encode_array(arrs["vertex_masses"]),
            "obstacles": to_jsonable(obstacles),
            "metadata": to_jsonable(traj.metadata),
        }
        if colors is not None:
            static["vertex_colors"] = encode_array(colors)
        self._json(f"/rbadv/fem/{key}/static", "rbadv.FemStatic", static, t0)
        half = plane_half_size(arrs["positions"][0], obstacles)
        new_obs = self._claim_obstacles(obstacles)
        if new_obs and self._scene:
            items = []
            for o in new_obs:
                v, f = obstacle_mesh(o, half)
                items.append((f"obstacles/{o['name']}", "world", False, v, f, None, OBSTACLE_COLOR))
            self._scene_entities("/obstacles", t0, items)
        body_colors = {}
        if colors is not None and self._scene:
            from foxglove_schemas_protobuf.Color_pb2 import Color

            for b in bodies:
                c = colors[b.start:b.stop][b.surface_vertices] / 255.0
                body_colors[b.name] = [Color(r=r, g=g, b=bb, a=a) for r, g, bb, a in c.tolist()]
        return dict(colors=body_colors)

    def _fem_samples(self, key, steps, times, pos, vel, dsteps, dtimes, diagnostics) -> None:
        off = len(steps) - len(dsteps)  # samples with no step before them (sample 0)
        for i, k in enumerate(steps):
            diag = {nm: v[i - off] for nm, v in diagnostics.items()} if i >= off else {}
            self._sample(key, int(k), times[i], pos[i], vel[i], diag)

    def _sample(self, key, k, t, pos, vel, diag):
        st = self._fem[key]
        t_ns = _ns(t)
        com = {}
        for b in st["bodies"]:
            m = st["masses"][b.start:b.stop]
            com[b.name] = (m @ pos[b.start:b.stop] / m.sum()).tolist()
        self._json(f"/rbadv/fem/{key}/state", "rbadv.FemState", {
            "step": int(k), "time": float(t), "positions": encode_array(pos), "velocities": encode_array(vel),
            "com": com}, t_ns, seq=int(k))
        if diag:
            self._json(f"/rbadv/fem/{key}/diagnostics", "rbadv.Diagnostics", {
                "step": int(k), "time": float(t), "values": {nm: _num(v) for nm, v in diag.items()}}, t_ns, seq=int(k))
        if self._scene:
            items = []
            for b in st["bodies"]:
                pts = pos[b.start:b.stop][b.surface_vertices]
                items.append((f"fem/{key}/{b.name}", "world", False, pts, b.surface_faces,
                              st["colors"].get(b.name), None if b.name in st["colors"] else FEM_COLOR))
            self._scene_entities(f"/fem/{key}/scene", t_ns, items)

    # -- rigid -------------------------------------------------------------------------
    def _rigid_static(self, key, traj, arrs, mesh) -> None:
        t0 = _ns(arrs["times"][0])
        static = {"key": key, "name": traj.name, "source": traj.source}
        if mesh is not None:
            mv, mf = mesh
            static.update(mesh_vertices=encode_array(mv), mesh_faces=encode_array(mf))
            if self._scene:
                self._scene_entities(f"/rigid/{key}/scene", t0, [(
                    f"rigid/{key}", f"rigid/{key}", True, mv, mf, None, SOURCE_COLORS.get(traj.source, OTHER_COLOR))])
        self._json(f"/rbadv/rigid/{key}/static", "rbadv.RigidStatic", static, t0)

    def _rigid_samples(self, key, steps, times, com, quat, lin_vel, ang_vel) -> None:
        for i, k in enumerate(steps):
            self._rigid_sample(key, int(k), times[i], com[i], quat[i], lin_vel[i], ang_vel[i])

    def _rigid_sample(self, key, k, t, com, quat, lin_vel, ang_vel):
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

        t_ns = _ns(t)
        w, x, y, z = (float(v) for v in quat)
        ft = FrameTransform(parent_frame_id="world", child_frame_id=f"rigid/{key}")
        self._stamp(ft.timestamp, t_ns)
        ft.translation.x, ft.translation.y, ft.translation.z = (float(v) for v in com)
        ft.rotation.x, ft.rotation.y, ft.rotation.z, ft.rotation.w = x, y, z, w
        self._proto("/tf", ft, t_ns, seq=int(k))
        pf = PoseInFrame(frame_id="world")
        self._stamp(pf.timestamp, t_ns)
        pf.pose.position.x, pf.pose.position.y, pf.pose.position.z = (float(v) for v in com)
        pf.pose.orientation.x, pf.pose.orientation.y, pf.pose.orientation.z, pf.pose.orientation.w = x, y, z, w
        self._proto(f"/rigid/{key}/pose", pf, t_ns, seq=int(k))
        self._json(f"/rbadv/rigid/{key}/state", "rbadv.RigidState", {
            "step": int(k), "time": float(t), "com": [float(v) for v in com], "quat": [w, x, y, z],
            "lin_vel": [float(v) for v in lin_vel], "ang_vel": [float(v) for v in ang_vel]}, t_ns, seq=int(k))

    # -- closing -----------------------------------------------------------------------
    def _finish(self) -> None:
        """Write the summary and footer and close the file."""
        try:
            self._w.finish()
        finally:
            self._file.close()

    def _release(self) -> None:
        """Flush what was written and close the file without a footer."""
        try:
            self._w.flush()
        finally:
            self._file.close()


def write_mcap(path, fem, rigid=None, **options):
    """Write finished trajectories to an MCAP file ``path`` (atomically); returns the path.

    Arguments and options as in ``write_rrd`` (material_colors, rigid_meshes), with
    :class:`McapWriter`'s: ``metadata`` (e.g. ``rbadv.recording.schema.run_metadata(...)``) becomes the
    ``rbadv.run`` metadata record; ``scene=False`` leaves out the Foxglove scene channels (raw
    arrays and poses only); flush_every, chunk_size, compression, fsync.
    """
    return McapWriter.write(path, fem, rigid, **options)


# ------------------------------------------------------------------------------------------
# reading back


class JsonDecoderFactory:
    """mcap decoder factory for ``json`` channels (``json.loads``)."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding == "json":
            return lambda data: json.loads(data)
        return None


def _records(path, topics=None):
    """(topic, decoded message) pairs and metadata records; truncated files read to their last
    complete record. Returns (messages, metadata {name: dict}, truncated)."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap_protobuf.decoder import DecoderFactory

    factories = [DecoderFactory(), JsonDecoderFactory()]
    keep = (lambda t: True) if topics is None else topics
    try:
        with open(path, "rb") as f:
            reader = make_reader(f, decoder_factories=factories)
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            msgs = [(ch.topic, dec) for _, ch, _, dec in reader.iter_decoded_messages(log_time_order=False)
                    if keep(ch.topic)]
        return msgs, meta, False
    except McapError:
        pass
    # no summary/footer (a partial file): stream records until the data stops
    schemas, channels, decoders, msgs, meta = {}, {}, {}, [], {}
    with open(path, "rb") as f:
        try:
            for r in StreamReader(f, skip_magic=False).records:
                if isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    channels[r.id] = r
                elif isinstance(r, Metadata):
                    meta[r.name] = dict(r.metadata)
                elif isinstance(r, Message):
                    ch = channels[r.channel_id]
                    if not keep(ch.topic):
                        continue
                    if r.channel_id not in decoders:
                        sc = schemas.get(ch.schema_id)
                        decoders[r.channel_id] = next(
                            d for d in (fa.decoder_for(ch.message_encoding, sc) for fa in factories) if d)
                    msgs.append((ch.topic, decoders[r.channel_id](r.data)))
        except (McapError, struct.error):
            # EndOfFile inside a record; struct.error when the file ends inside a
            # record's opcode/length header (mcap 1.6.0 does not wrap that one)
            pass
    return msgs, meta, True


def read_mcap(path) -> LogContents:
    """Read an MCAP file written by ``write_mcap``/``McapWriter`` back into trajectories.

    Everything comes from the raw JSON channels, exactly (float64). A partial file (no
    footer) gives the complete samples of its flushed prefix (``truncated`` True).
    """
    msgs, meta, truncated = _records(path, topics=lambda t: t.startswith("/rbadv/"))
    if "rbadv.run" not in meta and truncated and not msgs:  # cut before its first records
        return LogContents(path=str(path), format="mcap", fem={}, rigid={}, metadata={},
                           material_colors={}, rigid_meshes={}, truncated=True)
    if "rbadv.run" not in meta:
        raise ValueError(f"{path}: not an rbadv MCAP file (no rbadv.run metadata record)")
    run = dict(meta["rbadv.run"])
    json_keys = set(json.loads(run.pop("_json_keys", "[]")))
    run = {k: (json.loads(v) if k in json_keys else v) for k, v in run.items()}
    if "rbadv.versions" in meta and "versions" not in run:
        run["versions"] = meta["rbadv.versions"]
    fem_static, fem_state, fem_diag = {}, {}, {}
    rig_static, rig_state = {}, {}
    for topic, m in msgs:
        parts = topic.split("/")
        kind, leaf, key = parts[2], parts[-1], "/".join(parts[3:-1])
        if kind == "fem":
            if leaf == "static":
                fem_static[key] = m
            elif leaf == "state":
                fem_state.setdefault(key, {})[m["step"]] = m
            elif leaf == "diagnostics":
                fem_diag.setdefault(key, {})[m["step"]] = m
        elif kind == "rigid":
            if leaf == "static":
                rig_static[key] = m
            elif leaf == "state":
                rig_state.setdefault(key, {})[m["step"]] = m
    fem, colors = {}, {}
    for key, st in fem_static.items():
        states = fem_state.get(key, {})
        diags = fem_diag.get(key, {})
        s = 0
        while s in states:
            s += 1
        if diags:
            d = 1
            while d in diags:
                d += 1
            s = min(s, d)
        truncated |= s < (max(states) + 1 if states else 0)
        if s == 0:
            truncated = True
            continue
        names = sorted({nm for k in range(1, s) for nm in diags.get(k, {}).get("values", {})})
        diagnostics = {nm: np.array([_unnum(diags[k]["values"][nm]) for k in range(1, s)], np.float64)
                       for nm in names}
        fem[key] = Trajectory(
            times=np.array([states[k]["time"] for k in range(s)], np.float64),
            positions=np.stack([decode_array(states[k]["positions"]) for k in range(s)]),
            velocities=np.stack([decode_array(states[k]["velocities"]) for k in range(s)]),
            tets=decode_array(st["tets"]), surface_faces=decode_array(st["surface_faces"]),
            body_names=list(st["body_names"]), body_vertex_ranges=[tuple(r) for r in st["body_vertex_ranges"]],
            vertex_masses=decode_array(st["vertex_masses"]), diagnostics=diagnostics,
            obstacles=st["obstacles"], metadata=st["metadata"])
        if "vertex_colors" in st:
            colors[key] = decode_array(st["vertex_colors"])
    rigid, meshes = {}, {}
    for key, st in rig_static.items():
        states = rig_state.get(key, {})
        s = 0
        while s in states:
            s += 1
        truncated |= s < (max(states) + 1 if states else 0)
        if s == 0:
            truncated = True
            continue
        rows = [states[k] for k in range(s)]
        rigid[key] = RigidTrajectory(
            times=np.array([r["time"] for r in rows], np.float64),
            com=np.array([r["com"] for r in rows], np.float64), quat=np.array([r["quat"] for r in rows], np.float64),
            lin_vel=np.array([r["lin_vel"] for r in rows], np.float64),
            ang_vel=np.array([r["ang_vel"] for r in rows], np.float64), name=st["name"], source=st["source"])
        if "mesh_vertices" in st:
            meshes[key] = (decode_array(st["mesh_vertices"]), decode_array(st["mesh_faces"]))
    return LogContents(path=str(path), format="mcap", fem=fem, rigid=rigid, metadata=run,
                       material_colors=colors, rigid_meshes=meshes, truncated=truncated)
