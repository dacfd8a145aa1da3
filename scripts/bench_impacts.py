"""Resolved impacts: is every scene's first impact converged at the default step control?

For every scene (``--size small`` by default) the construct stage runs with the reference and
the stiff material three ways: at the defaults (adaptive contact stepping), with every adaptive
tolerance tightened 4x (``step_tol`` and ``newton_tol`` / 4), and with plain fixed steps of h
(the cost of accuracy). Per run: the measured body's normal restitution, final centre of mass
and orientation, the largest gain of mechanical energy, wall time. With the scene's material
damping (``damping``: the measured body's viscosity) the energy gain counts the dissipated energy
back in, and ``spin`` checks that the damping spares rigid motion: the measured body alone,
spinning at 20 rad/s (and 3 rad/s about a second axis) for 1 s at the scene's h without gravity,
damped against undamped (its kinetic energy's largest relative difference, and the dissipated
share of it). The drop test runs against
the explicit peer's converged answer (``rbadv.bench.explicit_peer``), both read off the same
10 ms samples. Writes JSON (``--json``) and a PNG beside it.

    python scripts/bench_impacts.py --json logs/bench_impacts.json

Targets (read from the JSON, not asserted): default vs fine <= 1 % in restitution, <= 5 mm in
final com, <= 1 deg in final orientation; drop within 1 % / 1 cm of the explicit peer;
max_energy_gain <= 1e-3 (frictionless scenes without driven bodies); spin within 1e-6.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from rbadv.bench.impacts import MEASURED, run_stage

REPO = Path(__file__).resolve().parents[1]

SCENES = ("ball", "star", "bunny", "cubes", "bat")


def _angle_deg(qa, qb) -> float:
    return float(np.degrees(2 * np.arccos(min(1.0, abs(float(np.asarray(qa) @ np.asarray(qb)))))))


def damping_of(scene, material: str) -> dict:
    """The measured body's viscosity under ``material`` [Pa s]."""
    from rbadv.scene.schema import stiff_viscosity

    t = scene.templates[MEASURED.get(scene.name, scene.attacked_template)]
    eta = stiff_viscosity(t, scene.stiff) if material == "stiff" else t.reference.viscosity
    return dict(body=t.name, viscosity=float(eta), unit="Pa s")


def spin_case(scene, size: str, material: str, omega: float = 20.0, duration: float = 1.0) -> dict:
    """The measured body alone, spinning free: damped against undamped kinetic energy."""
    from rbadv.scene.build import template_mesh
    from rbadv.sim.model import BodySpec, SimOptions, build_model
    from rbadv.sim.simulator import Material, Simulator

    t = scene.templates[MEASURED.get(scene.name, scene.attacked_template)]
    m = template_mesh(scene, t.name, size)
    eta = damping_of(scene, material)["viscosity"]
    if eta == 0:
        return dict(skipped="undamped")
    u = scene.stiff if material == "stiff" else t.reference
    h = scene.construct.h
    model = build_model([BodySpec(t.name, m, angular_velocity=np.array([0.0, 3.0, omega]))],
                        options=SimOptions(h=h, gravity=None, newton_tol=1e-9))
    out = {}
    for key, visc in (("undamped", 0.0), ("damped", eta)):
        sim = Simulator(model, Material.uniform(m.num_tets, u.E, u.nu, u.rho, viscosity=visc))
        t0 = time.perf_counter()
        tr = sim.rollout(int(round(duration / h)))
        out[key] = (np.array([sim.kinetic_energy(v) for v in tr.velocities]), tr.diagnostics["dissipated_J"].sum(),
                    time.perf_counter() - t0)
    k0, k1 = out["undamped"][0], out["damped"][0]
    return dict(omega=omega, duration_s=duration, h=h, ke_initial_J=float(k1[0]),
                ke_rel_diff_damped_vs_undamped=float(np.abs(k1 - k0).max() / k0[0]),
                dissipated_fraction=float(out["damped"][1] / k1[0]),
                integrator_ke_change=float((k0[-1] - k0[0]) / k0[0]), wall_s=out["damped"][2])


def scene_case(name: str, size: str, material: str) -> dict:
    from rbadv.scene import load_scene
    from rbadv.sim.model import SimOptions

    scene = load_scene(name)
    st = scene.construct
    tol = st.step_tol if st.step_tol is not None else scene.step_tol
    ntol = st.newton_tol if st.newton_tol is not None else scene.newton_tol
    runs = dict(default=run_stage(scene, size, material, {}),
                fine=run_stage(scene, size, material, dict(step_tol=tol / 4, newton_tol=ntol / 4)),
                plain=run_stage(scene, size, material, dict(adaptive=False)))
    out = dict(runs=runs, step_tol=tol, default_step_tol=SimOptions().step_tol, damping=damping_of(scene, material),
               spin=spin_case(scene, size, material))
    a, b = runs["default"], runs["fine"]
    out["wall_default_s"] = a.get("wall_s")
    out["wall_fine_s"] = b.get("wall_s")
    out["wall_plain_h_s"] = runs["plain"].get("wall_s")
    if "failed" in a or "failed" in b:
        out["failed"] = a.get("failed") or b.get("failed")
        return out
    out["restitution_default"] = a["restitution"]
    out["restitution_fine"] = b["restitution"]
    out["restitution_plain_h"] = runs["plain"].get("restitution")
    out["restitution_rel_diff"] = abs(a["restitution"] - b["restitution"]) / abs(b["restitution"])
    out["com_end_diff_m"] = float(np.linalg.norm(np.subtract(a["final_com"], b["final_com"])))
    out["rotation_end_diff_deg"] = _angle_deg(a["final_quat"], b["final_quat"])
    driven = any(i.swing is not None for i in scene.construct.bodies)
    out["max_energy_gain"] = None if driven or scene.construct.friction > 0 else max(a["energy_gain"], b["energy_gain"])
    # (mechanical + dissipated energy) above its start, relative to the largest kinetic energy
    out["max_energy_gain_ke"] = (None if driven or scene.construct.friction > 0
                                 else max(a["energy_gain_ke"], b["energy_gain_ke"]))
    return out


def drop_case(tets: int, peer_dt: float) -> dict:
    from rbadv.bench.explicit_peer import explicit_peer
    from rbadv.scene.outcome import rigid_motion
    from rbadv.sim.drop import drop_simulator
    from rbadv.sim.model import SimOptions

    sim = drop_simulator(target_tets=tets, options=SimOptions(h=0.01))
    t0 = time.perf_counter()
    tr = sim.rollout(25)
    wall = time.perf_counter() - t0
    rm = rigid_motion(tr, 0)
    peer = explicit_peer(tets, peer_dt, sample_dt=0.01)
    e = float(rm.lin_vel[:, 2].max()) / 5.0
    return dict(restitution=e, restitution_explicit=peer["restitution_sampled"],
                restitution_rel_diff=abs(e - peer["restitution_sampled"]) / peer["restitution_sampled"],
                com_error_vs_explicit_m=float(np.linalg.norm(rm.com[-1] - np.asarray(peer["final_com"]))),
                wall_s=wall, explicit_wall_s=peer["wall_s"], explicit_dt=peer_dt, tets=tets,
                internal_steps=int(tr.diagnostics["substeps"].sum()))


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(s, m, r) for s, ms in result["scenes"].items() for m, r in ms.items() if "restitution_default" in r]
    fig, ax = plt.subplots(1, 2, figsize=(12, 4))
    x = np.arange(len(rows))
    for k, (key, lab) in enumerate((("restitution_plain_h", "plain h"), ("restitution_default", "default"),
                                    ("restitution_fine", "fine (tol / 4)"))):
        ax[0].bar(x + (k - 1) * 0.27, [r.get(key) or 0 for _, _, r in rows], 0.27, label=lab)
    ax[0].set_xticks(x, [f"{s}\n{m}" for s, m, _ in rows], fontsize=8)
    ax[0].set_ylabel("restitution of the first impact")
    ax[0].legend()
    for k, (key, lab) in enumerate((("wall_plain_h_s", "plain h"), ("wall_default_s", "default"),
                                    ("wall_fine_s", "fine"))):
        ax[1].bar(x + (k - 1) * 0.27, [r.get(key) or 0 for _, _, r in rows], 0.27, label=lab)
    ax[1].set_xticks(x, [f"{s}\n{m}" for s, m, _ in rows], fontsize=8)
    ax[1].set_ylabel("wall time [s]")
    ax[1].set_yscale("log")
    ax[1].legend()
    fig.suptitle(f"construct stages, --size {result['size']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=REPO / "logs" / "bench_impacts.json")
    ap.add_argument("--size", default="small", choices=("small", "full"))
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--materials", default="reference,stiff")
    ap.add_argument("--drop-tets", type=int, default=300)
    ap.add_argument("--peer-dt", type=float, default=2e-6, help="explicit peer step [s] (its converged answer)")
    ap.add_argument("--no-drop", action="store_true")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    from rbadv.bench.harness import write_json_and_png
    from rbadv.recording.atomic import write_json

    result = dict(size=args.size, scenes={})
    todo = [(s, m) for s in args.scenes.split(",") if s for m in args.materials.split(",") if m]
    for s, m in tqdm(todo, desc="impacts", file=sys.stderr):
        r = scene_case(s, args.size, m)
        result["scenes"].setdefault(s, {})[m] = r
        print(f"[{s} {m}] e default {r.get('restitution_default')} fine {r.get('restitution_fine')} plain "
              f"{r.get('restitution_plain_h')} com diff {r.get('com_end_diff_m')} rot diff "
              f"{r.get('rotation_end_diff_deg')} gain {r.get('max_energy_gain')} wall {r.get('wall_default_s')} / "
              f"{r.get('wall_fine_s')} / {r.get('wall_plain_h_s')} damping {r['damping']['viscosity']:g} Pa s spin"
              f" {r['spin'].get('ke_rel_diff_damped_vs_undamped')} {r.get('failed', '')}", file=sys.stderr, flush=True)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_json(args.json, result)
    if not args.no_drop:
        result["drop"] = drop_case(args.drop_tets, args.peer_dt)
        print(f"[drop] {result['drop']}", file=sys.stderr)
    _, png = write_json_and_png(args.json, result, plot)
    print(f"wrote {args.json} and {png}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
