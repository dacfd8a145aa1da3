"""Time one attack iteration per scene: the construct forward, the adjoint and the moment projection.

Each scene runs in its own process (so its peak memory is its own): the attack's starting
field (the reference plus seeded noise, ``rbadv.attack.run.initial_field``), one warm-up
evaluation with gradients (compiles the kernels, builds meshes and the reference run), then
one timed evaluation. Factorisations are counted and timed inside that evaluation. The same
process then runs ``bench_sim``'s 2,000-tet drop for the per-iteration / factorisation ratio
on this machine. Writes JSON:

    python scripts/bench_attack.py --scenes ball,bat --size full --json logs/bench_attack.json

``--profile PATH`` writes a pyinstrument profile of the timed evaluation (needs pyinstrument).
``scenes.<scene>.{tets, steps, substeps, newton_iterations, forward_s, backward_s, iteration_s,
factorizations, factorization_ms_median, peak_rss_mb, factor_reuse_cg, newton_cg_iterations}`` and
``bench_sim``. ``--factor-reuse-cg 0`` times the factorise-every-iteration Newton; ``--step-control``
times the adjoint with the step controller differentiated or the schedule held.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import resource
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def _one(scene: str, size: str, seed: int, threads: int | None, profile: str | None, reuse: int | None, q,
         step_control: str = "auto") -> None:
    try:
        from rbadv.runtime.threads import apply_thread_policy

        apply_thread_policy(threads)
        q.put(_measure(scene, size, seed, profile, reuse, step_control))
    except Exception as e:  # noqa: BLE001 - reported as the scene's row
        q.put(dict(failed=f"{type(e).__name__}: {e}"[:400]))


def _measure(scene: str, size: str, seed: int, profile: str | None = None, reuse: int | None = None,
             step_control: str = "auto") -> dict:
    import torch

    from rbadv.attack.run import initial_field

    from rbadv.attack.config import AttackConfig
    from rbadv.attack.problem import AttackProblem
    from rbadv.sim import linear

    cfg = AttackConfig(scene, size=size, seed=seed)
    env = AttackProblem(cfg.scene, size=size, factor_reuse_cg=reuse, step_control=step_control)
    x = initial_field(env, cfg)
    env.evaluate(x, gradients=True)  # warm-up
    times = []
    orig = linear.CholmodSolver.factorize

    def timed(self, A, v):
        t0 = time.perf_counter()
        orig(self, A, v)
        times.append(time.perf_counter() - t0)

    linear.CholmodSolver.factorize = timed
    prof = None
    if profile:
        from pyinstrument import Profiler

        prof = Profiler(interval=0.005)
        prof.start()
    t0 = time.perf_counter()
    ev = env.evaluate(x, gradients=True)
    wall = time.perf_counter() - t0
    linear.CholmodSolver.factorize = orig
    if prof is not None:
        prof.stop()
        from rbadv.recording.atomic import write_text

        write_text(Path(profile.replace("{scene}", scene)), prof.output_text(unicode=False, color=False))
    d = ev.diagnostics
    return dict(tets=int(env.num_tets), model_tets=int(env.stage.model.num_tets), steps=int(d["steps"]),
                substeps=int(d.get("internal_steps", d["steps"])), newton_iterations=int(d["newton_iterations"]),
                forward_s=float(ev.timings["forward_s"]), backward_s=float(ev.timings["backward_s"]),
                iteration_s=wall, backward_over_forward=float(ev.timings["backward_s"] / ev.timings["forward_s"]),
                factor_reuse_cg=int(env.stage.model.options.factor_reuse_cg),
                newton_cg_iterations=int(d.get("newton_cg_iterations", 0)),
                factorizations=len(times), factorization_ms_median=float(np.median(times) * 1e3) if times else None,
                peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                torch_threads=torch.get_num_threads(), objective=float(ev.objective), step_control=env.step_control)


def _bench_sim(tets: int, reuse: int | None) -> dict:
    """scripts/bench_sim.py's drop in this process (its JSON also kept in logs/bench_attack_sim.json)."""
    from rbadv.bench.drop_timing import time_drop
    from rbadv.recording.atomic import write_json

    out = REPO / "logs" / "bench_attack_sim.json"
    rec = time_drop(tets, factor_reuse_cg=reuse)
    write_json(out, rec)
    for k, v in rec.items():
        print(f"{k:>34}: {v}")
    print(f"wrote {out}", file=sys.stderr)
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="ball,bat")
    ap.add_argument("--size", default="full", choices=("small", "full"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--sim-tets", type=int, default=2000, help="bench_sim's drop in the same run (0: skip)")
    ap.add_argument("--json", type=Path, default=REPO / "logs" / "bench_attack.json")
    ap.add_argument("--factor-reuse-cg", type=int, default=None, metavar="K",
                    help="SimOptions.factor_reuse_cg for the attack and the drop (default: the simulator's; 0: off)")
    ap.add_argument("--profile", default=None, metavar="PATH",
                    help="pyinstrument profile of the timed iteration, as text ({scene} in PATH: the scene)")
    ap.add_argument("--step-control", default="auto", choices=("auto", "differentiate", "frozen"),
                    help="the adjoint's step sizes (the attack's --step-control; default auto)")
    args = ap.parse_args(argv)
    from rbadv.recording.atomic import write_json

    result = dict(size=args.size, seed=args.seed, scenes={})
    ctx = mp.get_context("spawn")
    for s in [x for x in args.scenes.split(",") if x]:
        q = ctx.Queue()
        p = ctx.Process(target=_one, args=(s, args.size, args.seed, args.threads, args.profile, args.factor_reuse_cg, q,
                                           args.step_control))
        p.start()
        row = q.get()
        p.join()
        result["scenes"][s] = row
        print(f"[{s}] {row}", file=sys.stderr, flush=True)
        write_json(args.json, result)
    if args.sim_tets:
        result["bench_sim"] = _bench_sim(args.sim_tets, args.factor_reuse_cg)
    write_json(args.json, result)
    print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
