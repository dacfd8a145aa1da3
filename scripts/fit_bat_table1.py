"""The bat profile whose mesh has the paper's Table 1 moments (issue 35).

    python scripts/fit_bat_table1.py --json docs/measurements/meshing/fit_bat_table1.json

Four targets of Table 1's bat (reference; our long axis is x, the paper's z): m0 = 4.132 kg, the
first moment along the axis 2.287 kg m, the inertia about the long axis 1.713e-3 kg m^2 and about
a transverse axis through the knob 1.453 kg m^2, at rho = 2500 kg/m^3. Four unknowns of
``rbadv.mesh.generators.bat``: length, barrel and handle radius, taper start. Newton steps on the
meshed body's moments, with the Jacobian of the profile's integrals (a body of revolution).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = np.array([4.132, 2.287, 1.713e-3, 1.453])
RHO = 2500.0


def profile_moments(p) -> np.ndarray:
    """(m0, m1 along the axis, I about the axis, I about a transverse axis at the knob) of the
    profile ``bat_radius`` (its rounded ends left out)."""
    from rbadv.mesh.generators.bat import bat_radius

    length, barrel, handle, taper = p
    x = np.linspace(0.0, length, 20001)
    r = bat_radius(x, length, barrel, handle, taper)
    a = np.pi * r**2
    return RHO * np.array([np.trapezoid(a, x), np.trapezoid(a * x, x), np.trapezoid(np.pi / 2 * r**4, x),
                           np.trapezoid(np.pi * r**4 / 4 + a * x**2, x)])


def mesh_moments(p, tets: int):
    from rbadv.mesh.coarsen import tet_moments
    from rbadv.mesh.generators.bat import bat

    mesh = bat(length=p[0], barrel_radius=p[1], handle_radius=p[2], taper_start=p[3], target_tets=tets)
    vol, first, second = tet_moments(mesh)
    return RHO * np.array([vol, first[0], second[1, 1] + second[2, 2], second[0, 0] + second[2, 2]]), mesh.num_tets


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tets", type=int, default=9098)
    ap.add_argument("--iterations", type=int, default=4)
    ap.add_argument("--json", type=Path, default=ROOT / "logs" / "fit_bat_table1.json")
    args = ap.parse_args(argv)
    from scipy.optimize import least_squares

    from rbadv.recording.atomic import write_json

    start = least_squares(lambda p: profile_moments(p) / TABLE1 - 1, [0.84, 0.033, 0.012, 0.357],
                          bounds=([0.6, 0.02, 0.008, 0.1], [1.2, 0.05, 0.02, 0.6])).x
    p, history = start, []
    for _ in range(args.iterations):
        m, tets = mesh_moments(p, args.tets)
        history.append(dict(params=p.tolist(), moments=m.tolist(), rel_error=(m / TABLE1 - 1).tolist(), tets=tets))
        jac = np.zeros((4, 4))
        for j in range(4):
            dp = np.zeros(4)
            dp[j] = 1e-6 * abs(p[j])
            jac[:, j] = (profile_moments(p + dp) - profile_moments(p - dp)) / (2 * dp[j])
        p = p + np.linalg.solve(jac, TABLE1 - m)
    rounded = np.array([round(p[0], 4), round(p[1], 5), round(p[2], 4), round(p[3], 4)])
    m, tets = mesh_moments(rounded, args.tets)
    result = dict(command=f"python scripts/fit_bat_table1.py --json {args.json}",
                  params=dict(zip(("length", "barrel_radius", "handle_radius", "taper_start"), rounded.tolist())),
                  moments=m.tolist(), table1=TABLE1.tolist(), rel_error=(m / TABLE1 - 1).tolist(), tets=tets,
                  history=history)
    write_json(args.json, result)
    print(f"{result['params']}: moments {np.round(m, 6).tolist()}, relative to Table 1"
          f" {np.round(m / TABLE1 - 1, 5).tolist()} ({tets} tets)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
