"""Result hashes: the objective and gradient of a fixed action on the small ball, bat and cubes.

A refactor must leave these bit for bit: run before and after and compare (``--check FILE``).
The action is a seeded uniform draw in [-1, 1]; one thread (``RBADV_THREADS=1``) so that the
answer does not depend on the machine's thread count (docs/threads.md).

    RBADV_THREADS=1 python scripts/result_hashes.py --json logs/result_hashes.json
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys

os.environ.setdefault("RBADV_THREADS", "1")

import numpy as np  # noqa: E402


def _sha(a) -> str:
    return hashlib.sha256(np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes()).hexdigest()


def hashes(scenes, steps: int | None, seed: int) -> dict:
    from rbadv.runtime.threads import apply_thread_policy

    apply_thread_policy()
    from rbadv import AttackProblem
    out = {}
    for name in scenes:
        p = AttackProblem(name, size="small", max_steps=steps)
        x = np.random.default_rng(seed).uniform(-1.0, 1.0, p.shape)
        ev = p.evaluate(x, gradients=True)
        out[name] = dict(objective=float(ev.objective), reward=float(ev.reward), objective_sha256=_sha(ev.objective),
                         gradient_sha256=_sha(ev.gradient), gradient_norm=float(np.linalg.norm(ev.gradient)),
                         shape=list(p.shape), steps=int(p.steps))
        print(f"{name}: objective {ev.objective!r} |grad| {out[name]['gradient_norm']!r}"
              f" sha {out[name]['objective_sha256'][:12]} {out[name]['gradient_sha256'][:12]}", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="ball,bat,cubes")
    ap.add_argument("--steps", type=int, default=None, help="construct steps (default: the whole stage)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the hashes here")
    ap.add_argument("--check", help="compare with an earlier --json; exit 1 on any difference")
    a = ap.parse_args(argv)
    res = hashes(a.scenes.split(","), a.steps, a.seed)
    if a.json:
        from rbadv.recording.atomic import write_json

        write_json(a.json, res, indent=2)
    if a.check:
        old = json.loads(open(a.check).read())
        bad = [(s, k) for s in res for k in ("objective_sha256", "gradient_sha256") if old.get(s, {}).get(k) != res[s][k]]
        for s, k in bad:
            print(f"DIFFERENT: {s} {k}", file=sys.stderr)
        print("identical" if not bad else f"{len(bad)} differences")
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
