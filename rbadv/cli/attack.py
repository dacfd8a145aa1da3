"""``rbadv attack SCENE [--size small|full] [--iterations N] [--lr LR] [--resume DIR] [--out DIR]``.

Gradient ascent (Adam, beta1 = 0.7, beta2 = 0.95) on the scene's attack objective through the
attacker environment's adjoint gradient, moments kept exact. Writes ``logs/<run>/`` (see
``rbadv.attack.run``) and prints a summary.
"""
from __future__ import annotations

import json
import sys

from rbadv.attack.options import add_arguments, config_from_args  # noqa: F401  (the command's parser)


def print_summary(s: dict) -> None:
    b = s["best"]
    lines = [
        ("scene", f"{s['scene']} ({s['size']}, {s['tets']} tets, fields {', '.join(s['fields'])})"),
        ("objective", s["objective_kind"]),
        ("iterations", f"{s['iterations']} ({s['construct_steps']} construct steps each)"),
        ("wall time", f"{s['optimisation_wall_s']:.1f} s ({s['seconds_per_iteration'] or 0:.2f} s per iteration)"),
        ("initial objective", f"{s['initial_objective']:.6g}" if s["initial_objective"] is not None else "-"),
        ("best objective", f"{b['objective']:.6g}"),
        ("final objective", f"{s['final']['objective']:.6g}"),
        ("moment residual", f"{b['max_moment_residual']:.2e} (max |m - m_ref| / scale, best field)"),
        ("angle", f"rotation {b['rotation_deg']:.3f} deg, direction {b['direction_deg']:.3f} deg (construct end)"),
    ]
    ev = s.get("evaluation")
    if isinstance(ev, dict) and "error" in ev:
        lines.append(("evaluation", f"failed: {ev['error']}"))
    elif isinstance(ev, dict):
        lines.append(("demo outcomes", ", ".join(f"{k}: {v}" for k, v in ev["outcomes"].items())))
        lines.append(("rigid ref vs adv", ", ".join(f"{k}: {v:.3g} m" for k, v in
                                                  (ev["rigid_reference_vs_adversarial_max_m"] or {}).items())))
        ang = ev.get("angles_after_impact_deg") or ev.get("angles_deg") or {}
        pick = {k: v for k, v in ang.items() if k.startswith(("fem_adversarial_vs", "fem_reference_vs_fem_stiff"))}
        if pick:
            lines.append(("demo angles", ", ".join(f"{k}: {v:.2f} deg" for k, v in pick.items() if v is not None)))
        for w in ev.get("warnings") or []:
            lines.append(("warning", w))
    lines.append(("logs", s["out"]))
    for k, v in lines:
        print(f"{k:>18}: {v}")


def run(args) -> int:
    from rbadv.attack.run import run_attack

    cfg, out = config_from_args(args)
    # with --json, stdout holds the summary alone: the run's messages (and the evaluation's table) go to stderr
    log = (lambda msg: print(msg, file=sys.stderr, flush=True)) if args.json else print
    summary = run_attack(cfg, out, resume=args.resume is not None, force=args.force,
                         allow_changed_scene=args.allow_changed_scene, evaluate=not args.no_evaluate, log=log)
    if args.json:
        from rbadv.runtime.jsonable import jsonable

        print(json.dumps(jsonable(summary)))
    else:
        print_summary(summary)
    return 0
