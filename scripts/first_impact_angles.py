"""The stiff FEM against the rigid engines just after the first impact, from evaluation folders.

An evaluation's ``angles_deg`` compare directions of motion from the end of the first impact to
the end of the run, so in the ball and bunny scenes they include the rim's and the bin's later
contacts. This reads the velocity of the measured body at the first samples after the first
impact's end (``impact_end_s`` of ``evaluation.json``) from ``trajectories.npz`` and prints, per
folder, the angle of the stiff FEM's velocity to each engine's and to the FEM reference's, and the
speeds. With ``--json PATH`` it writes them.

    python scripts/first_impact_angles.py logs/evaluate-ball-full-... [more folders] [--json PATH]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

RUNS = ("fem_stiff", "fem_reference", "mujoco_reference", "pybullet_reference")


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))))


def first_impact_angles(folder: Path, samples: int = 1) -> dict:
    """Angles [deg] and speeds [m/s] at the first ``samples`` samples from the first impact's end."""
    ev = json.loads((folder / "evaluation.json").read_text())
    body, t_end = ev["angle_rule"]["body"], ev["impact_end_s"]
    if t_end is None:
        raise ValueError(f"{folder}: no first impact recorded (impact_end_s is null)")
    tr = np.load(folder / "trajectories.npz")
    t = tr["times"]
    i0 = int(np.searchsorted(t, t[0] + t_end - 1e-9))
    rows = []
    for i in range(i0, min(i0 + samples, len(t))):
        v = {r: tr[f"{r}/{body}/lin_vel"][i] for r in RUNS}
        rows.append(dict(t_s=float(t[i]),
                         stiff_vs_mujoco_deg=_angle_deg(v["fem_stiff"], v["mujoco_reference"]),
                         stiff_vs_pybullet_deg=_angle_deg(v["fem_stiff"], v["pybullet_reference"]),
                         reference_vs_stiff_deg=_angle_deg(v["fem_reference"], v["fem_stiff"]),
                         speed_m_s={r: float(np.linalg.norm(v[r])) for r in RUNS}))
    return dict(scene=ev["scene"], size=ev["size"], body=body, impact_end_s=t_end, samples=rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=Path, help="evaluation folders (rbadv evaluate --out)")
    ap.add_argument("--samples", type=int, default=1, help="samples after the impact's end (default 1)")
    ap.add_argument("--json", type=Path, help="write the figures here (a new file)")
    args = ap.parse_args(argv)
    out = []
    for f in args.folders:
        r = first_impact_angles(f, args.samples)
        out.append(r)
        for s in r["samples"]:
            sp = s["speed_m_s"]
            print(f"{r['scene']:6s} {r['size']:5s} t = {s['t_s']:.3f} s: stiff FEM vs MuJoCo {s['stiff_vs_mujoco_deg']:.2f} deg,"
                  f" vs PyBullet {s['stiff_vs_pybullet_deg']:.2f} deg; FEM reference vs stiff"
                  f" {s['reference_vs_stiff_deg']:.2f} deg; speed stiff {sp['fem_stiff']:.3f}, MuJoCo"
                  f" {sp['mujoco_reference']:.3f}, PyBullet {sp['pybullet_reference']:.3f} m/s")
    if args.json:
        if args.json.exists():
            print(f"{args.json}: exists; not overwritten", file=sys.stderr)
            return 2
        tmp = args.json.with_suffix(args.json.suffix + ".tmp")
        tmp.write_text(json.dumps(out, indent=1))
        tmp.replace(args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
