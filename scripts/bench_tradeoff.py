"""Speed-accuracy study (issue 9): sweep one knob at a time around the defaults.

Cases: the drop test (sphere on a plane), and the construct stage of the ball and the
star (reduced-size meshes by default; ``--size full`` for the paper's). Knobs: time step
h, BDF order, mesh resolution (three sizes), Newton tolerance, dhat, barrier-stiffness
policy, linear-solver backend, contact windows. For each point: wall time, Newton
iterations, and the error against a converged reference (smallest h, finest mesh,
tightest tolerance) in final centre of mass, orientation, post-impact velocity and the
value of the undirected attack objective for a fixed random moment-projected field.
A peer simulator runs the same drop test side by side: an explicit (symplectic Euler)
FEM with penalty contact on the same mesh and material law (``rbadv.bench.explicit_peer``), swept over its step.
Writes logs/tradeoff/tradeoff.json and PNG plots (error vs wall time per knob, Pareto front).
``--ray`` runs every point of the grid (references included) as one Ray Tune trial through
``rbadv.sweep.run_calls`` (the path ``rbadv sweep`` takes; ``--address`` for a cluster) and writes
the same JSON; each point then runs on one thread, so its wall_s is a one-core figure.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from rbadv.bench.explicit_peer import explicit_peer

DEFAULTS = dict(h=0.01, bdf_order=2, newton_tol=1e-5, dhat=1e-3, kappa="adaptive", linear_solver="auto",
                contact_window=False, size=1.0)
SWEEPS = dict(
    h=[0.02, 0.01, 0.005],
    bdf_order=[1, 2],
    size=[0.5, 1.0, 2.0],
    newton_tol=[1e-3, 1e-4, 1e-5],
    dhat=[3e-3, 1e-3, 3e-4],
    kappa=["adaptive", 1e4, 1e7],
    linear_solver=["cholmod", "cholespy", "scipy"],
    contact_window=[False, True],
)


def _case_model(case: str, knobs: dict, base_tets: int):
    """(StageModel-like object with .model/.material(which, field)/.steps, duration)."""
    from rbadv.sim.model import SimOptions

    opts = dict(h=knobs["h"], bdf_order=knobs["bdf_order"], newton_tol=knobs["newton_tol"], dhat=knobs["dhat"],
                kappa=knobs["kappa"], linear_solver=knobs["linear_solver"], contact_window=knobs["contact_window"],
                max_newton_iterations=200)
    tets = int(base_tets * knobs["size"])
    if case == "drop":
        from rbadv.sim.drop import drop_simulator

        sim = drop_simulator(target_tets=tets, options=SimOptions(**opts))
        return sim, int(round(0.25 / knobs["h"]))
    from rbadv.scene import load_scene
    from rbadv.scene.build import build_stage
    from rbadv.scene.build import template_mesh  # noqa: F401

    scene = load_scene(case)
    tmpl = scene.attacked_template
    scene.templates[tmpl].small_mesh = dict(target_tets=tets)
    sm = build_stage(scene, "construct", size="small", options=opts)
    sm._knob_h = knobs["h"]
    return sm, int(round(scene.construct.duration / knobs["h"]))


def _run(case: str, knobs: dict, base_tets: int, seed: int = 0) -> dict:
    from rbadv.runtime.errors import SimulationError
    from rbadv.scene.outcome import rigid_motion

    obj, steps = _case_model(case, knobs, base_tets)
    out = dict(knobs=knobs, case=case)
    sims = {}
    if case == "drop":
        sims["reference"] = obj
    else:
        from rbadv.field.material_field import MaterialField
        from rbadv.moments.matrix import moments
        from rbadv.moments.projection import project_material_field

        sims["reference"] = obj.simulator("reference")
        body = obj.bodies[0]
        T = body.mesh.num_tets
        ref = obj.scene.templates[body.instance.template].reference
        bounds = obj.scene.bounds
        rnd = MaterialField.random(T, bounds, seed=seed)
        m_ref = moments(body.mesh.vertices, body.mesh.tets, ref.rho * body.mesh.volumes)
        field, _ = project_material_field(rnd, body.mesh.vertices, body.mesh.tets, bounds, m_ref)
        sims["adversarial"] = obj.simulator("adversarial", field)
    res = {}
    t0 = time.perf_counter()
    try:
        for k, sim in sims.items():
            tr = sim.rollout(steps)
            rm = rigid_motion(tr, 0)
            res[k] = dict(com=rm.com[-1], quat=rm.quat[-1], vel=rm.lin_vel[-1], com_path=rm.com,
                          iters=int(tr.diagnostics["newton_iterations"].sum()), n=len(rm.com))
    except SimulationError as e:
        out.update(failed=str(e))
        return out
    out["wall_s"] = time.perf_counter() - t0
    out["newton_iterations"] = sum(r["iters"] for r in res.values())
    r = res["reference"]
    out["final_com"] = r["com"].tolist()
    out["final_quat"] = r["quat"].tolist()
    out["final_vel"] = r["vel"].tolist()
    if "adversarial" in res:
        a = res["adversarial"]
        out["objective"] = float(np.sum((a["com_path"] - r["com_path"]) ** 2) * knobs["h"])
    return out


def _errors(p: dict, ref: dict) -> dict:
    if "failed" in p or "failed" in ref:
        return {}
    qa, qb = np.asarray(p["final_quat"]), np.asarray(ref["final_quat"])
    e = dict(com_m=float(np.linalg.norm(np.subtract(p["final_com"], ref["final_com"]))),
             orientation_deg=float(np.degrees(2 * np.arccos(min(1.0, abs(float(qa @ qb)))))),
             velocity_mps=float(np.linalg.norm(np.subtract(p["final_vel"], ref["final_vel"]))))
    if "objective" in p:
        e["objective_rel"] = abs(p["objective"] - ref["objective"]) / max(abs(ref["objective"]), 1e-300)
    return e


def drop_convergence(base_tets: int, hs, orders=(1, 2)) -> list[dict]:
    """The drop test at small h: where does the implicit simulator's bounce converge?

    A 65 GPa sphere's contact lasts ~5e-4 s (Hertz), far below the default h; the rebound of
    a one-step contact is then set by the integrator (BDF-2's multistep velocity, BDF-1's
    dissipation), not by the material. Returns per (order, h): wall time, Newton iterations,
    final com / velocity and the normal restitution (largest com rebound speed / 5 m/s)."""
    from rbadv.runtime.errors import SimulationError
    from rbadv.scene.outcome import rigid_motion
    from rbadv.sim.drop import drop_simulator
    from rbadv.sim.model import SimOptions

    out = []
    for order in orders:
        for h in hs:
            sim = drop_simulator(target_tets=base_tets, options=SimOptions(h=h, bdf_order=order))
            steps = int(round(0.25 / h))
            t0 = time.perf_counter()
            try:
                tr = sim.rollout(steps)
            except SimulationError as e:
                out.append(dict(bdf_order=order, h=h, failed=str(e)[:200], wall_s=time.perf_counter() - t0))
                continue
            rm = rigid_motion(tr, 0)
            out.append(dict(bdf_order=order, h=h, steps=steps, wall_s=time.perf_counter() - t0,
                            newton_iterations=int(tr.diagnostics["newton_iterations"].sum()),
                            final_com=rm.com[-1].tolist(), final_vel=rm.lin_vel[-1].tolist(),
                            restitution=float(rm.lin_vel[:, 2].max()) / 5.0))
            print(f"[drop convergence] BDF-{order} h={h:g}: {out[-1]['wall_s']:.1f} s, "
                  f"e = {out[-1]['restitution']:.3f}", file=sys.stderr)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="drop,star,ball")
    ap.add_argument("--knobs", default=",".join(SWEEPS))
    ap.add_argument("--tets", type=int, default=800, help="base tet count (the size knob scales it)")
    ap.add_argument("--out", type=Path, default=Path("logs/tradeoff"))
    ap.add_argument("--merge", action="store_true",
                    help="keep the cases already in OUT/tradeoff.json and add (or replace) the ones run now")
    ap.add_argument("--peer", action="store_true", help="also run the explicit peer on the drop test")
    ap.add_argument("--convergence", type=float, nargs="*", default=None, metavar="H",
                    help="also run the drop test at these h (BDF-1 and BDF-2) and compare with the explicit peer")
    ap.add_argument("--peer-dt", type=float, nargs="+", default=[2e-6, 1e-6],
                    help="explicit peer steps [s] (stable below ~3e-6 s for 1.5 cm tets at 65 GPa)")
    ap.add_argument("--ray", action="store_true",
                    help="run the grid's points (references included) as Ray Tune trials, one core each")
    ap.add_argument("--address", default=None, help="with --ray: the Ray cluster (default: start Ray here)")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    from rbadv.sim.linear import available_backends

    args.out.mkdir(parents=True, exist_ok=True)
    avail = available_backends()
    result = dict(defaults=DEFAULTS, sweeps={}, references={}, base_tets=args.tets, backends=avail)
    old = args.out / "tradeoff.json"
    if args.merge and old.exists():
        prev = json.loads(old.read_text())
        if prev.get("base_tets") != args.tets:
            raise SystemExit(f"--merge: {old} was made with --tets {prev.get('base_tets')}, not {args.tets}")
        for key in ("sweeps", "references"):
            result[key].update(prev.get(key, {}))
        for key in ("peer_explicit_drop", "peer_summary"):
            if key in prev:
                result[key] = prev[key]
    knobs = [k for k in args.knobs.split(",") if k]
    cases = [c for c in args.cases.split(",") if c]
    ref_knobs = dict(DEFAULTS, h=min(SWEEPS["h"]) / 2, newton_tol=1e-7, size=max(SWEEPS["size"]))
    todo = [(k, v) for k in knobs for v in SWEEPS[k] if not (k == "linear_solver" and v not in avail)]
    ran = _run_on_ray(cases, ref_knobs, todo, args) if args.ray else None
    for case in cases:
        print(f"[{case}] reference {ref_knobs}", file=sys.stderr)
        ref = ran[(case, None, None)] if ran else _run(case, ref_knobs, args.tets)
        result["references"][case] = ref
        pts = []
        for k, v in (todo if ran else tqdm(todo, desc=case, file=sys.stderr)):
            p = ran[(case, k, json.dumps(v))] if ran else _run(case, dict(DEFAULTS, **{k: v}), args.tets)
            p["knob"] = k
            p["value"] = v
            p["errors"] = _errors(p, ref)
            pts.append(p)
        result["sweeps"][case] = pts
        _write(result, args.out)  # after every case: a long sweep that is cut keeps what it did
    if args.peer:
        ref = result["references"].get("drop") or _run("drop", dict(DEFAULTS, h=0.0025, newton_tol=1e-7, size=2.0),
                                                        args.tets)
        peer = []
        for dt in args.peer_dt:
            p = explicit_peer(args.tets, dt)
            if "final_com" in p:
                p["errors"] = dict(com_m=float(np.linalg.norm(np.subtract(p["final_com"], ref["final_com"]))),
                                   velocity_mps=float(np.linalg.norm(np.subtract(p["final_vel"], ref["final_vel"]))))
            peer.append(p)
            print(f"[peer explicit] dt={dt:g}: {p.get('wall_s', 0):.1f} s, {p.get('errors')}", file=sys.stderr)
        result["peer_explicit_drop"] = peer
    if args.convergence:
        result["drop_convergence"] = drop_convergence(args.tets, args.convergence)
    peer_ok = [p for p in result.get("peer_explicit_drop", []) if "final_com" in p]
    if peer_ok and result.get("drop_convergence"):
        best = min(peer_ok, key=lambda p: p["dt"])  # the converged answer: finest explicit step
        for c in result["drop_convergence"]:
            if "final_com" in c:
                c["errors_vs_explicit"] = dict(
                    com_m=float(np.linalg.norm(np.subtract(c["final_com"], best["final_com"]))),
                    velocity_mps=float(np.linalg.norm(np.subtract(c["final_vel"], best["final_vel"]))),
                    restitution=abs(c["restitution"] - best["restitution"]))
        for p in peer_ok:
            p["errors_vs_finest"] = dict(com_m=float(np.linalg.norm(np.subtract(p["final_com"], best["final_com"]))))
        result["peer_summary"] = _peer_summary(result["drop_convergence"], peer_ok, best)
    clean = _write(result, args.out)
    for case, pts in clean["sweeps"].items():
        print(f"\n{case}: knob value wall_s newton com_err_m orient_err_deg vel_err objective_rel")
        for p in pts:
            e = p.get("errors", {})
            print(f"  {p['knob']:>15} {str(p['value']):>9} {p.get('wall_s', float('nan')):8.2f} "
                  f"{p.get('newton_iterations', '-'):>6} {e.get('com_m', float('nan')):.2e} "
                  f"{e.get('orientation_deg', float('nan')):.2e} {e.get('velocity_mps', float('nan')):.2e} "
                  f"{e.get('objective_rel', float('nan')):.2e} {p.get('failed', '')[:60]}")
    print(f"wrote {args.out / 'tradeoff.json'}", file=sys.stderr)
    return 0


def _run_on_ray(cases, ref_knobs: dict, todo: list, args) -> dict:
    """Every (case, reference or knob point) of the grid as one Ray Tune trial; returns
    {(case, knob, json(value)): _run's dict} ((case, None, None) for the reference), JSON
    round-tripped as the sequential path's _write does."""
    from rbadv.sweep import run_calls

    keys, calls = [], []
    for case in cases:
        keys.append((case, None, None))
        calls.append(dict(case=case, knobs=ref_knobs, base_tets=args.tets))
        for k, v in todo:
            keys.append((case, k, json.dumps(v)))
            calls.append(dict(case=case, knobs=dict(DEFAULTS, **{k: v}), base_tets=args.tets))
    names = [f"{c}-reference" if k is None else f"{c}-{k}={json.loads(v)}" for c, k, v in keys]
    print(f"[ray] {len(calls)} points of the grid as Ray Tune trials", file=sys.stderr)
    results = run_calls(_run, calls, storage=(args.out / "ray").resolve(), names=names, address=args.address)
    return dict(zip(keys, results))


def _peer_summary(conv: list[dict], peer: list[dict], best: dict) -> dict:
    """Wall time each simulator needs to bring the final com within a tolerance of the
    converged (finest explicit) answer: the cheapest run that does, per tolerance."""
    rows = {}
    for tol in (1e-1, 3e-2, 1e-2, 3e-3):
        row = {}
        for order in (1, 2):
            ok = [c for c in conv if c.get("bdf_order") == order and "errors_vs_explicit" in c
                  and c["errors_vs_explicit"]["com_m"] <= tol]
            row[f"implicit_bdf{order}"] = min(ok, key=lambda c: c["wall_s"])["wall_s"] if ok else None
            row[f"implicit_bdf{order}_h"] = min(ok, key=lambda c: c["wall_s"])["h"] if ok else None
        okp = [p for p in peer if p is not best and p["errors_vs_finest"]["com_m"] <= tol]
        row["explicit"] = min(okp, key=lambda p: p["wall_s"])["wall_s"] if okp else None
        row["explicit_dt"] = min(okp, key=lambda p: p["wall_s"])["dt"] if okp else None
        rows[f"{tol:g}"] = row
    return dict(converged=dict(dt=best["dt"], restitution=best["restitution"], final_com=best["final_com"]),
                wall_s_to_reach_com_error_m=rows)


def _write(result: dict, out: Path) -> dict:
    clean = json.loads(json.dumps(result, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    (out / "tradeoff.json").write_text(json.dumps(clean, indent=1))
    _plots(clean, out)
    return clean


def _plots(res: dict, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conv = [c for c in res.get("drop_convergence", []) if "errors_vs_explicit" in c]
    if conv:
        peer = [p for p in res.get("peer_explicit_drop", []) if "final_com" in p]
        peer_err = [p for p in peer if p.get("errors_vs_finest", {}).get("com_m", 0) > 0]  # not the finest itself
        fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
        for order in (1, 2):
            cs = sorted((c for c in conv if c["bdf_order"] == order), key=lambda c: c["h"])
            ax[0].semilogx([c["h"] for c in cs], [c["restitution"] for c in cs], "o-", label=f"implicit BDF-{order}")
            ax[1].loglog([c["wall_s"] for c in cs], [max(c["errors_vs_explicit"]["com_m"], 1e-9) for c in cs], "o-",
                         label=f"implicit BDF-{order}")
            for c in cs:
                ax[1].annotate(f"h={c['h']:g}", (c["wall_s"], max(c["errors_vs_explicit"]["com_m"], 1e-9)), fontsize=6)
        for p in peer:
            ax[0].axhline(p["restitution"], color="k", ls=":", lw=0.8)
        if peer:
            ax[0].axhline(peer[-1]["restitution"], color="k", ls=":", lw=0.8, label="explicit peer (converged)")
            ax[1].loglog([p["wall_s"] for p in peer_err], [p["errors_vs_finest"]["com_m"] for p in peer_err], "ks",
                         label=f"explicit peer (vs its dt = {min(q['dt'] for q in peer):g} s)")
        ax[0].set_xlabel("h [s]")
        ax[0].set_ylabel("normal restitution of the drop")
        ax[0].set_title("drop: restitution vs time step")
        ax[0].legend(fontsize=7)
        ax[1].set_xlabel("wall time [s]")
        ax[1].set_ylabel("final com error vs converged explicit [m]")
        ax[1].set_title("drop: error vs wall time, implicit and explicit")
        ax[1].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "tradeoff_drop_convergence.png", dpi=90)
        plt.close(fig)

    for case, pts in res["sweeps"].items():
        fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
        good = [p for p in pts if p.get("errors")]
        for knob in sorted({p["knob"] for p in good}):
            ps = [p for p in good if p["knob"] == knob]
            ax[0].loglog([p["wall_s"] for p in ps], [max(p["errors"]["com_m"], 1e-12) for p in ps], "o-", label=knob)
            for p in ps:
                ax[0].annotate(str(p["value"]), (p["wall_s"], max(p["errors"]["com_m"], 1e-12)), fontsize=6)
        ax[0].set_xlabel("wall time [s]")
        ax[0].set_ylabel("final centre-of-mass error [m]")
        ax[0].legend(fontsize=7)
        ax[0].set_title(f"{case}: error vs time per knob")
        w = np.array([p["wall_s"] for p in good])
        e = np.array([max(p["errors"]["com_m"], 1e-12) for p in good])
        order = np.argsort(w)
        front, best = [], np.inf
        for i in order:
            if e[i] < best:
                best = e[i]
                front.append(i)
        ax[1].loglog(w, e, "o", alpha=0.4)
        ax[1].loglog(w[front], e[front], "r-o", label="Pareto front")
        for i in front:
            ax[1].annotate(f"{good[i]['knob']}={good[i]['value']}", (w[i], e[i]), fontsize=6)
        ax[1].set_xlabel("wall time [s]")
        ax[1].set_ylabel("final centre-of-mass error [m]")
        ax[1].legend()
        fig.tight_layout()
        fig.savefig(out / f"tradeoff_{case}.png", dpi=90)
        plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
