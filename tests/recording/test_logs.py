"""Trajectory logs: rerun (.rrd) and MCAP written, read back and compared with what was logged."""
from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from rbadv.recording.schema import (
    LogContents,
    quat_to_matrix,
    run_metadata,
    vertex_colors_from_tet_field,
)
from rbadv.recording.atomic import partial_path
from rbadv.recording.mcap_log import McapWriter, read_mcap, write_mcap
from rbadv.recording.replay import read_log
from rbadv.recording.rrd import RrdWriter, read_rrd, write_rrd
from rbadv.recording.trajectory import RigidTrajectory, Trajectory

REPO = Path(__file__).resolve().parents[2]


def _rotz(th):
    c, s = np.cos(th), np.sin(th)
    r = np.zeros(th.shape + (3, 3))
    r[..., 0, 0], r[..., 0, 1], r[..., 1, 0], r[..., 1, 1], r[..., 2, 2] = c, -s, s, c, 1.0
    return r


def make_run(steps: int = 12, h: float = 0.01, seed: int = 0):
    """Two tet balls thrown along parabolas with a spin about z, plus two rigid trajectories."""
    import trimesh

    from rbadv.mesh.tetgen import tetrahedralize

    rng = np.random.default_rng(seed)
    ico = trimesh.creation.icosphere(subdivisions=1, radius=0.1)
    m = tetrahedralize(ico.vertices, ico.faces)
    n = len(m.vertices)
    x0 = np.concatenate([m.vertices, m.vertices + [0.3, 0.0, 0.0]])
    tets = np.concatenate([m.tets, m.tets + n])
    faces = np.concatenate([m.faces, m.faces + n])
    ranges = [(0, n), (n, 2 * n)]
    times = np.arange(steps + 1) * h
    masses = rng.uniform(0.5, 1.5, 2 * n) * 1e-3
    omega = 3.0
    rot = _rotz(omega * times)
    pos = np.empty((steps + 1, 2 * n, 3))
    for s, e in ranges:
        c0 = masses[s:e] @ x0[s:e] / masses[s:e].sum()
        com = c0 + np.stack([0.5 * times, 0 * times, 1.0 + 2 * times - 4.905 * times**2], -1)
        pos[:, s:e] = np.einsum("sij,nj->sni", rot, x0[s:e] - c0) + com[:, None]
    pos += rng.normal(scale=1e-5, size=pos.shape)
    vel = rng.normal(size=pos.shape)
    diag = {"energy_J": rng.normal(size=steps), "newton_iterations": rng.integers(1, 9, steps),
            "min_distance_m": rng.uniform(1e-4, 1e-2, steps), "moment_residual": rng.uniform(0, 1e-9, steps)}
    obstacles = [{"name": "ground", "kind": "plane", "normal": [0, 0, 1.0], "point": [0, 0, 0.0]},
                 {"name": "ramp", "kind": "mesh", "vertices": np.eye(3), "faces": [[0, 1, 2]]}]
    fem = Trajectory(times, pos, vel, tets, faces, ["ball", "ball2"], ranges, masses, diag,
                     obstacles=obstacles, metadata={"scene": "synthetic", "h": h})
    q = np.stack([np.cos(omega * times / 2), 0 * times, 0 * times, np.sin(omega * times / 2)], -1)
    rigid = {f"{src}/ball": RigidTrajectory(times, fem.centre_of_mass(0) + rng.normal(scale=1e-3, size=(steps + 1, 3)),
                                            q, rng.normal(size=(steps + 1, 3)), np.tile([0, 0, omega], (steps + 1, 1)),
                                            "ball", src)
             for src in ("mujoco", "pybullet")}
    return fem, rigid


@pytest.fixture(scope="module")
def run():
    return make_run()


def assert_fem_equal(got: Trajectory, want: Trajectory, *, float32: bool):
    """Topology, every sample's positions/velocities (to the channel's precision), times, diagnostics."""
    assert np.array_equal(got.tets, want.tets)
    assert np.array_equal(got.surface_faces, want.surface_faces)
    assert got.body_names == want.body_names
    assert [tuple(r) for r in got.body_vertex_ranges] == [tuple(r) for r in want.body_vertex_ranges]
    assert np.array_equal(got.vertex_masses, want.vertex_masses)
    assert np.array_equal(got.times, want.times)
    cast = (lambda a: a.astype(np.float32).astype(np.float64)) if float32 else (lambda a: a)
    assert got.positions.dtype == np.float64
    assert np.array_equal(got.positions, cast(want.positions))
    assert np.array_equal(got.velocities, cast(want.velocities))
    assert sorted(got.diagnostics) == sorted(k for k, v in want.diagnostics.items() if len(v))
    for k, v in want.diagnostics.items():
        if len(v):
            assert np.array_equal(got.diagnostics[k], np.asarray(v, np.float64)), k
    assert got.metadata == want.metadata
    assert [o["name"] for o in got.obstacles] == [o["name"] for o in want.obstacles]
    assert got.obstacles[0]["normal"] == [0, 0, 1.0]


def assert_rigid_equal(got: dict, want: dict):
    """Rigid poses and velocities exactly (both formats hold them as float64)."""
    assert sorted(got) == sorted(want)
    for k, w in want.items():
        g = got[k]
        for f in ("times", "com", "quat", "lin_vel", "ang_vel"):
            assert np.array_equal(getattr(g, f), getattr(w, f)), (k, f)
        assert (g.name, g.source) == (w.name, w.source)


@pytest.fixture(scope="module")
def written(run, tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    fem, rigid = run
    log_e = np.log10(np.random.default_rng(3).uniform(1e5, 1e7, len(fem.tets)))
    md = {"scene": "synthetic", "material_sha256": "ab" * 32, "iteration": 7, "versions": {"numpy": np.__version__}}
    rrd = write_rrd(d / "run.rrd", {"final": fem}, rigid, material_colors={"final": log_e}, metadata=md,
                    recording_name="test run")
    mcap = write_mcap(d / "run.mcap", {"final": fem}, rigid, material_colors={"final": log_e}, metadata=md)
    return dict(dir=d, rrd=rrd, mcap=mcap, log_e=log_e, metadata=md)


def test_rrd_round_trip(run, written):
    """The .rrd gives back topology, float32 positions of every step, exact times, diagnostics, rigid states."""
    fem, rigid = run
    lc = read_rrd(written["rrd"])
    assert isinstance(lc, LogContents) and lc.format == "rrd" and not lc.truncated
    assert list(lc.fem) == ["final"]
    assert_fem_equal(lc.fem["final"], fem, float32=True)
    assert_rigid_equal(lc.rigid, rigid)
    assert lc.metadata == written["metadata"]
    colors = vertex_colors_from_tet_field(written["log_e"], fem.tets, fem.positions.shape[1])
    assert np.array_equal(lc.material_colors["final"], colors)
    assert not partial_path(written["rrd"]).exists()


def test_rrd_viewer_entities(run, written):
    """What the viewer shows: static topology and colours, per-step vertex positions, rigid transforms."""
    from rbadv.recording.rrd import _collect

    fem, rigid = run
    ents, footerless = _collect(written["rrd"])
    assert not footerless
    n = fem.body_vertex_ranges[0][1]
    body = ents["/fem/final/ball"]
    tri = body["static"]["Mesh3D:triangle_indices"].reshape(-1, 3)
    assert np.array_equal(tri, fem.surface_faces[(fem.surface_faces < n).all(1)])
    assert "Mesh3D:vertex_colors" in body["static"]
    assert "Mesh3D:vertex_positions" not in body["static"]  # positions are per step, never static
    steps = body["temporal"]["Mesh3D:vertex_positions"]
    assert sorted(steps) == list(range(fem.num_samples))
    assert np.array_equal(steps[5].reshape(-1, 3), fem.positions[5, :n].astype(np.float32))
    tr = ents["/rigid/mujoco/ball"]["temporal"]
    r = rigid["mujoco/ball"]
    assert np.allclose(tr["Transform3D:translation"][4], r.com[4], atol=1e-6)
    assert np.allclose(tr["Transform3D:quaternion"][4], r.quat[4][[1, 2, 3, 0]], atol=1e-7)
    assert sorted(ents["/diagnostics/energy_J/final"]["temporal"]["Scalars:scalars"]) == list(range(1, fem.num_samples))
    assert "/obstacles/ground" in ents and "/obstacles/ramp" in ents


def test_mcap_round_trip(run, written):
    """The raw channels of the .mcap give back every array exactly (float64), plus metadata records."""
    fem, rigid = run
    lc = read_mcap(written["mcap"])
    assert lc.format == "mcap" and not lc.truncated
    assert_fem_equal(lc.fem["final"], fem, float32=False)
    assert_rigid_equal(lc.rigid, rigid)
    md = dict(lc.metadata)
    assert md == written["metadata"]
    assert lc.material_colors["final"].shape == (fem.positions.shape[1], 4)


def test_mcap_foxglove_channels(run, written):
    """Foxglove channels decode with the protobuf decoder: surface triangles per step, rigid poses, tf."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    fem, rigid = run
    n = fem.body_vertex_ranges[0][1]
    faces = fem.surface_faces[(fem.surface_faces < n).all(1)]
    used = np.unique(faces)
    scenes, poses, tfs, metas = {}, {}, [], {}
    with open(written["mcap"], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        metas = {m.name: m.metadata for m in reader.iter_metadata()}
        topics = ["/fem/final/scene", "/rigid/mujoco/ball/pose", "/tf"]
        for schema, ch, msg, dec in reader.iter_decoded_messages(topics=topics):
            if ch.topic == "/fem/final/scene":
                scenes[msg.log_time] = dec
            elif ch.topic == "/tf":
                tfs.append(dec)
            else:
                poses[msg.log_time] = dec
    assert metas["rbadv.run"]["scene"] == "synthetic"
    assert "numpy" in metas["rbadv.versions"]
    assert len(scenes) == fem.num_samples
    k = 7
    upd = scenes[int(round(fem.times[k] * 1e9))]
    ent = next(e for e in upd.entities if e.id == "fem/final/ball")
    prim = ent.triangles[0]
    pts = np.array([[p.x, p.y, p.z] for p in prim.points])
    assert np.array_equal(pts, fem.positions[k, used])
    assert np.array_equal(used[np.array(prim.indices).reshape(-1, 3)], faces)
    assert len(prim.colors) == len(used)
    r = rigid["mujoco/ball"]
    pf = poses[int(round(r.times[k] * 1e9))]
    assert [pf.pose.position.x, pf.pose.position.y, pf.pose.position.z] == r.com[k].tolist()
    o = pf.pose.orientation
    assert [o.w, o.x, o.y, o.z] == r.quat[k].tolist()
    assert {t.child_frame_id for t in tfs} == {"rigid/mujoco/ball", "rigid/pybullet/ball"}


def test_rigid_mesh_in_body_frame(run, written):
    """The rigid engines' mesh, posed by sample 0, lands on the FEM body's sample-0 surface."""
    fem, rigid = run
    for lc in (read_rrd(written["rrd"]), read_mcap(written["mcap"])):
        v, f = lc.rigid_meshes["mujoco/ball"]
        r = rigid["mujoco/ball"]
        n = fem.body_vertex_ranges[0][1]
        used = np.unique(fem.surface_faces[(fem.surface_faces < n).all(1)])
        world = v @ quat_to_matrix(r.quat[0]).T + fem.centre_of_mass(0)[0]
        assert np.allclose(world, fem.positions[0, used], atol=1e-12)
        assert f.max() == len(v) - 1


def test_interrupted_one_shot_write_keeps_final_name_clean(run, tmp_path, monkeypatch):
    """A crash mid-write leaves no file under the final name (an older one stays intact), and the
    partial file, closed on the way out, holds what was written before the crash."""
    fem, rigid = run

    def crash(self, *a, **k):
        raise KeyboardInterrupt("interrupted while logging the rigid trajectories")

    for ext, cls, write, read in ((".rrd", RrdWriter, write_rrd, read_rrd), (".mcap", McapWriter, write_mcap, read_mcap)):
        final = tmp_path / f"a{ext}"
        write(final, fem, rigid)
        before = final.read_bytes()
        with monkeypatch.context() as m:
            m.setattr(cls, "add_rigid", crash)
            with pytest.raises(KeyboardInterrupt):
                write(final, {"first": fem}, rigid)
        assert final.read_bytes() == before
        assert read(final).fem["fem"].num_samples == fem.num_samples
        lc = read(partial_path(final))
        assert list(lc.fem) == ["first"] and not lc.rigid
        assert_fem_equal(lc.fem["first"], fem, float32=ext == ".rrd")
        final.unlink()
        with monkeypatch.context() as m:
            m.setattr(cls, "add_rigid", crash)
            with pytest.raises(KeyboardInterrupt):
                write(final, {"first": fem}, rigid)
        assert not final.exists()


def _stream(writer, fem, rigid, upto, fail_at=None, read_partial_at=None, reader=None):
    """Write sample 0 with add_fem/add_rigid, then add_step up to ``upto``; optionally read mid-run."""
    first = Trajectory(fem.times[:1], fem.positions[:1], fem.velocities[:1], fem.tets, fem.surface_faces,
                       fem.body_names, fem.body_vertex_ranges, fem.vertex_masses, {}, fem.obstacles, fem.metadata)
    seen = None
    writer.add_fem("fem", first)
    for key, r in rigid.items():
        writer.add_rigid(key, RigidTrajectory(r.times[:1], r.com[:1], r.quat[:1], r.lin_vel[:1], r.ang_vel[:1],
                                              r.name, r.source))
    for k in range(1, upto + 1):
        if k == fail_at:
            raise RuntimeError("simulated crash")
        writer.add_step("fem", k, fem.times[k], fem.positions[k], fem.velocities[k],
                        {n: v[k - 1] for n, v in fem.diagnostics.items()})
        for key, r in rigid.items():
            writer.add_rigid_step(key, k, r.times[k], r.com[k], r.quat[k], r.lin_vel[k], r.ang_vel[k])
        if k == read_partial_at:
            seen = reader(writer.partial)
    return seen


def _prefix(fem: Trajectory, s: int) -> Trajectory:
    return Trajectory(fem.times[:s], fem.positions[:s], fem.velocities[:s], fem.tets, fem.surface_faces,
                      fem.body_names, fem.body_vertex_ranges, fem.vertex_masses,
                      {k: v[:s - 1] for k, v in fem.diagnostics.items()}, fem.obstacles, fem.metadata)


@pytest.mark.parametrize("fmt", ["rrd", "mcap"])
def test_streaming_writer_flushes_readable_partials(run, tmp_path, fmt):
    """A running writer's partial file reads back its flushed prefix; the finished file equals the run."""
    fem, rigid = run
    cls, read = (RrdWriter, read_rrd) if fmt == "rrd" else (McapWriter, read_mcap)
    final = tmp_path / f"s.{fmt}"
    w = cls(final, flush_every=4)
    mid = _stream(w, fem, rigid, fem.num_samples - 1, read_partial_at=9, reader=read)
    assert mid.fem["fem"].num_samples >= 9  # flushed after appended samples 4 and 8
    assert_fem_equal(mid.fem["fem"], _prefix(fem, mid.fem["fem"].num_samples), float32=fmt == "rrd")
    assert not final.exists()
    w.close()
    lc = read(final)
    assert_fem_equal(lc.fem["fem"], fem, float32=fmt == "rrd")
    assert_rigid_equal(lc.rigid, rigid)
    assert not partial_path(final).exists()


@pytest.mark.parametrize("fmt", ["rrd", "mcap"])
def test_streaming_writer_exception_leaves_partial(run, tmp_path, fmt):
    """An exception inside ``with`` leaves NAME.partial.EXT with every sample logged and no final file."""
    fem, rigid = run
    cls, read = (RrdWriter, read_rrd) if fmt == "rrd" else (McapWriter, read_mcap)
    final = tmp_path / f"x.{fmt}"
    with pytest.raises(RuntimeError, match="simulated crash"):
        with cls(final, flush_every=100) as w:
            _stream(w, fem, rigid, fem.num_samples - 1, fail_at=6)
    assert not final.exists()
    lc = read(partial_path(final))
    assert_fem_equal(lc.fem["fem"], _prefix(fem, 6), float32=fmt == "rrd")
    assert lc.rigid["mujoco/ball"].com.shape == (6, 3)


@pytest.mark.parametrize("fmt", ["rrd", "mcap"])
def test_killed_process_partial_is_readable(tmp_path, fmt):
    """A process killed (SIGKILL) after a flush leaves a partial file that reads back its flushed prefix."""
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(REPO)!r}); sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_logs import make_run, _stream
        from rbadv.recording.rrd import RrdWriter
        from rbadv.recording.mcap_log import McapWriter
        fem, rigid = make_run()
        cls = RrdWriter if {fmt!r} == "rrd" else McapWriter
        w = cls({str(tmp_path / f"k.{fmt}")!r}, flush_every=5)
        _stream(w, fem, rigid, 10)
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    p = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert p.returncode == -9, p.stderr.decode()[-2000:]
    assert not (tmp_path / f"k.{fmt}").exists()
    lc = read_log(tmp_path / f"k.partial.{fmt}")
    fem, _ = make_run()
    s = lc.fem["fem"].num_samples
    assert s >= 11  # flushed at steps 5 and 10, then killed
    assert_fem_equal(lc.fem["fem"], _prefix(fem, s), float32=fmt == "rrd")
    assert lc.truncated  # no footer: the file was never closed


@pytest.mark.parametrize("fmt", ["rrd", "mcap"])
def test_file_cut_at_any_byte_gives_complete_samples(run, tmp_path, fmt):
    """A log cut short (a run killed mid-write) reads back as its complete samples only
    (``truncated``), never garbage; rrd's torn last frame is dropped, MCAP's torn record too."""
    fem, _ = run
    cls, read = (RrdWriter, read_rrd) if fmt == "rrd" else (McapWriter, read_mcap)
    w = cls(tmp_path / f"c.{fmt}", flush_every=2)
    _stream(w, fem, {}, fem.num_samples - 1)
    w.close()
    data = (tmp_path / f"c.{fmt}").read_bytes()
    counts = []
    for frac in (0.35, 0.6, 0.9, 0.999):
        cut = tmp_path / f"cut.{fmt}"
        cut.write_bytes(data[: int(len(data) * frac)])
        lc = read(cut)
        assert lc.truncated
        s = lc.fem["fem"].num_samples if "fem" in lc.fem else 0
        counts.append(s)
        if s:
            assert_fem_equal(lc.fem["fem"], _prefix(fem, s), float32=fmt == "rrd")
    assert counts == sorted(counts) and counts[-1] > 0, counts


def test_two_recordings_in_one_process(run, tmp_path):
    """Two RrdWriters open at once write independent, complete recordings."""
    fem, rigid = run
    a, b = RrdWriter(tmp_path / "a.rrd"), RrdWriter(tmp_path / "b.rrd")
    a.add_fem("fem", fem)
    b.add_rigid("mujoco/ball", rigid["mujoco/ball"])
    a.close()
    b.close()
    la, lb = read_rrd(tmp_path / "a.rrd"), read_rrd(tmp_path / "b.rrd")
    assert list(la.fem) == ["fem"] and not la.rigid
    assert not lb.fem and list(lb.rigid) == ["mujoco/ball"]
    assert "mujoco/ball" not in lb.rigid_meshes  # no FEM body of that name in b
    assert la.metadata["versions"]["numpy"] == np.__version__  # versions are recorded without being asked
    lm = read_mcap(write_mcap(tmp_path / "c.mcap", fem, list(rigid.values())))
    assert list(lm.fem) == ["fem"] and sorted(lm.rigid) == ["mujoco/ball", "pybullet/ball"]
    assert lm.metadata["versions"]["numpy"] == np.__version__


def test_bad_input_raises_naming_the_field(run, tmp_path):
    """NaN, wrong shapes, non-unit quaternions, bad ranges, negative MCAP times: ValueError naming the field."""
    fem, rigid = run
    r = rigid["mujoco/ball"]
    badq = RigidTrajectory(r.times, r.com, r.quat * 1.1, r.lin_vel, r.ang_vel, r.name, r.source)
    with pytest.raises(ValueError, match=r"quat: quaternion norms"):
        write_rrd(tmp_path / "q.rrd", None, {"mujoco/ball": badq})
    ranges = Trajectory(fem.times, fem.positions, fem.velocities, fem.tets, fem.surface_faces, ["a"],
                        [(0, 10)], fem.vertex_masses)
    with pytest.raises(ValueError, match=r"body_vertex_ranges"):
        write_mcap(tmp_path / "r.mcap", ranges, None)
    diag = Trajectory(fem.times, fem.positions, fem.velocities, fem.tets, fem.surface_faces, fem.body_names,
                      fem.body_vertex_ranges, fem.vertex_masses, {"energy_J": np.full(fem.num_samples - 1, np.nan)})
    with pytest.raises(ValueError, match=r"diagnostics\['energy_J'\]: contains NaN"):
        write_rrd(tmp_path / "d.rrd", diag, None)
    neg = Trajectory(fem.times - 1.0, fem.positions, fem.velocities, fem.tets, fem.surface_faces, fem.body_names,
                     fem.body_vertex_ranges, fem.vertex_masses)
    with pytest.raises(ValueError, match=r"times: starts at -1"):
        write_mcap(tmp_path / "n.mcap", neg, None)
    with pytest.raises(ValueError, match=r"material_colors"):
        write_rrd(tmp_path / "c.rrd", fem, None, material_colors=np.zeros(5))
    with pytest.raises(ValueError, match=r"metadata\['score'\]: nan"):
        write_rrd(tmp_path / "m.rrd", fem, None, metadata={"score": float("nan")})
    with pytest.raises(ValueError, match=r"body_names: 'a/b' is not a valid name"):
        write_mcap(tmp_path / "b.mcap", Trajectory(fem.times, fem.positions, fem.velocities, fem.tets,
                                                   fem.surface_faces, ["a/b", "c"], fem.body_vertex_ranges,
                                                   fem.vertex_masses), None)
    w = McapWriter(tmp_path / "w.mcap")
    w.add_fem("fem", fem)
    with pytest.raises(ValueError, match=r"add_step: step 3"):
        w.add_step("fem", 3, 9.0, fem.positions[0], fem.velocities[0])
    w.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.mcap"]  # bad input opened no file


def test_infinite_diagnostic_round_trips(run, tmp_path):
    """+Inf diagnostics (e.g. no contact pair in range) are kept by both formats; JSON stays standard."""
    fem, _ = run
    d = dict(fem.diagnostics)
    d["min_distance_m"] = np.where(np.arange(fem.num_samples - 1) % 2 == 0, np.inf, 1e-3)
    t = Trajectory(fem.times, fem.positions, fem.velocities, fem.tets, fem.surface_faces, fem.body_names,
                   fem.body_vertex_ranges, fem.vertex_masses, d)
    for write, read in ((write_rrd, read_rrd), (write_mcap, read_mcap)):
        got = read(write(tmp_path / f"i.{'rrd' if write is write_rrd else 'mcap'}", t)).fem["fem"]
        assert np.array_equal(got.diagnostics["min_distance_m"], d["min_distance_m"])


def test_run_metadata_hash_and_versions(tmp_path):
    """run_metadata hashes the material file and lists installed versions without importing them."""
    f = tmp_path / "mat.npz"
    f.write_bytes(b"material field bytes")
    md = run_metadata(scene="ball", material_file=f, stage="demo")
    assert md["material_sha256"] == hashlib.sha256(b"material field bytes").hexdigest()
    assert md["scene"] == "ball" and md["stage"] == "demo"
    assert md["versions"]["numpy"] == np.__version__
    assert json.loads(json.dumps(md)) == md


def test_cli_replay_both_formats(run, written, tmp_path, capsys):
    """`rbadv replay` prints a summary for either format, renders a PNG and re-logs an MCAP file to rerun."""
    from rbadv.cli.main import main

    fem, rigid = run
    for path in (written["rrd"], written["mcap"]):
        png = tmp_path / f"{Path(path).suffix[1:]}.png"
        assert main(["replay", str(path), "--png", str(png)]) == 0
        out = capsys.readouterr().out
        assert f"{fem.num_samples} samples" in out and "body ball2" in out
        assert "rigid 'pybullet/ball'" in out and "newton_iterations: min" in out
        assert "scene=synthetic" in out
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    re = tmp_path / "re.rrd"
    assert main(["replay", str(written["mcap"]), "--rerun", str(re)]) == 0
    lc = read_rrd(re)
    assert_fem_equal(lc.fem["final"], fem, float32=True)
    assert_rigid_equal(lc.rigid, rigid)
    assert np.array_equal(lc.material_colors["final"], read_mcap(written["mcap"]).material_colors["final"])
    assert main(["replay", str(tmp_path / "missing.mcap")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("rbadv: ") and "is not a file" in err[0]
