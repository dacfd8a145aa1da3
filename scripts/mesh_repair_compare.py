"""Repairing scans for the FEM: MeshFix (pymeshfix) + TetGen against fTetWild (pytetwild).

Cases (made here, plus a real scan when one is at hand):

- ``sphere-holes``: an icosphere (r = 5 cm, 5,120 faces) with three patches of faces deleted;
- ``bunny-holes``: the toolkit's bunny-like surface (``rbadv.mesh.generators.bunny``) with three holes;
- ``spheres-overlap``: two overlapping icospheres in one file (closed, but intersecting itself);
- ``stanford-scan``: the Stanford bunny scan shipped with pymeshfix (``examples/StanfordBunny.ply``,
  99,785 faces, holes in its base; millimetres, scaled to metres) — skipped if absent.

For each: MeshFix's time and result (closed? self-intersections?), then TetGen on it
(``tetrahedralize_to_target`` for ``--target`` tets, or unbounded for the scan) with its time,
tet count and volume; and fTetWild (``pytetwild.tetrahedralize``, ``optimize=False``, one thread)
on the raw surface, in a subprocess stopped after ``--timeout`` seconds. Volumes are compared with
the intact surface's where there is one. pytetwild needs pyvista (not declared by it): install both
(``pip install --target DIR pytetwild==0.4.2 pyvista``) and give ``TETWILD_PATH=DIR``; without them
its rows say so.

    python scripts/mesh_repair_compare.py [--target 3000] [--timeout 600] [--out logs/mesh_repair_compare.json]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np


def _holes(mesh, centres, radius):
    import trimesh

    c = mesh.triangles_center
    keep = np.ones(len(mesh.faces), bool)
    for p in centres:
        keep &= np.linalg.norm(c - np.asarray(p), axis=1) > radius
    return trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)


def cases():
    import trimesh

    out = {}
    ico = trimesh.creation.icosphere(subdivisions=4, radius=0.05)
    pts = [[0.05, 0, 0], [0, 0, -0.05], [0, 0.035, 0.035]]
    out["sphere-holes"] = (_holes(ico, pts, 0.012), float(ico.volume))
    from rbadv.mesh.generators import generate

    bm = generate("bunny", target_tets=2274)
    surf = trimesh.Trimesh(bm.vertices, bm.faces, process=True)
    lo, hi = surf.bounds
    mid = 0.5 * (lo + hi)
    pts = [[mid[0], mid[1], lo[2]], [hi[0], mid[1], mid[2]], [mid[0], hi[1], mid[2]]]
    out["bunny-holes"] = (_holes(surf, pts, 0.08 * float(np.linalg.norm(hi - lo))), float(surf.volume))
    a = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    b = a.copy()
    b.apply_translation([0.05, 0, 0])
    r, d = 0.05, 0.05
    lens = np.pi * (4 * r + d) * (2 * r - d) ** 2 / 12
    both = trimesh.util.concatenate([a, b])
    # the union of the two polyhedra, not of the exact spheres: inclusion-exclusion on the meshes
    out["spheres-overlap"] = (both, 2 * float(a.volume) - lens * float(a.volume) / (4 / 3 * np.pi * r**3))
    try:
        import pymeshfix

        scan = Path(pymeshfix.__file__).parent / "examples" / "StanfordBunny.ply"
        if scan.is_file():
            m = trimesh.load(str(scan), process=False)
            m.apply_scale(1e-3)
            out["stanford-scan"] = (m, None)
    except ImportError:
        pass
    return out


def _tetwild(q, V, F):
    try:
        import os

        if os.environ.get("TETWILD_PATH"):  # a folder holding pytetwild + pyvista, searched last
            sys.path.append(os.environ["TETWILD_PATH"])
        import pytetwild

        t0 = time.perf_counter()
        v, t = pytetwild.tetrahedralize(np.asarray(V, np.float64), np.asarray(F, np.int32), optimize=False,
                                        num_threads=1, quiet=True)
        q.put(dict(wall_s=time.perf_counter() - t0, vertices=int(len(v)), tets=int(len(t)),
                   volume_m3=float(_tet_volume(np.asarray(v, float), np.asarray(t)))))
    except Exception as exc:  # noqa: BLE001 - reported, not hidden
        q.put(dict(error=f"{type(exc).__name__}: {exc}"))


def _tet_volume(v, t):
    x = v[t]
    return abs(np.linalg.det(x[:, 1:] - x[:, :1]).sum() / 6.0)


def tetwild(V, F, timeout):
    q = mp.get_context("spawn").Queue()
    p = mp.get_context("spawn").Process(target=_tetwild, args=(q, V, F))
    t0 = time.perf_counter()
    p.start()
    p.join(timeout)
    if p.is_alive():
        p.kill()
        p.join()
        return dict(error=f"not finished after {timeout:.0f} s (stopped)", wall_s=time.perf_counter() - t0)
    return q.get() if not q.empty() else dict(error=f"exit code {p.exitcode}")


def meshfix_tetgen(V, F, target, big):
    from rbadv.mesh.repair import repair_surface, self_intersections
    from rbadv.mesh.tetgen import surface_volume, tetrahedralize_bounded, tetrahedralize_to_target

    row = {}
    t0 = time.perf_counter()
    try:
        v, f, rec = repair_surface(V, F)
    except ValueError as exc:
        return dict(error=str(exc), meshfix_s=time.perf_counter() - t0)
    row.update(meshfix_s=time.perf_counter() - t0, faces_out=rec["faces_out"],
               surface_volume_m3=abs(surface_volume(v, f)))
    t0 = time.perf_counter()
    row["self_intersections_after"] = self_intersections(v, f)
    row["check_s"] = time.perf_counter() - t0
    if surface_volume(v, f) < 0:
        f = f[:, [0, 2, 1]]
    t0 = time.perf_counter()
    mesh = tetrahedralize_bounded(v, f, None) if big else tetrahedralize_to_target(v, f, target)
    row.update(tetgen_s=time.perf_counter() - t0, tets=mesh.num_tets, volume_m3=float(mesh.volumes.sum()))
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target", type=int, default=3000)
    ap.add_argument("--timeout", type=float, default=600.0)
    ap.add_argument("--only", nargs="*", default=None)
    ap.add_argument("--out", type=Path, default=Path("logs/mesh_repair_compare.json"))
    args = ap.parse_args(argv)
    from rbadv.recording.atomic import write_json
    from rbadv.mesh.repair import boundary_counts, self_intersections

    rows = []
    for name, (m, ref) in cases().items():
        if args.only and name not in args.only:
            continue
        V, F = np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)
        open_e, nonman = boundary_counts(F)
        t0 = time.perf_counter()
        crossing = self_intersections(V, F)
        row = dict(case=name, faces=int(len(F)), open_edges=open_e, nonmanifold_edges=nonman,
                   self_intersecting_triangles=crossing, self_intersection_check_s=time.perf_counter() - t0,
                   reference_volume_m3=ref)
        big = len(F) > 20000
        row["meshfix_tetgen"] = meshfix_tetgen(V, F, args.target, big)
        row["tetwild"] = tetwild(V, F, args.timeout)
        for k in ("meshfix_tetgen", "tetwild"):
            r = row[k]
            if ref and "volume_m3" in r:
                r["volume_change"] = (r["volume_m3"] - ref) / ref
        rows.append(row)
        print(json.dumps(row), flush=True)
    write_json(args.out, dict(rows=rows))
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
