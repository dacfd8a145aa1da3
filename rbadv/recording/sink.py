"""The log sink both writers share: sequencing, validation, flushing, closing.

A :class:`LogSink` takes FEM and rigid trajectories (``add_fem`` / ``add_rigid``: static parts
and every sample they hold) and appended samples (``add_step`` / ``add_rigid_step``), checks
everything before it reaches the file, keeps each stream's sample index and time strictly
increasing, flushes every ``flush_every`` appended samples so that the partial file stays
readable, and writes to ``NAME.partial.EXT``, renamed to ``NAME.EXT`` only by :meth:`close`.
Used as a context manager, an exception leaves the flushed partial file and no final file.

An encoder (``rbadv.recording.rrd.RrdWriter``, ``rbadv.recording.mcap_log.McapWriter``) subclasses
it and writes what it is handed, already checked:

- ``_open(metadata)``: open the file and write the run metadata (JSON-ready dict);
- ``_fem_static(key, traj, arrays, bodies, obstacles, colors)``: a trajectory's static parts
  (``_claim_obstacles`` gives the obstacles not written yet); returns extra per-key state;
- ``_fem_samples(key, steps, times, positions, velocities, diag_steps, diag_times, diagnostics)``:
  samples, with the diagnostics of the steps that produced samples ``diag_steps``;
- ``_rigid_static(key, traj, arrays, mesh)`` and ``_rigid_samples(key, steps, times, com, quat,
  lin_vel, ang_vel)``;
- ``_flush()``, ``_finish()`` (footer, then release the file) and ``_release()`` (release it
  without a footer).
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from rbadv.recording.schema import (
    _array,
    check_diagnostics,
    check_name,
    check_obstacles,
    check_quat,
    fem_bodies,
    normalise_fem,
    normalise_rigid,
    prevalidate,
    resolve_colors,
    rigid_body_mesh,
    to_jsonable,
    validate_fem,
    validate_rigid,
)
from rbadv.recording.atomic import commit, prepare
from rbadv.recording.trajectory import RigidTrajectory, Trajectory


class LogSink:
    """Base of the trajectory log writers (see the module docstring)."""

    container = "file"
    """what the messages call the output ("recording", "file")"""
    nonnegative_times = False
    """whether times must be >= 0 (MCAP log times are unsigned nanoseconds)"""

    def __init__(self, path, *, metadata: Mapping | None = None, flush_every: int = 25, fsync: bool = True):
        if int(flush_every) < 1:
            raise ValueError(f"flush_every: {flush_every} (allowed: >= 1 samples)")
        self._check_options()
        md = to_jsonable(dict(metadata or {}))  # checked before a file is opened
        self.final, self.partial = prepare(path)
        self._flush_every = int(flush_every)
        self._fsync = fsync
        self._last_flush_k = 0
        self._closed = False
        self._fem: dict[str, dict] = {}
        self._rigid: dict[str, dict] = {}
        self._obstacles: set[str] = set()
        self._open(md)

    # -- one-shot writes ---------------------------------------------------------------
    @classmethod
    def write(cls, path, fem, rigid=None, *, material_colors=None, rigid_meshes: Mapping | None = None, **options):
        """Write finished trajectories to ``path`` (atomically; every input checked before a
        file is opened); returns the final path. ``options`` go to the constructor."""
        fem_d = normalise_fem(fem)
        rigid_d = normalise_rigid(rigid)
        colors = resolve_colors(material_colors, fem_d)
        prevalidate(fem_d, rigid_d, nonnegative_times=cls.nonnegative_times)
        with cls(path, **options) as w:
            for k, t in fem_d.items():
                w.add_fem(k, t, material_colors=colors.get(k))
            for k, r in rigid_d.items():
                w.add_rigid(k, r, mesh=(rigid_meshes or {}).get(k))
        return w.final

    # -- sequencing --------------------------------------------------------------------
    def _check_start(self, field: str, t0: float) -> None:
        if self.nonnegative_times and t0 < 0:
            raise ValueError(f"{field}.times: starts at {t0} (allowed: >= 0 s in MCAP)")

    def _next(self, method: str, streams: dict, kind: str, adder: str, key: str, k: int, time: float):
        """The state of stream ``key`` and the time of its next sample ``k`` (checked)."""
        if key not in streams:
            raise ValueError(f"{method}: {kind} key {key!r} was not added (call {adder} first)")
        st = streams[key]
        if int(k) != st["last_k"] + 1:
            raise ValueError(f"{method}: step {k} (allowed: {st['last_k'] + 1}, the next sample)")
        t = float(time)
        if not np.isfinite(t) or t <= st["last_t"]:
            raise ValueError(f"{method}: time {t} (allowed: finite, > {st['last_t']} s)")
        return st, t

    def _claim_obstacles(self, obstacles: list[dict]) -> list[dict]:
        """The obstacles not written yet (now counted as written)."""
        new = [o for o in obstacles if o["name"] not in self._obstacles]
        self._obstacles.update(o["name"] for o in new)
        return new

    def _maybe_flush(self, k: int) -> None:
        """Flush once the step index has advanced ``flush_every`` past the last flush."""
        if k - self._last_flush_k >= self._flush_every:
            self._flush()
            self._last_flush_k = k

    # -- FEM ---------------------------------------------------------------------------
    def add_fem(self, key: str, traj: Trajectory, *, material_colors=None) -> None:
        """Log an FEM trajectory under ``key``: topology, obstacles, colours, all its samples.

        ``material_colors``: RGBA (N, 3|4) uint8 per vertex, or a per-tet scalar (T,) such
        as log10 E (see ``rbadv.recording.schema.vertex_colors_from_tet_field``), or None.
        """
        check_name("fem key", key)
        if key in self._fem:
            raise ValueError(f"fem key {key!r}: already added to this {self.container}")
        field = f"fem[{key!r}]"
        arrs = validate_fem(traj, field)
        self._check_start(field, arrs["times"][0])
        bodies = fem_bodies(traj, field)
        obstacles = check_obstacles(f"{field}.obstacles", traj.obstacles)
        colors = resolve_colors({key: material_colors} if material_colors is not None else None, {key: traj}).get(key)
        extra = self._fem_static(key, traj, arrs, bodies, obstacles, colors)
        self._fem[key] = dict(traj=traj, bodies=bodies, n=arrs["positions"].shape[1], masses=arrs["vertex_masses"],
                              last_k=-1, last_t=-np.inf, **(extra or {}))
        times = arrs["times"]
        steps = np.arange(times.shape[0])
        self._fem_samples(key, steps, times, arrs["positions"], arrs["velocities"], steps[1:], times[1:],
                          arrs["diagnostics"])
        self._fem[key].update(last_k=int(steps[-1]), last_t=float(times[-1]))
        self._flush()  # a partial file shows every added trajectory from the start

    def add_step(self, key: str, k: int, time: float, positions, velocities, diagnostics: Mapping | None = None) -> None:
        """Append sample ``k`` (= last + 1) at ``time`` [s] to FEM trajectory ``key``.

        positions, velocities: (N, 3) [m], [m/s]; diagnostics: name -> value of the step that
        produced this sample (energy_J, newton_iterations, min_distance_m, ...).
        """
        st, t = self._next("add_step", self._fem, "fem", "add_fem", key, k, time)
        n = st["n"]
        pos = _array(f"fem[{key!r}].positions[{k}]", positions, (n, 3))
        vel = _array(f"fem[{key!r}].velocities[{k}]", velocities, (n, 3))
        diag = check_diagnostics(f"fem[{key!r}].diagnostics[{k}]",
                                 {d: np.atleast_1d(np.asarray(v)) for d, v in (diagnostics or {}).items()}, 1)
        ks, ts = np.array([int(k)]), np.array([t])
        self._fem_samples(key, ks, ts, pos[None], vel[None], ks, ts, diag)
        st.update(last_k=int(k), last_t=t)
        self._maybe_flush(int(k))

    # -- rigid -------------------------------------------------------------------------
    def add_rigid(self, key: str, traj: RigidTrajectory, *, mesh: tuple | None = None) -> None:
        """Log a rigid trajectory under ``key`` ("mujoco/ball"): its mesh and all its samples.

        ``mesh``: (vertices (n, 3) in the body frame [m], faces (m, 3)); by default the surface
        of the FEM body of the same name already added (``rigid_body_mesh``), else none.
        """
        check_name("rigid key", key)
        if key in self._rigid:
            raise ValueError(f"rigid key {key!r}: already added to this {self.container}")
        arrs = validate_rigid(traj, f"rigid[{key!r}]")
        self._check_start(f"rigid[{key!r}]", arrs["times"][0])
        if mesh is None:
            mesh = rigid_body_mesh({k: v["traj"] for k, v in self._fem.items()}, traj)
        if mesh is not None:
            mesh = (_array(f"rigid[{key!r}] mesh vertices", mesh[0], (None, 3)), np.asarray(mesh[1], np.int64))
        self._rigid_static(key, traj, arrs, mesh)
        self._rigid[key] = dict(last_k=-1, last_t=-np.inf)
        times = arrs["times"]
        self._rigid_samples(key, np.arange(len(times)), **arrs)
        self._rigid[key].update(last_k=len(times) - 1, last_t=float(times[-1]))
        self._flush()

    def add_rigid_step(self, key: str, k: int, time: float, com, quat, lin_vel, ang_vel) -> None:
        """Append sample ``k`` of rigid trajectory ``key``: com (3,) [m], quat (w, x, y, z),
        lin_vel (3,) [m/s], ang_vel (3,) [rad/s] (world frame)."""
        st, t = self._next("add_rigid_step", self._rigid, "rigid", "add_rigid", key, k, time)
        f = f"rigid[{key!r}]"
        self._rigid_samples(
            key, np.array([int(k)]), np.array([t]), _array(f"{f}.com", com, (3,))[None],
            check_quat(f"{f}.quat", np.asarray(quat, np.float64)[None]),
            _array(f"{f}.lin_vel", lin_vel, (3,))[None], _array(f"{f}.ang_vel", ang_vel, (3,))[None])
        st.update(last_k=int(k), last_t=t)
        self._maybe_flush(int(k))

    # -- closing -----------------------------------------------------------------------
    def close(self):
        """Finish the file (footer, index), close it and rename it to its final name; returns it."""
        if self._closed:
            return self.final
        self._closed = True
        self._finish()
        return commit(self.partial, self.final, fsync=self._fsync)

    def abort(self):
        """Close without renaming: ``NAME.partial.EXT`` keeps what was flushed."""
        if self._closed:
            return
        self._closed = True
        self._release()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False

    # -- what an encoder writes --------------------------------------------------------
    def _check_options(self) -> None:
        """Check the encoder's own options (before a file is opened)."""

    def _open(self, metadata: dict) -> None:
        raise NotImplementedError

    def _fem_static(self, key, traj, arrays, bodies, obstacles, colors) -> dict | None:
        raise NotImplementedError

    def _fem_samples(self, key, steps, times, positions, velocities, diag_steps, diag_times, diagnostics) -> None:
        raise NotImplementedError

    def _rigid_static(self, key, traj, arrays, mesh) -> None:
        raise NotImplementedError

    def _rigid_samples(self, key, steps, times, com, quat, lin_vel, ang_vel) -> None:
        raise NotImplementedError

    def _flush(self) -> None:
        raise NotImplementedError

    def _finish(self) -> None:
        raise NotImplementedError

    def _release(self) -> None:
        raise NotImplementedError
