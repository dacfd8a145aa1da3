"""Contact windows on the demo stages: wall time and trajectory change against the full FEM.

For each scene's demo stage (reference material) runs the FEM with and without
``SimOptions.contact_window`` and reports wall time, Newton iterations, the steps the window
took rigidly and the largest centre-of-mass and surface-vertex distance between the two runs
at common samples. Writes ``logs/contact_window/contact_window_<size>.json`` and a PNG of the
com difference over time.

    python scripts/contact_window_demo.py --size small --scenes star,ball,bunny
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def run(scene_name: str, size: str, window: bool):
    from rbadv.scene import load_scene
    from rbadv.scene.build import build_stage

    sc = load_scene(scene_name)
    sm = build_stage(sc, "demo", size=size, options=dict(contact_window=window))
    sim = sm.simulator("reference")
    t0 = time.perf_counter()
    tr = sim.rollout(sm.steps, progress=True)
    wall = time.perf_counter() - t0
    it = tr.diagnostics["newton_iterations"]
    return tr, wall, int(np.nansum(it)), int(np.sum(it == 0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="small", choices=("small", "full"))
    ap.add_argument("--scenes", default="star,ball,bunny")
    ap.add_argument("--out", default=str(REPO / "logs" / "contact_window"))
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows, curves = {}, {}
    for name in [s for s in a.scenes.split(",") if s]:
        full, w0, it0, _ = run(name, a.size, False)
        win, w1, it1, rigid = run(name, a.size, True)
        n = min(full.num_samples, win.num_samples)
        dx = np.linalg.norm(full.positions[:n] - win.positions[:n], axis=2)  # (S, V)
        com = np.max(np.stack([np.linalg.norm(full.centre_of_mass(b)[:n] - win.centre_of_mass(b)[:n], axis=1)
                               for b in range(len(full.body_names))]), axis=0)
        rows[name] = dict(steps=n - 1, wall_s_full=w0, wall_s_window=w1, speedup=w0 / w1 if w1 > 0 else None,
                          newton_full=it0, newton_window=it1, rigid_steps=rigid,
                          max_com_difference_m=float(com.max()), max_vertex_difference_m=float(dx.max()),
                          final_com_difference_m=float(com[-1]))
        curves[name] = (full.times[:n], com)
        print(f"{name:6s} steps {n - 1:4d}  full {w0:7.1f} s  window {w1:7.1f} s  ({w0 / max(w1, 1e-9):.2f}x, "
              f"{rigid} rigid steps)  max com diff {com.max():.3e} m  max vertex diff {dx.max():.3e} m", flush=True)
    path = out / f"contact_window_{a.size}.json"
    path.write_text(json.dumps(dict(size=a.size, stage="demo", material="reference", runs=rows), indent=2))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for name, (t, c) in curves.items():
        ax.semilogy(t, np.maximum(c, 1e-16), label=name)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|com(window) - com(full FEM)| [m]")
    ax.set_title(f"contact windows on the demo stages ({a.size})")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / f"contact_window_{a.size}.png", dpi=120)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
