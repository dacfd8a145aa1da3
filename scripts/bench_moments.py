"""Benchmark the exact moment projection on a ~40,000-tet ball (target: <= 50 ms).

    python scripts/bench_moments.py [--tets 40000] [--repeats 7] [--json PATH]

Builds a sphere of radius 0.121 m tetrahedralised by TetGen to about ``--tets`` tets, a uniform
reference (rho = 2500 kg/m^3), and times, for random fields inside the paper's bounds (with and
without occupancy): ``project_moments`` on the per-tet mass alone and ``project_material_field``
(mass projection + rho/alpha split + checks; also with A and V passed in, as an attack loop
would). Prints medians of back-to-back runs, the dual Newton
iterations and the largest relative moment error; ``--json`` writes the same figures.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from rbadv.field.material_field import MaterialBounds, MaterialField
from rbadv.mesh.tetmesh import TetMesh
from rbadv.moments.matrix import body_size, moment_matrix
from rbadv.moments.projection import mass_bounds, project_material_field, project_moments


def sphere_mesh(target_tets: int, radius: float = 0.121) -> TetMesh:
    """A TetGen ball of about ``target_tets`` tets (``rbadv.mesh.tetgen.tetrahedralize``)."""
    import trimesh

    from rbadv.mesh.tetgen import tetrahedralize

    s = trimesh.creation.icosphere(4, radius=radius)
    vol = 4.0 / 3.0 * np.pi * radius**3
    return tetrahedralize(s.vertices, s.faces, max_volume=1.9 * vol / target_tets)


def _time(fn, repeats: int) -> tuple[list[float], object]:
    out, times = None, []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return times, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tets", type=int, default=40000, help="target number of tets (about)")
    ap.add_argument("--repeats", type=int, default=7, help="timed runs per case (median reported)")
    ap.add_argument("--seeds", type=int, default=3, help="random fields per case")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = ap.parse_args(argv)

    mesh = sphere_mesh(args.tets)
    V = mesh.volumes
    A = moment_matrix(mesh.vertices, mesh.tets)
    m_ref = A @ (2500.0 * V)
    L = body_size(mesh.vertices)
    t_matrix, _ = _time(lambda: moment_matrix(mesh.vertices, mesh.tets), args.repeats)
    print(f"mesh: {mesh.num_vertices} vertices, {mesh.num_tets} tets; moment_matrix {1e3 * statistics.median(t_matrix):.1f} ms")
    results = {"num_tets": mesh.num_tets, "num_vertices": mesh.num_vertices,
               "moment_matrix_ms": 1e3 * statistics.median(t_matrix), "cases": [],
               "python": platform.python_version(), "machine": platform.machine()}
    for optimise_alpha in (True, False):
        b = MaterialBounds(optimise_alpha=optimise_alpha)
        lo, hi = mass_bounds(V, b)
        for seed in range(args.seeds):
            f = MaterialField.random(mesh.num_tets, b, seed)
            w0 = f.per_tet_mass(V)
            t_w, proj = _time(lambda: project_moments(w0, A, m_ref, lo, hi, length=L), args.repeats)
            t_f, (out, pf) = _time(lambda: project_material_field(f, mesh.vertices, mesh.tets, b, m_ref), args.repeats)
            t_c, _ = _time(lambda: project_material_field(f, mesh.vertices, mesh.tets, b, m_ref, A=A, volumes=V),
                           args.repeats)
            case = {"optimise_alpha": optimise_alpha, "seed": seed,
                    "project_moments_ms": 1e3 * statistics.median(t_w),
                    "project_material_field_ms": 1e3 * statistics.median(t_f),
                    "project_material_field_cached_ms": 1e3 * statistics.median(t_c),
                    "iterations": proj.iterations, "num_free": proj.num_free,
                    "max_relative_error": pf.max_relative_error}
            results["cases"].append(case)
            print(f"alpha {'optimised' if optimise_alpha else 'fixed    '} seed {seed}:"
                  f" project_moments {case['project_moments_ms']:6.1f} ms ({proj.iterations} Newton its,"
                  f" {proj.num_free} free tets), project_material_field {case['project_material_field_ms']:6.1f} ms"
                  f" ({case['project_material_field_cached_ms']:.1f} ms with A, V cached),"
                  f" max rel. error {case['max_relative_error']:.2e}")
    worst = max(c["project_moments_ms"] for c in results["cases"])
    results["worst_project_moments_ms"] = worst
    results["worst_max_relative_error"] = max(c["max_relative_error"] for c in results["cases"])
    results["target_ms"] = 50.0
    print(f"worst median project_moments: {worst:.1f} ms (target <= 50 ms);"
          f" worst max relative error {results['worst_max_relative_error']:.2e} (target <= 1e-12)")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
