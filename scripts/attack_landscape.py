"""What the attack's gradient is the gradient of: the objective along the optimiser's steps.

For a scene's attack start (the noisy reference, ``rbadv.attack.run.initial_field``, or
``--init-field``): the adjoint gradient g of the reward with respect to the normalised
action; its size per field (E, nu, rho, alpha); how much of it the exact moment projection
cancels (against the gradient of the same simulated field with no projection,
``moment_mode="none"``); and the reward along two directions at the optimiser's step
scales, against the gradient's linear prediction: g / |g|_inf, and sign(g) (Adam's first
step is lr sign(g)). Points at tolerances / 4 show what the discretisation contributes.
Writes JSON and a PNG:

    python scripts/attack_landscape.py --scene ball --size small --json logs/attack_landscape/ball.json
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
STEPS = (-0.05, -0.03, -0.01, -0.003, -0.001, 0.0, 0.001, 0.003, 0.01, 0.03, 0.05)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="ball")
    ap.add_argument("--size", default="small")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--init-field", default=None)
    ap.add_argument("--steps", type=float, nargs="*", default=list(STEPS))
    ap.add_argument("--fine", type=int, default=3, help="points re-run at tolerances / 4 (around 0)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    from tqdm import tqdm

    from rbadv.attack.run import initial_field, make_problem

    from rbadv.attack.config import AttackConfig
    from rbadv.attack.problem import AttackProblem
    from rbadv.recording.atomic import savefig, write_json

    out = args.json or REPO / "logs" / "attack_landscape" / f"{args.scene}-{args.size}.json"
    cfg = AttackConfig(args.scene, size=args.size, seed=args.seed, init_field=args.init_field)
    env = make_problem(cfg)
    x0 = initial_field(env, cfg)
    t0 = time.perf_counter()
    ev0 = env.evaluate(x0, gradients=True)
    g = ev0.gradient
    names = env.bounds.field_names
    per_field = {n: dict(l2=float(np.linalg.norm(g[:, i])), linf=float(np.abs(g[:, i]).max()),
                         share=float(np.linalg.norm(g[:, i]) ** 2 / (np.linalg.norm(g) ** 2 + 1e-300)))
                 for i, n in enumerate(names)}
    # the same simulated field without the projection: the raw gradient, and how much projecting cancels
    raw_env = AttackProblem(cfg.scene, size=cfg.size, moment_mode="none",
                            orientation_weight=cfg.orientation_weight)
    ev_raw = raw_env.evaluate(ev0.normalised, gradients=True)
    gr = ev_raw.gradient
    cancel = {n: dict(raw_l2=float(np.linalg.norm(gr[:, i])), projected_l2=float(np.linalg.norm(g[:, i])),
                      ratio=float(np.linalg.norm(g[:, i]) / (np.linalg.norm(gr[:, i]) + 1e-300)),
                      cosine=float(g[:, i] @ gr[:, i] / (np.linalg.norm(g[:, i]) * np.linalg.norm(gr[:, i]) + 1e-300)))
              for i, n in enumerate(names)}
    dirs = {"gradient": g / np.abs(g).max(), "sign": np.sign(g)}
    scans = {}
    todo = [(k, s) for k in dirs for s in args.steps]
    for k, s in tqdm(todo, desc="scan", file=sys.stderr):
        x = np.clip(x0 + s * dirs[k], -1.0, 1.0)
        r = ev0.reward if s == 0 else env.evaluate(x).reward
        scans.setdefault(k, []).append(dict(step=s, reward=float(r),
                                            predicted=float(ev0.reward + s * float((g * dirs[k]).sum()))))
    # the same points at tolerances / 4: how much of the scan is the discretisation's
    from rbadv.scene.perturb import fine_scene

    fine_env = AttackProblem(fine_scene(env.scene, "construct"), size=cfg.size,
                             orientation_weight=cfg.orientation_weight)
    near = sorted(args.steps, key=abs)[: args.fine]
    fine = [dict(step=s, reward=float(fine_env.evaluate(np.clip(x0 + s * dirs["sign"], -1, 1)).reward)) for s in near]
    result = dict(scene=args.scene, size=args.size, seed=args.seed, init_field=args.init_field,
                  reward0=float(ev0.reward), objective0=float(ev0.objective), gradient_per_field=per_field,
                  projection=cancel, scans=scans, fine_sign_scan=fine, wall_s=time.perf_counter() - t0,
                  internal_steps=ev0.diagnostics.get("internal_steps"))
    write_json(out, result)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for a, k in zip(ax, ("gradient", "sign")):
        pts = scans[k]
        a.plot([p["step"] for p in pts], [p["reward"] for p in pts], "o-", label="reward")
        a.plot([p["step"] for p in pts], [p["predicted"] for p in pts], "--", label="linear prediction")
        if k == "sign":
            a.plot([p["step"] for p in fine], [p["reward"] for p in fine], "x", label="tolerances / 4")
        a.set_xlabel(f"step along {'g / |g|inf' if k == 'gradient' else 'sign(g) (Adam step 1)'}")
        a.set_ylabel("reward")
        a.legend()
    fig.suptitle(f"{args.scene} ({args.size}): reward along the attack's first step")
    fig.tight_layout()
    savefig(fig, out.with_suffix(".png"), dpi=110)
    print(f"wrote {out}", file=sys.stderr)
    for k, pts in scans.items():
        print(k, " ".join(f"{p['step']:+.3f}:{p['reward']:.4g}/{p['predicted']:.4g}" for p in pts))
    print("per field", per_field)
    print("projection", cancel)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
