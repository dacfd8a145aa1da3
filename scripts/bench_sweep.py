"""Sweep speed-up: ``rbadv sweep`` of 4 attacks against the same 4 run one after another in one process.

The 4 attacks: ``star --size small --iterations 5 --no-evaluate``, seeds 0-3. The sweep runs them
as Ray Tune trials on this machine (one per core, one thread each: rbadv.runtime.threads); the
sequential run calls ``run_attack`` four times in one process with one thread per core. Both are timed as whole processes (interpreter, imports and, for the sweep, Ray's
start included), back to back in pairs (``--pairs``), sweep first; the sweep's own fit time and
the attacks' best objectives (which must agree) are recorded too. Writes ``--json PATH`` and a
PNG beside it.

    python scripts/bench_sweep.py --json logs/bench_sweep/bench_sweep.json
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SEEDS = (0, 1, 2, 3)

SEQUENTIAL = r"""
import json, sys, time
t0 = time.perf_counter()
from rbadv.runtime.threads import apply_thread_policy, available_cores
pol = apply_thread_policy({threads} or available_cores())  # default all cores, whatever else runs
from rbadv.attack.run import run_attack
from rbadv.attack.config import AttackConfig
out = []
for seed in {seeds}:
    t = time.perf_counter()
    s = run_attack(AttackConfig(scene={scene!r}, size={size!r}, iterations={iterations}, seed=seed),
                   {folder!r} + f"/seed{{seed}}", progress=False, evaluate=False)
    out.append(dict(seed=seed, wall_s=time.perf_counter() - t, best_objective=s["best"]["objective"],
                    initial_objective=s["initial_objective"]))
print("RESULT " + json.dumps(dict(attacks=out, threads=pol.threads, in_process_s=time.perf_counter() - t0)))
"""


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    for var in ("RBADV_THREADS", "RBADV_JOBS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.pop(var, None)
    return env


def run_sweep(tmp: Path, args) -> dict:
    spec = tmp / "bench_sweep.toml"
    spec.write_text(f'[base]\nscene = "{args.scene}"\nsize = "{args.size}"\niterations = {args.iterations}\n'
                    f'no_evaluate = true\n[axes]\nseed = {list(SEEDS)}\n')
    out = tmp / f"sweep-{time.time_ns()}"
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "rbadv.cli", "sweep", str(spec), "--out", str(out)], cwd=ROOT,
                       env=_env(), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"sweep failed ({r.returncode}):\n{r.stderr[-3000:]}")
    m = re.search(r"in ([0-9.]+) s;", r.stderr)
    rows = json.loads((out / "sweep.json").read_text())["rows"]
    return dict(wall_s=wall, fit_s=float(m.group(1)) if m else None,
                attacks=[dict(seed=x["seed"], wall_s=x["wall_s"], best_objective=x["objective_best"],
                              initial_objective=x["objective_start"]) for x in rows],
                progress_lines=[ln for ln in r.stderr.splitlines() if ln.startswith("[sweep]")])


def run_sequential(tmp: Path, args, threads: int | None = None) -> dict:
    folder = tmp / f"seq-{time.time_ns()}"
    code = SEQUENTIAL.format(seeds=list(SEEDS), scene=args.scene, size=args.size, iterations=args.iterations,
                             folder=str(folder), threads=threads)
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_env(), capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        raise SystemExit(f"sequential run failed ({r.returncode}):\n{r.stderr[-3000:]}")
    res = json.loads(next(ln for ln in r.stdout.splitlines() if ln.startswith("RESULT "))[7:])
    return dict(wall_s=wall, **res)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, required=True, help="where to write the result (a PNG goes beside it)")
    ap.add_argument("--pairs", type=int, default=1, help="back-to-back (sweep, sequential) pairs (default 1)")
    ap.add_argument("--scene", default="star")
    ap.add_argument("--size", default="small", choices=("small", "full"))
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--one-thread-baseline", action="store_true",
                    help="also time the sequential run on one thread (the ideal speed-up is then the core count)")
    ap.add_argument("--replot", action="store_true", help="only redraw the PNG from an existing --json")
    args = ap.parse_args(argv)
    if args.replot:
        _plot(json.loads(args.json.read_text()), args.json.with_suffix(".png"))
        return 0
    args.json.parent.mkdir(parents=True, exist_ok=True)
    pairs = []
    with tempfile.TemporaryDirectory(prefix="rbadv-bench-sweep-") as tmp:
        for i in range(args.pairs):
            load0 = os.getloadavg()
            print(f"[bench_sweep] pair {i + 1}/{args.pairs}: sweep ...", file=sys.stderr, flush=True)
            sw = run_sweep(Path(tmp), args)
            print(f"[bench_sweep]   sweep {sw['wall_s']:.1f} s; sequential ...", file=sys.stderr, flush=True)
            sq = run_sequential(Path(tmp), args)
            print(f"[bench_sweep]   sequential {sq['wall_s']:.1f} s: speed-up {sq['wall_s'] / sw['wall_s']:.2f}x",
                  file=sys.stderr, flush=True)
            sq1 = None
            if args.one_thread_baseline:
                print("[bench_sweep]   sequential, one thread ...", file=sys.stderr, flush=True)
                sq1 = run_sequential(Path(tmp), args, threads=1)
                print(f"[bench_sweep]   sequential, one thread {sq1['wall_s']:.1f} s", file=sys.stderr, flush=True)
            rel = max(abs(a["best_objective"] - b["best_objective"]) / abs(b["best_objective"])
                      for a, b in zip(sorted(sw["attacks"], key=lambda x: x["seed"]), sq["attacks"]))
            agree = rel <= 1e-8  # 1 vs 2 threads sum in another order; Newton stops at its tolerance
            pairs.append(dict(sweep=sw, sequential=sq, speedup=sq["wall_s"] / sw["wall_s"], sequential_one_thread=sq1,
                              speedup_vs_one_thread=sq1["wall_s"] / sw["wall_s"] if sq1 else None,
                              best_objectives_agree=agree, best_objective_max_rel_diff=rel, loadavg_before=load0, loadavg_after=os.getloadavg()))

    result = dict(
        what=f"4 attacks ({args.scene} --size {args.size} --iterations {args.iterations} --no-evaluate, seeds 0-3):"
             " rbadv sweep (Ray Tune, 1 trial per core, 1 thread each) vs one process running them one after"
             " another (one thread per core); whole-process wall times, back to back",
        cores=len(os.sched_getaffinity(0)), machine=platform.machine(), python=platform.python_version(),
        pairs=pairs, speedup_median=statistics.median(p["speedup"] for p in pairs),
        sweep_wall_s=[p["sweep"]["wall_s"] for p in pairs], sequential_wall_s=[p["sequential"]["wall_s"] for p in pairs],
        written=time.strftime("%Y-%m-%d %H:%M:%S"))
    from rbadv.recording.atomic import write_json

    write_json(args.json, result)
    _plot(result, args.json.with_suffix(".png"))
    print(f"[bench_sweep] speed-up (median of {len(pairs)}): {result['speedup_median']:.2f}x; wrote {args.json}",
          file=sys.stderr)
    return 0


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    n = len(result["pairs"])
    w = 0.27
    for i, p in enumerate(result["pairs"]):
        bars = [("rbadv sweep (Ray, 1 thread per trial)", p["sweep"]["wall_s"], "C0"),
                (f"one after another ({p['sequential']['threads']} threads)", p["sequential"]["wall_s"], "C1")]
        if p.get("sequential_one_thread"):
            bars.append(("one after another (1 thread)", p["sequential_one_thread"]["wall_s"], "C2"))
        for j, (label, v, c) in enumerate(bars):
            ax.bar(i + (j - (len(bars) - 1) / 2) * w, v, w, color=c, label=label if i == 0 else None)
        ax.text(i, max(v for _, v, _ in bars) * 1.03, f"sweep speed-up {p['speedup']:.2f}x", ha="center", fontsize=7)
    ax.set_xticks(range(n), [f"pair {i + 1}" for i in range(n)])
    ax.set_ylabel("wall time [s]")
    ax.set_ylim(0, max(max(p["sweep"]["wall_s"], p["sequential"]["wall_s"]) for p in result["pairs"]) * 1.3)
    load = max(p["loadavg_before"][0] for p in result["pairs"])
    ax.set_title(f"4 attacks on {result['cores']} cores (1-min load before a pair: up to {load:.1f})", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    from rbadv.recording.atomic import savefig

    savefig(fig, path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
