"""Cost growth of a Newton iteration against its factorisation (the speed issue's third target).

Runs ``scripts/bench_sim.py`` (the sphere drop) at several mesh sizes, one fresh process each,
one after another, and fits ``time ~ tets**p`` in log-log for the median Newton iteration and the
median factorisation. Target (read from the JSON, not asserted): the iteration's exponent no
larger than the factorisation's. Writes JSON and a PNG beside it.

    python scripts/bench_growth.py --tets 2000,9000,40000 --json logs/bench_growth.json
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def fit_exponent(x, y) -> float:
    """Least-squares slope of log y against log x."""
    return float(np.polyfit(np.log(np.asarray(x, float)), np.log(np.asarray(y, float)), 1)[0])


def run_one(tets: int, steps: int, threads: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench_sim.json"
        cmd = [sys.executable, str(REPO / "scripts" / "bench_sim.py"), "--tets", str(tets), "--steps", str(steps),
               "--json", str(out)] + (["--threads", str(threads)] if threads else [])
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, cwd=REPO, stdout=subprocess.DEVNULL)
        rec = json.loads(out.read_text())
    rec["process_wall_s"] = time.perf_counter() - t0
    return rec


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rbadv.recording.atomic import savefig

    runs = result["runs"]
    n = [r["tets"] for r in runs]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.loglog(n, [r["per_iteration_ms_median"] for r in runs], "o-",
              label=f"Newton iteration (p = {result['iteration_exponent']:.2f})")
    ax.loglog(n, [r["factorization_ms_median"] for r in runs], "s-",
              label=f"factorisation (p = {result['factorization_exponent']:.2f})")
    ax.set_xlabel("tets")
    ax.set_ylabel("median time [ms]")
    ax.set_title("sphere drop: cost growth")
    ax.legend()
    fig.tight_layout()
    savefig(fig, path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tets", default="2000,9000,40000", help="comma-separated target tet counts")
    ap.add_argument("--steps", type=int, default=25)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: the thread policy's)")
    ap.add_argument("--json", type=Path, default=REPO / "logs" / "bench_growth.json")
    args = ap.parse_args(argv)
    sizes = [int(s) for s in args.tets.split(",") if s.strip()]
    if len(sizes) < 2:
        print(f"bench_growth: --tets: need at least two sizes, got {args.tets!r}", file=sys.stderr)
        return 2
    from tqdm import tqdm

    runs = []
    for n in tqdm(sizes, desc="sizes", file=sys.stderr):
        runs.append(run_one(n, args.steps, args.threads))
    tets = [r["tets"] for r in runs]
    result = dict(
        what="scripts/bench_sim.py (sphere drop) at several sizes: medians per Newton iteration and per factorisation",
        cores=os.cpu_count(), steps=args.steps, runs=runs,
        iteration_exponent=fit_exponent(tets, [r["per_iteration_ms_median"] for r in runs]),
        factorization_exponent=fit_exponent(tets, [r["factorization_ms_median"] for r in runs]),
    )
    result["iteration_grows_no_faster"] = result["iteration_exponent"] <= result["factorization_exponent"]
    from rbadv.bench.harness import write_json_and_png

    write_json_and_png(args.json, result, plot, indent=2)
    for r in runs:
        print(f"{r['tets']:>7} tets: iteration {r['per_iteration_ms_median']:8.1f} ms, factorisation "
              f"{r['factorization_ms_median']:8.1f} ms, ratio {r['per_iteration_over_factorization']:.2f}, "
              f"{r['newton_iterations']} iterations, {r['wall_s']:.1f} s")
    print(f"exponents: iteration {result['iteration_exponent']:.2f}, factorisation "
          f"{result['factorization_exponent']:.2f}")
    print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
