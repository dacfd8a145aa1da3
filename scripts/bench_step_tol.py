"""Resolved impacts: the drop test's accuracy and cost as functions of ``step_tol`` and h.

A sphere (stable Neo-Hookean, E = 65 GPa) dropped at 5 m/s onto a plane, 0.25 s, output
samples every h. Adaptive runs over ``--tols`` at each output step in ``--hs``; plain fixed
steps at each h; the converged answer is the adaptive run at the smallest tolerance (its
internal steps resolve the contact, so the output h does not enter); the explicit peer
(``rbadv.bench.explicit_peer``, symplectic Euler at 2 us) read off the same 10 ms samples
as a check from another integrator. Per run: restitution of the first impact (parabolas
meeting, ``rbadv.bench.impacts.restitution``), the sampled rebound speed / 5 m/s (the peer's measure),
final centre of mass, wall time, internal steps, Newton iterations. Writes JSON and a PNG:

    python scripts/bench_step_tol.py --json logs/step_tol/drop.json
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from rbadv.bench.explicit_peer import explicit_peer
from rbadv.bench.impacts import restitution

REPO = Path(__file__).resolve().parents[1]

TOLS = (6.4e-2, 1.6e-2, 4e-3, 1e-3, 2.5e-4)
HS = (1e-2, 2.5e-3)
CONVERGED_TOL = 1.5e-5


def run(tets: int, h: float, duration: float, **opts) -> dict:
    from rbadv.scene.outcome import rigid_motion
    from rbadv.sim.drop import drop_simulator
    from rbadv.sim.model import SimOptions

    sim = drop_simulator(target_tets=tets, options=SimOptions(h=h, **opts))
    steps = int(round(duration / h))
    t0 = time.perf_counter()
    tr = sim.rollout(steps)
    wall = time.perf_counter() - t0
    rm = rigid_motion(tr, 0)
    d = tr.diagnostics
    every = max(1, int(round(0.01 / h)))
    return dict(h=h, wall_s=wall, restitution=restitution(rm, (0.0, 0.0, -9.8)),
                restitution_sampled=float(rm.lin_vel[::every, 2].max()) / 5.0,
                final_com=rm.com[-1].tolist(), internal_steps=int(d["substeps"].sum()),
                newton_iterations=int(d["newton_iterations"].sum()), **opts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tets", type=int, default=300)
    ap.add_argument("--duration", type=float, default=0.25)
    ap.add_argument("--tols", type=float, nargs="+", default=list(TOLS))
    ap.add_argument("--hs", type=float, nargs="+", default=list(HS))
    ap.add_argument("--peer-dt", type=float, default=2e-6, help="explicit peer step [s] (0: skip the peer, ~20 min at 2e-6)")
    ap.add_argument("--json", type=Path, default=REPO / "logs" / "step_tol" / "drop.json")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    from rbadv.recording.atomic import savefig, write_json
    from rbadv.runtime.threads import apply_thread_policy

    apply_thread_policy()
    h0 = max(args.hs)
    todo = [("adaptive", h, t) for h in args.hs for t in args.tols] + [("plain", h, None) for h in args.hs]
    ref = run(args.tets, h0, args.duration, step_tol=CONVERGED_TOL, newton_tol=1e-7)
    runs = []
    for kind, h, tol in tqdm(todo, desc="drop", file=sys.stderr):
        r = run(args.tets, h, args.duration, **(dict(step_tol=tol) if kind == "adaptive" else dict(adaptive=False)))
        r["kind"] = kind
        r["restitution_rel_err"] = abs(r["restitution"] - ref["restitution"]) / ref["restitution"]
        r["com_err_m"] = float(np.linalg.norm(np.subtract(r["final_com"], ref["final_com"])))
        runs.append(r)
    result = dict(tets=args.tets, duration_s=args.duration, converged=ref, runs=runs, explicit_peer=None)
    peer = explicit_peer(args.tets, args.peer_dt, duration=args.duration, sample_dt=0.01) if args.peer_dt > 0 else None
    if peer is not None:
        result["explicit_peer"] = dict(
            dt=args.peer_dt, restitution_sampled=peer["restitution_sampled"],
            final_com=list(map(float, peer["final_com"])), wall_s=peer["wall_s"],
            com_diff_to_converged_m=float(np.linalg.norm(np.subtract(peer["final_com"], ref["final_com"]))),
            restitution_sampled_rel_diff=abs(peer["restitution_sampled"] - ref["restitution_sampled"])
            / ref["restitution_sampled"])
    write_json(args.json, result)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    for h in args.hs:
        pts = [r for r in runs if r["kind"] == "adaptive" and r["h"] == h]
        ax[0].loglog([r["step_tol"] for r in pts], [max(r["restitution_rel_err"], 1e-6) for r in pts], "o-",
                     label=f"adaptive, h = {h:g} s")
        ax[1].loglog([r["wall_s"] for r in pts], [max(r["com_err_m"], 1e-7) for r in pts], "o-",
                     label=f"adaptive, h = {h:g} s")
        p = next(r for r in runs if r["kind"] == "plain" and r["h"] == h)
        ax[0].axhline(p["restitution_rel_err"], ls="--", lw=0.8, color="k" if h == h0 else "gray",
                      label=f"plain h = {h:g} s")
        ax[1].loglog([p["wall_s"]], [max(p["com_err_m"], 1e-7)], "s", label=f"plain h = {h:g} s")
    ax[0].set_xlabel("step_tol")
    ax[0].set_ylabel("restitution error vs converged")
    ax[0].legend(fontsize=7)
    ax[1].set_xlabel("wall time [s]")
    ax[1].set_ylabel("final com error vs converged [m]")
    ax[1].legend(fontsize=7)
    fig.suptitle(f"drop test, {args.tets} tets, converged e = {ref['restitution']:.4f} "
                 f"(step_tol {CONVERGED_TOL:g})"
                 + ("" if peer is None else f"; explicit peer sampled e = {peer['restitution_sampled']:.4f}"))
    fig.tight_layout()
    savefig(fig, args.json.with_suffix(".png"), dpi=110)
    print(f"converged: e = {ref['restitution']:.4f} sampled {ref['restitution_sampled']:.4f} "
          f"com {np.round(ref['final_com'], 4)} ({ref['wall_s']:.1f} s)")
    for r in runs:
        print(f"{r['kind']:8s} h={r['h']:g} tol={r.get('step_tol', '-')!s:8s} e={r['restitution']:.4f} "
              f"err={r['restitution_rel_err']:.2e} com_err={r['com_err_m'] * 1e3:.2f} mm "
              f"wall={r['wall_s']:.2f} s steps={r['internal_steps']}")
    if peer is not None:
        print(f"explicit peer: sampled e = {peer['restitution_sampled']:.4f}, com diff "
              f"{result['explicit_peer']['com_diff_to_converged_m'] * 1e3:.2f} mm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
