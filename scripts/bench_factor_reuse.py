"""What Newton's lagged-factor CG (``SimOptions.factor_reuse_cg``) changes, against round-off.

One attack evaluation with gradients (the attack's starting field: the reference plus seeded
noise) per setting, each in its own process: factor_reuse_cg 0 and K, at 1 and 2 threads.
Writes the objective, the gradient's relative change against factorising every iteration at
one thread, and the factorisation and CG counts:

    python scripts/bench_factor_reuse.py --scene ball --size small --json logs/bench_factor_reuse.json
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]

_CHILD = r"""
import json, sys
import numpy as np
from rbadv.runtime.threads import apply_thread_policy
apply_thread_policy(int(sys.argv[3]))
from rbadv.attack.run import initial_field
from rbadv.attack.config import AttackConfig
from rbadv.attack.problem import AttackProblem
cfg = AttackConfig(sys.argv[1], size=sys.argv[2], seed=0)
env = AttackProblem(cfg.scene, size=cfg.size, factor_reuse_cg=int(sys.argv[4]))
ev = env.evaluate(initial_field(env, cfg), gradients=True)
np.save(sys.argv[5], ev.gradient)
print(json.dumps(dict(objective=ev.objective, factorizations=ev.diagnostics["factorizations"],
                      newton_cg_iterations=ev.diagnostics["newton_cg_iterations"], wall_s=ev.timings["wall_s"])))
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="ball")
    ap.add_argument("--size", default="small", choices=("small", "full"))
    ap.add_argument("--reuse", type=int, default=20, help="the factor_reuse_cg compared with 0")
    ap.add_argument("--json", type=Path, default=REPO / "logs" / "bench_factor_reuse.json")
    args = ap.parse_args(argv)
    from rbadv.recording.atomic import write_json

    runs, grads = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for k in (0, args.reuse):
            for threads in (1, 2):
                name = f"reuse{k}_threads{threads}"
                g = Path(tmp) / f"{name}.npy"
                out = subprocess.run([sys.executable, "-c", _CHILD, args.scene, args.size, str(threads), str(k), str(g)],
                                     capture_output=True, text=True, check=True, cwd=REPO)
                runs[name] = json.loads(out.stdout.strip().splitlines()[-1])
                grads[name] = np.load(g)
                print(f"[{name}] {runs[name]}", file=sys.stderr, flush=True)
    base = "reuse0_threads1"
    for name, r in runs.items():
        r["objective_rel_change"] = abs(r["objective"] - runs[base]["objective"]) / abs(runs[base]["objective"])
        r["gradient_rel_change"] = float(np.abs(grads[name] - grads[base]).max() / np.abs(grads[base]).max())
    result = dict(scene=args.scene, size=args.size, against=base, runs=runs)
    write_json(args.json, result)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
