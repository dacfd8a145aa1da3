"""Do an evaluation's objective and gradient depend on the thread count, or change from run to run?

Each scene's seeded starting field (``rbadv.attack.run.initial_field``) is evaluated once with gradients
(``AttackProblem.evaluate``) in a fresh process per configuration:

- ``1 thread``: ``apply_thread_policy(1)``;
- ``2 threads`` (run ``--repeats`` times): ``apply_thread_policy(2)`` (BLAS on 1 thread, the policy's default);
- ``2 threads, BLAS 2``: ``RBADV_BLAS_THREADS=2``, the BLAS libraries (CHOLMOD's factorisations, numpy's
  dot products) on 2 threads as well;
- ``2 threads, ipctk 2``: ``RBADV_IPCTK_THREADS=2``, ipctk's TBB pool on 2 threads as well (the
  policy's default before 2026-12-25).

Writes JSON: ``scenes.<scene>.<configuration>[]`` with the objective, a SHA-1 of the gradient, the
largest gradient difference from the 1-thread run (relative to its largest entry) and the wall time
(docs/threads.md):

    python scripts/bench_threads_reproducibility.py --scenes ball,bat,cubes --json logs/threads_reproducibility.json
"""
from __future__ import annotations

import argparse
import hashlib
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CONFIGS = ("1 thread", "2 threads", "2 threads, BLAS 2", "2 threads, ipctk 2")


def _evaluate(scene: str, size: str, seed: int, config: str, q) -> None:
    try:
        import os

        from rbadv.runtime.threads import ENV_BLAS_THREADS, ENV_IPCTK_THREADS, apply_thread_policy

        os.environ[ENV_BLAS_THREADS] = "2" if "BLAS 2" in config else "1"
        os.environ[ENV_IPCTK_THREADS] = "2" if "ipctk 2" in config else "1"
        apply_thread_policy(1 if config == "1 thread" else 2)
        from rbadv.attack.run import initial_field
        from rbadv.attack.config import AttackConfig
        from rbadv.attack.problem import AttackProblem

        cfg = AttackConfig(scene, size=size, seed=seed)
        env = AttackProblem(cfg.scene, size=size)
        x = initial_field(env, cfg)
        t0 = time.perf_counter()
        ev = env.evaluate(x, gradients=True)
        q.put(dict(objective=float(ev.objective), gradient=np.asarray(ev.gradient, float),
                   wall_s=time.perf_counter() - t0))
    except Exception as e:  # noqa: BLE001 - reported as the row
        q.put(dict(failed=f"{type(e).__name__}: {e}"[:300]))


def _run(scene: str, size: str, seed: int, config: str) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_evaluate, args=(scene, size, seed, config, q))
    p.start()
    row = q.get()
    p.join()
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="ball,bat,cubes")
    ap.add_argument("--size", default="small", choices=("small", "full"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3, help="runs of the plain 2-thread configuration")
    ap.add_argument("--json", type=Path, default=REPO / "logs" / "threads_reproducibility.json")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    from rbadv.recording.atomic import write_json

    out = dict(size=args.size, seed=args.seed, scenes={})
    plan = [(s, c) for s in args.scenes.split(",") if s for c in CONFIGS
            for _ in range(args.repeats if c == "2 threads" else 1)]
    ref: dict = {}
    for scene, config in tqdm(plan, desc="evaluations", unit="run"):
        r = _run(scene, args.size, args.seed, config)
        if "gradient" in r:
            g = r.pop("gradient")
            r["gradient_sha1"] = hashlib.sha1(np.ascontiguousarray(g).tobytes()).hexdigest()[:16]
            if config == "1 thread":
                ref[scene] = g
            base = ref.get(scene)
            r["max_rel_diff_vs_1_thread"] = (float(np.abs(g - base).max() / max(np.abs(base).max(), 1e-300))
                                             if base is not None else None)
        out["scenes"].setdefault(scene, {}).setdefault(config, []).append(r)
        print(f"[{scene}] {config}: {r}", file=sys.stderr, flush=True)
        write_json(args.json, out)
    print(f"wrote {args.json}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
