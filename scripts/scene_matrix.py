"""Run every paper scene's stages with the reference and the stiff material (issue 3's table).

For each scene × stage (construct, demo) × material (reference, stiff) this runs
``rbadv.cli.simulate.run_stage`` (the code behind ``rbadv simulate``) and collects
steps, Newton iterations, wall time, min distance, min det F, outcome and error into
``logs/scene_matrix/scene_matrix_<size>.json`` (rewritten after every run, so a cut run
keeps what it did) and prints a table. Each run's own folder (report.json, trajectory.npz,
com_path.png) is ``logs/scene_matrix/<scene>-<stage>-<material>-<size>/``.

    python scripts/scene_matrix.py --size small [--scenes ball,star] [--stages demo]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=("small", "full"), default="small")
    ap.add_argument("--scenes", default="ball,star,bunny,cubes,bat")
    ap.add_argument("--stages", default="construct,demo")
    ap.add_argument("--materials", default="reference,stiff")
    ap.add_argument("--out", type=Path, default=Path("logs/scene_matrix"))
    ap.add_argument("--logs", action="store_true", help="also write .rrd/.mcap per run")
    args = ap.parse_args(argv)
    from rbadv.cli.simulate import run_stage

    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"scene_matrix_{args.size}.json"
    table = json.loads(path.read_text()) if path.exists() else {}
    for scene in [s for s in args.scenes.split(",") if s]:
        for stage in [s for s in args.stages.split(",") if s]:
            for mat in [m for m in args.materials.split(",") if m]:
                key = f"{scene}/{stage}/{mat}"
                print(f"[scene matrix] {key} ({args.size}) ...", file=sys.stderr)
                rep = run_stage(scene, stage, mat, size=args.size, out=args.out / f"{scene}-{stage}-{mat}-{args.size}",
                                logs=args.logs, progress=True)
                oc = rep["outcome"]
                table[key] = dict(scene=scene, stage=stage, material=mat, size=args.size, tets=rep["tets"],
                                  steps=rep["steps"], steps_planned=rep["steps_planned"],
                                  newton_iterations=rep["newton_iterations"], wall_s=rep["wall_s"],
                                  min_distance_m=rep["min_distance_m"], min_det_F=rep["min_det_F"],
                                  outcome=None if oc is None else {k: v for k, v in oc.items() if k != "rule"},
                                  error=rep["error"])
                path.write_text(json.dumps(table, indent=1))
    print(f"{'run':32s}{'tets':>7s}{'steps':>7s}{'newton':>8s}{'wall s':>9s}{'min dist m':>12s}{'min detF':>10s}  outcome")
    for key, r in table.items():
        oc = r["outcome"]
        label = r["error"][:50] if r["error"] else ("-" if oc is None else oc.get("label", ""))
        print(f"{key:32s}{r['tets']:7d}{r['steps']:7d}{r['newton_iterations']:8d}{r['wall_s']:9.1f}"
              f"{r['min_distance_m'] if r['min_distance_m'] is not None else float('nan'):12.2e}"
              f"{r['min_det_F'] if r['min_det_F'] is not None else float('nan'):10.5f}  {label}")
    print(f"wrote {path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
