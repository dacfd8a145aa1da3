"""``rbadv attack-default``: the README's main job, a small attack end to end.

The ball scene at its reduced size, a handful of Adam iterations on the whole construct stage
from the rattle field, then the logs and the evaluation (``rbadv.evaluation``: the 1.5 s demo in
MuJoCo, PyBullet and the FEM, whose three 150-step FEM runs take most of the time);
``--no-evaluate`` stops after the attack. Measured results and times: docs/results.md.
"""
from __future__ import annotations

from pathlib import Path

DEFAULT = dict(scene="ball", size="small", iterations=4, lr=0.003, init_field="rattle:0.02")
"""from the rattle (``rbadv.field.structured``), whose rebound already differs from the reference's
(a few iterations from the noisy reference barely move the divergence); a small step, because a
larger one stiffens the rattle's soft layer and loses the effect (docs/results.md)."""


def add_arguments(p):
    p.add_argument("--out", type=Path, default=None,
                   help="run folder, new or empty (default logs/attack-default-<time>, made unique)")
    p.add_argument("--force", action="store_true", help="--out holds an earlier run: move it aside (DIR.old-<time>)")
    p.add_argument("--iterations", type=int, default=DEFAULT["iterations"],
                   help=f"Adam updates (default {DEFAULT['iterations']})")
    p.add_argument("--no-evaluate", action="store_true", help="skip the evaluation (the demo in MuJoCo, PyBullet, FEM)")


def run(args) -> int:
    from rbadv.attack.run import run_attack
    from rbadv.attack.config import AttackConfig
    from rbadv.cli.attack import print_summary

    from rbadv.runtime.run_folder import timestamp

    cfg = AttackConfig(**{**DEFAULT, "iterations": args.iterations})
    print(f"attack-default: {cfg.scene} at size {cfg.size}, from {cfg.init_field}, {cfg.iterations} iterations,"
          f" lr {cfg.lr} -> {args.out or 'logs/attack-default-<time>'}")
    if not args.no_evaluate:
        print("attack-default: the evaluation at the end runs the 1.5 s demo in MuJoCo, PyBullet and three times"
              " in the FEM (most of the run's time)")
    summary = run_attack(cfg, args.out, force=args.force, default_out=Path("logs") / f"attack-default-{timestamp()}",
                         evaluate=not args.no_evaluate)
    print_summary(summary)
    return 0
