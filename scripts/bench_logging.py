"""Time writing the rerun and MCAP logs of a ball-demo-sized run against the simulation time.

A synthetic trajectory the size of the ball demo (a tet ball of ~1,820 vertices, 1.5 s at
h = 0.01 s -> 151 samples, plus MuJoCo- and PyBullet-like rigid trajectories) is written
with ``write_rrd`` and ``write_mcap`` (one call each, finished trajectories) and with the
streaming writers (``add_step`` per sample). Overhead = log-writing time / simulation time,
where the simulation time is ``steps * --sim-s-per-step`` (default 0.5 s/step; plug in the
simulator's measured figure).

    .venv/bin/python scripts/bench_logging.py --json logs/bench_logging.json
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from rbadv.mesh.tetmesh import TetMesh, orient_tets
from rbadv.recording.trajectory import RigidTrajectory, Trajectory


def ball_mesh(target_vertices: int = 1820, radius: float = 0.1) -> TetMesh:
    """A tet ball near ``target_vertices`` vertices (TetGen with a volume bound ``a``)."""
    import tetgen
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    best = None
    for a in (1.2e-6, 1e-6, 9e-7, 8.5e-7, 8e-7, 7.5e-7, 7e-7):
        tg = tetgen.TetGen(np.asarray(ico.vertices, np.float64), np.asarray(ico.faces, np.int32))
        v, t = tg.tetrahedralize(switches=f"pq1.5a{a:g}Q")[:2]
        v = np.asarray(v, np.float64)
        m = TetMesh(v, orient_tets(v, np.asarray(t, np.int64)))
        if best is None or abs(len(m.vertices) - target_vertices) < abs(len(best.vertices) - target_vertices):
            best = m
    return best


def quat_axis_angle(axis, angles):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([np.cos(angles / 2)[:, None], np.sin(angles / 2)[:, None] * axis], 1)


def rotation(q):
    from rbadv.recording.schema import quat_to_matrix

    return np.stack([quat_to_matrix(x) for x in q])


def ball_run(mesh: TetMesh, *, duration: float = 1.5, h: float = 0.01, seed: int = 0):
    """A ball thrown along a parabola with a spin: FEM trajectory + two rigid ones."""
    rng = np.random.default_rng(seed)
    times = np.arange(int(round(duration / h)) + 1) * h
    x0 = mesh.vertices + [0.0, 0.0, 0.5]
    n = len(x0)
    masses = np.full(n, 1.0 / n)
    c0 = masses @ x0 / masses.sum()
    com = c0 + np.stack([1.0 * times, 0.2 * times, 3.0 * times - 4.905 * times**2], 1)
    q = quat_axis_angle([0.3, 1.0, 0.2], 6.0 * times)
    pos = np.einsum("sij,nj->sni", rotation(q), x0 - c0) + com[:, None]
    pos += rng.normal(scale=1e-4, size=pos.shape)  # "deformation"
    vel = np.gradient(pos, h, axis=0)
    s = len(times)
    diag = {"energy_J": rng.normal(size=s - 1), "newton_iterations": rng.integers(2, 12, s - 1),
            "min_distance_m": rng.uniform(1e-4, 1e-2, s - 1), "residual": rng.uniform(1e-10, 1e-8, s - 1),
            "moment_residual": rng.uniform(0, 1e-12, s - 1), "wall_s": rng.uniform(0.3, 0.6, s - 1)}
    fem = Trajectory(times, pos, vel, mesh.tets, mesh.faces, ["ball"], [(0, n)], masses, diag,
                     obstacles=[{"name": "ground", "kind": "plane", "normal": [0, 0, 1.0], "point": [0, 0, 0.0]}],
                     metadata={"scene": "ball", "stage": "demo"})
    rigid = {}
    for src in ("mujoco", "pybullet"):
        rigid[f"{src}/ball"] = RigidTrajectory(times, com + rng.normal(scale=1e-4, size=com.shape), q,
                                               np.gradient(com, h, axis=0), np.tile([0.0, 6.0, 0.0], (s, 1)),
                                               "ball", src)
    return fem, rigid


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON here")
    ap.add_argument("--sim-s-per-step", type=float, default=0.5,
                    help="simulation wall time per step [s] to compare against (default 0.5)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repetitions (median reported)")
    ap.add_argument("--vertices", type=int, default=1820, help="target vertex count of the ball")
    args = ap.parse_args(argv)
    if not args.sim_s_per_step > 0:
        raise SystemExit("--sim-s-per-step: must be > 0 s")
    if args.repeats < 1:
        raise SystemExit("--repeats: must be >= 1")

    from rbadv.recording.schema import run_metadata
    from rbadv.recording.mcap_log import McapWriter, write_mcap
    from rbadv.recording.rrd import RrdWriter, write_rrd

    mesh = ball_mesh(args.vertices)
    fem, rigid = ball_run(mesh)
    steps = fem.num_samples - 1
    log_e = np.log10(np.random.default_rng(1).uniform(1e5, 1e7, len(mesh.tets)))
    meta = run_metadata(scene="ball", stage="demo")

    def one_shot_rrd(d):
        return write_rrd(d / "run.rrd", {"fem": fem}, rigid, material_colors=log_e, metadata=meta)

    def one_shot_mcap(d):
        return write_mcap(d / "run.mcap", {"fem": fem}, rigid, material_colors=log_e, metadata=meta)

    def streamed(cls, name):
        def go(d):
            first = Trajectory(fem.times[:1], fem.positions[:1], fem.velocities[:1], fem.tets, fem.surface_faces,
                               fem.body_names, fem.body_vertex_ranges, fem.vertex_masses, {}, fem.obstacles,
                               fem.metadata)
            with cls(d / name, metadata=meta) as w:
                w.add_fem("fem", first, material_colors=log_e)
                for key, r in rigid.items():
                    w.add_rigid(key, RigidTrajectory(r.times[:1], r.com[:1], r.quat[:1], r.lin_vel[:1],
                                                     r.ang_vel[:1], r.name, r.source))
                for k in range(1, fem.num_samples):
                    w.add_step("fem", k, fem.times[k], fem.positions[k], fem.velocities[k],
                               {n: v[k - 1] for n, v in fem.diagnostics.items()})
                    for key, r in rigid.items():
                        w.add_rigid_step(key, k, r.times[k], r.com[k], r.quat[k], r.lin_vel[k], r.ang_vel[k])
            return w.final
        return go

    cases = {"write_rrd": one_shot_rrd, "write_mcap": one_shot_mcap,
             "RrdWriter_stream": streamed(RrdWriter, "stream.rrd"),
             "McapWriter_stream": streamed(McapWriter, "stream.mcap")}
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for name, fn in cases.items():
            t0 = time.perf_counter()
            path = fn(d)  # first call: includes imports (rerun, pyarrow, mcap, matplotlib)
            first = time.perf_counter() - t0
            ts = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                fn(d)
                ts.append(time.perf_counter() - t0)
            results[name] = {"first_call_s": first, "median_s": statistics.median(ts), "runs_s": ts,
                             "bytes": Path(path).stat().st_size}
    sim_s = steps * args.sim_s_per_step
    one_shot = results["write_rrd"]["median_s"] + results["write_mcap"]["median_s"]
    streamed_s = results["RrdWriter_stream"]["median_s"] + results["McapWriter_stream"]["median_s"]
    first_calls = results["write_rrd"]["first_call_s"] + results["write_mcap"]["first_call_s"]
    out = {
        "vertices": int(len(mesh.vertices)), "tets": int(len(mesh.tets)), "surface_faces": int(len(mesh.faces)),
        "samples": fem.num_samples, "steps": steps, "rigid_trajectories": len(rigid),
        "sim_s_per_step": args.sim_s_per_step, "sim_s": sim_s, "cases": results,
        "overhead_fraction_one_shot": one_shot / sim_s,
        "overhead_fraction_one_shot_first_call": first_calls / sim_s,
        "overhead_fraction_streamed": streamed_s / sim_s,
        "target_fraction": 0.05,
    }
    print(f"ball: {out['vertices']} vertices, {out['tets']} tets, {out['samples']} samples; "
          f"simulation {sim_s:.1f} s at {args.sim_s_per_step} s/step")
    for name, r in results.items():
        print(f"  {name:18s} median {r['median_s'] * 1e3:8.1f} ms  first {r['first_call_s'] * 1e3:8.1f} ms  "
              f"{r['bytes'] / 1e6:6.2f} MB")
    print(f"overhead: one-shot {100 * out['overhead_fraction_one_shot']:.2f} % "
          f"(first call in a process {100 * out['overhead_fraction_one_shot_first_call']:.2f} %), "
          f"streamed {100 * out['overhead_fraction_streamed']:.2f} % (target <= 5 %)")
    if args.json:
        p = Path(args.json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(out, indent=2))
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
