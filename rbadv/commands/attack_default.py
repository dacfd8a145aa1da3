"""``rbadv attack-default``: the README's main job, a small attack end to end.

The ball scene at its reduced size, a handful of Adam iterations on the whole construct stage,
then the logs and (when available) the evaluation: a few minutes on a 2-core machine.
"""
from __future__ import annotations

import time
from pathlib import Path

DEFAULT = dict(scene="ball", size="small", iterations=4, lr=0.1)


def add_arguments(p):
    p.add_argument("--out", type=Path, default=None, help="run folder (default logs/attack-default-<time>)")
    p.add_argument("--iterations", type=int, default=DEFAULT["iterations"],
                   help=f"Adam updates (default {DEFAULT['iterations']})")


def run(args) -> int:
    from rbadv.attack import AttackConfig, run_attack
    from rbadv.commands.attack import print_summary

    cfg = AttackConfig(**{**DEFAULT, "iterations": args.iterations})
    out = args.out or Path("logs") / f"attack-default-{time.strftime('%Y%m%d-%H%M%S')}"
    print(f"attack-default: {cfg.scene} at size {cfg.size}, {cfg.iterations} iterations, lr {cfg.lr} -> {out}")
    summary = run_attack(cfg, out)
    print_summary(summary)
    return 0
