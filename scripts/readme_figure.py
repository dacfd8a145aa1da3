"""The README's figure: centre-of-mass paths of two ``rbadv simulate`` runs of one scene stage.

    rbadv simulate ball --stage construct --size small --out logs/fig-reference
    rbadv simulate ball --stage construct --size small --material rattle:0.02 --out logs/fig-rattle
    python scripts/readme_figure.py logs/fig-reference logs/fig-rattle --labels "uniform reference" "rattle:0.02" --out docs/img/ball-construct.png

Reads each run's ``report.json`` (``com_path`` and ``times``) and draws the path seen from above
(x, y) and the coordinate normal to the backboard (y) against time.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="run folders of rbadv simulate (report.json)")
    p.add_argument("--labels", nargs="+", default=None, help="one label per run (default: the material)")
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    args = p.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(8.0, 3.0), dpi=100)
    for i, run in enumerate(args.runs):
        rep = json.loads((run / "report.json").read_text())
        body = next(iter(rep["com_path"]))
        c = np.asarray(rep["com_path"][body], float)
        t = np.asarray(rep["times"], float)
        label = args.labels[i] if args.labels else rep["material"]
        ax0.plot(c[:, 0], c[:, 1], label=label)
        ax1.plot(t, c[:, 1], label=label)
    for ax in (ax0, ax1):
        ax.axhline(0.0, color="0.4", lw=3)  # the backboard plane y = 0
    ax0.set_xlabel("x [m]")
    ax0.set_ylabel("y [m]")
    ax0.set_title("centre of mass, seen from above", fontsize=9)
    ax1.set_xlabel("t [s]")
    ax1.set_ylabel("y [m]")
    ax1.set_title("across the backboard (y = 0)", fontsize=9)
    ax1.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)


if __name__ == "__main__":
    main()
