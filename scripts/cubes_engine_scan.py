"""Which rigid-engine contact settings keep the cubes' stack standing (the scene's calibration note).

Runs the cubes ``demo`` (reference cubes, small meshes) in MuJoCo and PyBullet over the range the
calibration searches (``rbadv.evaluation.knob_params``: MuJoCo damping ratio 0-2, PyBullet
restitution 1-0; PyBullet also with erp = 0.2) and prints and writes
``logs/cubes_engine_scan.json``: per setting the outcome, the top cube's final tilt and the
striker's highest point after the strike.

    python scripts/cubes_engine_scan.py [--scene cubes] [--size small]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="cubes")
    ap.add_argument("--size", choices=("small", "full"), default="small")
    ap.add_argument("--out", type=Path, default=Path("logs/cubes_engine_scan.json"))
    args = ap.parse_args(argv)
    from rbadv.evaluation import knob_params
    from rbadv.evaluation.runs import simulate_rigid
    from rbadv.rigid.from_scene import rigid_scene_from_stage
    from rbadv.scene import load_scene
    from rbadv.scene.build import build_stage
    from rbadv.scene.outcome import evaluate_outcome

    sc = load_scene(args.scene)
    sm = build_stage(sc, "demo", size=args.size)
    rs = rigid_scene_from_stage(sm, "reference")
    strike = int(0.15 / (rs.sample_times[1] - rs.sample_times[0]))
    rows = []
    for engine in ("mujoco", "pybullet"):
        for x in (0.0, 0.2, 0.4, 0.6, 0.8, 0.9, 1.0):
            for extra in ([{}] if engine == "mujoco" else [{}, {"erp": 0.2}]):
                p = dataclasses.replace(knob_params(engine, x), **extra)
                out, wall = simulate_rigid(engine, rs, p)
                oc = evaluate_outcome(sc.outcome, out)
                knob = "damping" if engine == "mujoco" else "restitution"
                row = dict(engine=engine, knob=knob, value=float(getattr(p, knob)), x=x, extra=extra,
                           outcome=oc["label"], top_tilt_deg=oc["tilt_deg"],
                           striker_max_z_after_strike_m=float(out["striker"].com[strike:, 2].max()))
                rows.append(row)
                print(f"{engine:9s} {knob} = {row['value']:10.4g} {str(extra):14s} {oc['label']:15s}"
                      f" tilt {oc['tilt_deg']:6.1f} deg  striker up to {row['striker_max_z_after_strike_m']:.3f} m")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(dict(scene=args.scene, size=args.size, rows=rows), indent=1))
    print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
