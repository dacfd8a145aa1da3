"""The accuracy presets' trade, per scene (issue 34, item 6): wall time against the error from `fine`.

    python scripts/bench_accuracy.py --scenes ball,star,bunny,cubes,bat --size small \
        --json docs/measurements/bench_accuracy.json

Each scene's construct stage (the stage an attack differentiates), reference material, at each
preset of ``rbadv.scene.accuracy`` (``--accuracy`` on every command), through the impact
benchmark's reading (``rbadv.bench.impacts.run_stage``): wall time, internal steps, rejected
steps, Newton iterations, and against ``fine``: the first impact's restitution, the final centre
of mass (relative to the body's size) and the direction of the final velocity. One run at a time.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
ORDER = ("fine", "default", "draft")


def _angle_deg(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b))))


def measure(scene_name: str, size: str) -> dict:
    from rbadv.bench.impacts import MEASURED, run_stage
    from rbadv.scene import load_scene
    from rbadv.scene.accuracy import with_accuracy
    from rbadv.scene.build import template_mesh

    base = load_scene(scene_name)
    body = MEASURED.get(base.name, base.attacked_template)
    size_m = float(np.linalg.norm(np.ptp(template_mesh(base, body, size).vertices, axis=0)))
    rows = {}
    for preset in ORDER:
        sc = with_accuracy(base, preset)
        st = sc.construct
        rows[preset] = run_stage(sc, size, "reference", {})
        rows[preset].update(step_tol=st.step_tol if st.step_tol is not None else sc.step_tol,
                            newton_tol=st.newton_tol if st.newton_tol is not None else sc.newton_tol)
    fine = rows["fine"]
    for preset, r in rows.items():
        if "failed" in r or "failed" in fine:
            continue
        r["error_vs_fine"] = dict(
            restitution=abs(r["restitution"] - fine["restitution"]),
            final_com_m=float(np.linalg.norm(np.subtract(r["final_com"], fine["final_com"]))),
            final_com_rel_size=float(np.linalg.norm(np.subtract(r["final_com"], fine["final_com"]))) / size_m,
            direction_deg=_angle_deg(r["final_velocity"], fine["final_velocity"]))
    return dict(scene=scene_name, size=size, body=body, body_diagonal_m=size_m, presets=rows)


def plot(result: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for i, s in enumerate(result["scenes"]):
        for ax, key, label in ((axes[0], "final_com_rel_size", "final com error / body diagonal"),
                               (axes[1], "direction_deg", "final velocity direction error [deg]")):
            pts = [(s["presets"][p]["wall_s"], s["presets"][p]["error_vs_fine"][key], p) for p in ("draft", "default")
                   if "error_vs_fine" in s["presets"][p]]
            if not pts:
                continue
            ax.plot([p[0] for p in pts], [max(p[1], 1e-12) for p in pts], "o-", color=f"C{i}", label=s["scene"])
            for w, e, p in pts:
                ax.annotate(p, (w, max(e, 1e-12)), fontsize=7)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("wall time [s] (construct, small)")
            ax.set_ylabel(label)
    axes[0].legend()
    fig.suptitle("accuracy presets against fine")
    fig.tight_layout()
    fig.savefig(png, dpi=110)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="ball,star,bunny,cubes,bat")
    ap.add_argument("--size", default="small", choices=("small", "full"))
    ap.add_argument("--json", type=Path, default=ROOT / "logs" / "bench_accuracy.json")
    args = ap.parse_args(argv)
    from rbadv.bench.harness import write_json_and_png

    scenes = [s.strip() for s in args.scenes.split(",") if s.strip()]
    out = []
    for name in tqdm(scenes, desc="scenes", file=sys.stderr):
        out.append(measure(name, args.size))
        for p in ORDER:
            r = out[-1]["presets"][p]
            err = r.get("error_vs_fine", {})
            print(f"{name:6s} {p:8s} {r.get('wall_s', float('nan')):7.2f} s  e {r.get('restitution', float('nan')):.4f}"
                  f"  com {err.get('final_com_m', float('nan')):.2e} m  dir {err.get('direction_deg', float('nan')):.3f} deg"
                  f"  steps {r.get('internal_steps')} rejected {r.get('rejected')} newton {r.get('newton_iterations')}",
                  file=sys.stderr, flush=True)
    result = dict(command=f"python scripts/bench_accuracy.py --scenes {args.scenes} --size {args.size} --json {args.json}",
                  scenes=out)
    write_json_and_png(args.json, result, plot)
    print(json.dumps(dict(json=str(args.json))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
