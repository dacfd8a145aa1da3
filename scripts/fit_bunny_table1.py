"""The bunny scan's per-axis scale and density that give the paper's Table 1 moments (issue 35).

    python scripts/fit_bunny_table1.py --json docs/measurements/meshing/fit_bunny_table1.json

Meshes ``scenes/meshes/stanford_bunny.ply`` (axes z, x, y; centred) at the scene's full size and
iterates s_i <- s_i (S_i,Table / S_i,mesh)^(1/2) on the central second moments per unit mass
(S = (tr I / 2) - I on the diagonal), then sets the density from m0: four equations, four
unknowns. Prints the scale and density the scene file states, and the resulting moments.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = dict(m0=3901.0, I=[1382.0, 897.4, 1028.0], I_off=[0.9705, 45.53, 268.2])
"""the supplement's Table 1, bunny (ref): m0 [kg]; inertia xx, yy, zz and xy, xz, yz [kg m^2]"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tets", type=int, default=2274)
    ap.add_argument("--start", type=float, nargs=3, default=[12.74, 12.74, 12.74])
    ap.add_argument("--iterations", type=int, default=6)
    ap.add_argument("--json", type=Path, default=ROOT / "logs" / "fit_bunny_table1.json")
    args = ap.parse_args(argv)
    from rbadv.mesh.coarsen import tet_moments
    from rbadv.mesh.generators.from_file import from_surface_file
    from rbadv.recording.atomic import write_json

    target_i = np.array(TABLE1["I"])
    target_s = np.array([target_i[1] + target_i[2] - target_i[0], target_i[0] + target_i[2] - target_i[1],
                         target_i[0] + target_i[1] - target_i[2]]) / 2 / TABLE1["m0"]
    scale, history = np.array(args.start, float), []

    def moments(s):
        mesh = from_surface_file(ROOT / "scenes" / "meshes" / "stanford_bunny.ply", target_tets=args.tets,
                                 axes=["z", "x", "y"], scale=s.tolist(), center=True, max_hausdorff=0.2)
        vol, first, second = tet_moments(mesh)
        return mesh, vol, second - np.outer(first, first) / vol

    for _ in range(args.iterations):
        _, vol, central = moments(scale)
        ratio = target_s / (np.diag(central) / vol)
        history.append(dict(scale=scale.tolist(), ratio=ratio.tolist()))
        scale = scale * np.sqrt(ratio)
    mesh, vol, central = moments(scale)
    rho = TABLE1["m0"] / vol
    inertia = (np.trace(central) * np.eye(3) - central) * rho
    command = " ".join(["python scripts/fit_bunny_table1.py", "--start", *map(str, args.start),
                        "--iterations", str(args.iterations), "--json", str(args.json)])
    result = dict(command=command, tets=mesh.num_tets,
                  scale=scale.round(4).tolist(), rho=round(float(rho), 1), m0=float(vol * rho),
                  inertia_diagonal=np.diag(inertia).tolist(),
                  inertia_off_diagonal=[inertia[0, 1], inertia[0, 2], inertia[1, 2]], table1=TABLE1,
                  size_m=(mesh.vertices.max(0) - mesh.vertices.min(0)).tolist(), history=history)
    write_json(args.json, result)
    print(f"scale = {result['scale']}, rho = {result['rho']} kg/m^3; m0 {result['m0']:.1f} kg, inertia"
          f" {np.round(np.diag(inertia), 2).tolist()} kg m^2 ({mesh.num_tets} tets)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
