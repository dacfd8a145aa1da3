"""Benchmark of the forward simulator: the sphere drop (DESIGN/issue 2).

A sphere of radius 0.121 m with about 9,000 tets (E = 6.5e10 Pa, nu = 0.3,
rho = 2500 kg/m^3) starts 2 cm above z = 0 moving down at 5 m/s; 0.25 s at h = 0.01 s,
BDF-2. Prints a summary and writes JSON. Targets (read from the JSON, not asserted):
per_iteration_ms_median / factorization_ms_median <= 1.5, min_distance_m > 0, no NaN; assembly
and line search per Newton iteration <= 0.2 and 0.1 of a factorisation
(``*_per_iteration_over_factorization``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=Path("logs/bench_sim.json"))
    ap.add_argument("--tets", type=int, default=9000)
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--h", type=float, default=0.01)
    ap.add_argument("--linear-solver", default="auto")
    ap.add_argument("--factor-reuse-cg", type=int, default=None, metavar="K",
                    help="SimOptions.factor_reuse_cg (default: the simulator's; 0: factorise every Newton iteration)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args(argv)
    from rbadv.bench.drop_timing import time_drop

    out = time_drop(args.tets, args.steps, args.h, args.linear_solver, args.factor_reuse_cg, args.threads)
    from rbadv.recording.atomic import write_json

    write_json(args.json, out)
    for k, v in out.items():
        print(f"{k:>34}: {v}")
    print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
