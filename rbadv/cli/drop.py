"""``rbadv drop``: simulate a sphere dropped on a plane and print its summary."""
from __future__ import annotations

import json

import numpy as np


def add_arguments(p):
    p.add_argument("--tets", type=int, default=2000, help="target tet count of the sphere")
    p.add_argument("--steps", type=int, default=25)
    p.add_argument("--h", type=float, default=0.01)
    p.add_argument("--E", type=float, default=6.5e10)
    p.add_argument("--json", action="store_true", help="print only JSON on stdout")


def run(args) -> int:
    from rbadv.sim.drop import drop_simulator
    from rbadv.sim.model import SimOptions

    sim = drop_simulator(target_tets=args.tets, E=args.E, options=SimOptions(h=args.h))
    tr = sim.rollout(args.steps, progress=not args.json)
    com = tr.centre_of_mass(0)
    vz = np.diff(com[:, 2]) / args.h
    out = dict(tets=sim.model.num_tets, steps=args.steps, newton_iterations=int(tr.diagnostics["newton_iterations"].sum()),
               wall_s=float(tr.diagnostics["wall_s"].sum()), min_distance_m=float(np.nanmin(tr.diagnostics["min_distance_m"])),
               min_det_F=float(tr.diagnostics["min_det_F"].min()), impact_speed=float(-vz.min()), rebound_speed=float(vz.max()))
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:>18}: {v}")
    return 0
