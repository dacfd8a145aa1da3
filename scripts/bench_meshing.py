"""Users' surfaces meshed to the size asked (issue 35): time, peak memory and what coarsening changed.

    python scripts/bench_meshing.py --models DIR --json logs/bench_meshing.json

``DIR`` holds public test models from https://github.com/alecjacobson/common-3d-test-models
(data/stanford-bunny.obj: the Stanford scan with holes, 69k faces, metres; data/spot.obj: a closed,
textured 5.9k-face cow; data/fandisk.obj: a CAD part with sharp edges). A missing file skips its
cases. Generated here: the bunny in millimetres, and a 1.3M-face sphere.

Each case runs in its own process (its peak RSS is the case's). Also written: the two coarsening
methods compared at equal face counts on the bunny and spot (quadric decimation alone, and the
isotropic remesher rbadv uses), each surface tetrahedralised and checked against the quality bound.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASES = [
    # (name, file, generator parameters, note)
    ("bunny scan -> 4000", "stanford-bunny.obj", dict(target_tets=4000, repair=True, max_hausdorff=0.1), "open scan, 69k faces"),
    ("bunny scan -> 1200", "stanford-bunny.obj", dict(target_tets=1200, repair=True, max_hausdorff=0.2), "open scan, 69k faces"),
    ("bunny scan -> 1200, default bound", "stanford-bunny.obj", dict(target_tets=1200, repair=True), "refused: the bound"),
    ("spot -> 1200", "spot.obj", dict(target_tets=1200, max_hausdorff=0.1), "closed, textured, 5.9k faces"),
    ("fandisk -> 3000", "fandisk.obj", dict(target_tets=3000, repair=True, max_hausdorff=0.05), "CAD, sharp edges"),
    ("bunny scan in mm -> 4000", "bunny_mm.obj", dict(target_tets=4000, repair=True, units="mm", max_hausdorff=0.1),
     "the scan's coordinates x 1000"),
    ("sphere 1.3M faces -> 4000", "sphere_1m.ply", dict(target_tets=4000), "generated, closed"),
]


def _run_case(args, queue):
    name, path, params = args
    from rbadv.mesh.generators.from_file import from_surface_file

    t0 = time.perf_counter()
    try:
        mesh = from_surface_file(path, **params)
        rec = mesh.metadata["surface"]
        out = dict(ok=True, tets=mesh.num_tets, size_m=rec["size_m"], change=rec["change"],
                   coarsening={k: v for k, v in rec.get("coarsening", {}).items() if k != "tries"},
                   tries=len(rec.get("coarsening", {}).get("tries", [])))
    except (ValueError, RuntimeError) as exc:
        out = dict(ok=False, error=str(exc))
    out.update(seconds=time.perf_counter() - t0,
               peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    queue.put(out)


def run_case(name, path, params):
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_run_case, args=((name, str(path), params), q))
    p.start()
    out = q.get()
    p.join()
    return out


def compare_methods(models: Path) -> list[dict]:
    """Quadric decimation alone against isotropic remeshing at equal face counts."""
    import fast_simplification

    from rbadv.mesh.coarsen import closed_and_clean, diagonal, hausdorff, remesh
    from rbadv.mesh.io import load_surface
    from rbadv.mesh.quality import DEFAULT_BOUND, tet_quality
    from rbadv.mesh.tetgen import surface_volume, tetrahedralize_bounded

    rows = []
    for fname, repair in (("stanford-bunny.obj", True), ("spot.obj", False)):
        if not (models / fname).is_file():
            continue
        v, f, _ = load_surface(models / fname, repair=repair)
        diag, vol = diagonal(v), surface_volume(v, f)
        area = float(0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())
        for faces in (300, 600, 1200, 2400):
            edge = float(np.sqrt(4 * area / (np.sqrt(3) * faces)))
            t0 = time.perf_counter()
            vq, fq = fast_simplification.simplify(v, f.astype(np.int32), target_count=faces)
            tq = time.perf_counter() - t0
            t0 = time.perf_counter()
            vi, fi = remesh(v, f, edge, feature_angle=180.0)
            ti = time.perf_counter() - t0
            for method, (vv, ff), secs in (("quadric", (vq, np.asarray(fq, np.int64)), tq), ("isotropic", (vi, fi), ti)):
                row = dict(model=fname, method=method, faces_asked=faces, faces=int(len(ff)), seconds=secs,
                           hausdorff_rel=hausdorff(v, f, vv, ff) / diag,
                           volume_change=(abs(surface_volume(vv, ff)) - abs(vol)) / abs(vol),
                           clean=bool(closed_and_clean(vv, ff)))
                if row["clean"]:
                    m = tetrahedralize_bounded(vv, ff, None)
                    q = tet_quality(m)
                    row.update(tets=int(m.num_tets), min_radius_ratio=float(q.min()),
                               poor_fraction=float((q < DEFAULT_BOUND.sliver_threshold).mean()),
                               meets_bound=bool(q.min() >= DEFAULT_BOUND.min_quality and
                                                (q < DEFAULT_BOUND.sliver_threshold).mean() <= DEFAULT_BOUND.max_poor_fraction))
                rows.append(row)
                print(f"  {fname} {method:9s} {row['faces']:5d} faces: H {100 * row['hausdorff_rel']:.2f}%,"
                      f" tets {row.get('tets')}, meets bound {row.get('meets_bound')}", flush=True)
    return rows


def plot(result: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, model in zip(axes, ("stanford-bunny.obj", "spot.obj")):
        for method, marker in (("quadric", "o"), ("isotropic", "s")):
            rows = [r for r in result["methods"] if r["model"] == model and r["method"] == method and "tets" in r]
            for r in rows:
                ax.scatter(r["tets"], 100 * r["hausdorff_rel"], marker=marker,
                           facecolors="C0" if method == "quadric" else "C1",
                           edgecolors="k" if r["meets_bound"] else "r", linewidths=1.5)
            ax.plot([r["tets"] for r in rows], [100 * r["hausdorff_rel"] for r in rows], marker, ls="-",
                    color="C0" if method == "quadric" else "C1", label=method, mfc="none")
        for c in result["cases"]:
            if c["file"] == model and c["ok"]:
                ax.scatter(c["tets"], 100 * c["change"]["hausdorff_rel"], marker="*", s=150, color="C2", zorder=5)
        ax.set_xscale("log")
        ax.set_xlabel("tets (TetGen, no volume bound; star: rbadv's meshes)")
        ax.set_ylabel("Hausdorff distance [% of diagonal]")
        ax.set_title(f"{model}: red edge = fails the quality bound")
        ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", type=Path, required=True, help="folder with the public test models")
    ap.add_argument("--json", type=Path, default=ROOT / "logs" / "bench_meshing.json")
    ap.add_argument("--skip-methods", action="store_true", help="only the cases")
    args = ap.parse_args(argv)
    import trimesh

    work = ROOT / "logs" / "bench_meshing_inputs"
    work.mkdir(parents=True, exist_ok=True)
    if (args.models / "stanford-bunny.obj").is_file() and not (work / "bunny_mm.obj").is_file():
        tm = trimesh.load(args.models / "stanford-bunny.obj", force="mesh", process=False)
        trimesh.Trimesh(np.asarray(tm.vertices) * 1000.0, tm.faces, process=False).export(work / "bunny_mm.obj")
    if not (work / "sphere_1m.ply").is_file():
        trimesh.creation.icosphere(subdivisions=8, radius=0.1).export(work / "sphere_1m.ply")
    cases = []
    for name, fname, params, note in CASES:
        path = args.models / fname if (args.models / fname).is_file() else work / fname
        if not path.is_file():
            print(f"{name}: {fname} not found, skipped", flush=True)
            continue
        out = run_case(name, path, params)
        out.update(case=name, file=fname, params=params, note=note)
        cases.append(out)
        what = (f"{out['tets']} tets, Hausdorff {100 * out['change']['hausdorff_rel']:.2f}%" if out["ok"]
                else f"refused: {out['error']}")
        print(f"{name}: {out['seconds']:.1f} s, {out['peak_rss_mb']:.0f} MB: {what}", flush=True)
    result = dict(command="python scripts/bench_meshing.py --models DIR --json " + str(args.json),
                  models_source="github.com/alecjacobson/common-3d-test-models @ 8a4f8642acaf43f9cd7b67858a1502e1055ef202",
                  cases=cases, methods=[] if args.skip_methods else compare_methods(args.models))
    from rbadv.bench.harness import write_json_and_png

    write_json_and_png(args.json, result, plot)
    print(json.dumps(dict(json=str(args.json)), indent=None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
