"""Contact physics against theory: a sphere (r 0.121 m, rho 2500, nu 0.3) dropped at 5 m/s on a plane.

Part ``hertz`` (undamped): contact duration and peak force against Hertz's elastic sphere on a rigid
plane (E* = E / (1 - nu^2); delta_max = (15 m v^2 / (16 E* sqrt R))^(2/5), F_max = 4/3 E* sqrt R
delta_max^(3/2), t_c = 2.87 (m^2 / (R E*^2 v))^(1/5)) for E = 6.5e9, 6.5e10, 6.5e11 Pa at the
given tet counts, with the barrier stiffness adaptive (the default) and, where asked, fixed at
multiples of the adaptive one: what sets a small mesh's stiff contact. Contact: the output samples
whose centre-of-mass acceleration exceeds 20 g; force = m |a|; the lowest vertex's smallest height.

Part ``speed`` (damped): the normal restitution against impact speed for one viscosity, and the
slope of log(1 - e) against log v, which Kuwabara & Kono (1987) and Brilliantov et al. (1996) give
as 1/5 for a Kelvin-Voigt sphere at low dissipation. Part ``mesh``: the damped restitution at 5 m/s
against the tet count. Part ``steps``: the damped restitution with fixed steps from 1e-5 to 1e-6 s
against the adaptive default: the viscosity damps the mesh's highest modes, so the damped bounce
converges only where the steps resolve them (periods of tens of microseconds here).

Gravity is off (a pure impact: the rebound speed is the last sample's). The Hertz part samples
every ``--sample`` s (2e-5 by default) to time the contact; the damped parts sample every
``--damped-sample`` s (1e-3) and leave the contact to the adaptive step control, whose steps
(2-15 us in the contact) resolve what the viscosity damps; a 2e-5 s output step caps them at
20 us and under-resolves it. Writes JSON (``--json``) and a PNG beside it.

    python scripts/bench_contact_theory.py --json logs/contact_theory.json
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RADIUS, RHO, NU, G = 0.121, 2500.0, 0.3, 9.8


def hertz(E: float, v: float, m: float) -> dict:
    Es = E / (1.0 - NU**2)
    dmax = (15.0 * m * v * v / (16.0 * Es * math.sqrt(RADIUS))) ** 0.4
    return dict(duration_s=2.87 * (m * m / (RADIUS * Es * Es * v)) ** 0.2,
                peak_force_N=4.0 / 3.0 * Es * math.sqrt(RADIUS) * dmax**1.5, max_compression_m=dmax)


def drop(E: float, tets: int, v: float, sample: float, viscosity: float = 0.0, kappa=None,
         adaptive: bool = True) -> dict:
    from rbadv.scene.outcome import rigid_motion
    from rbadv.sim.drop import drop_simulator
    from rbadv.sim.model import SimOptions
    from rbadv.sim.simulator import Material, Simulator

    height = 2e-3
    approach = (height - 1e-3) / v
    # the contact lasts ~t_c; sample until the sphere has left the plane's dhat again
    m_est = RHO * 4.0 / 3.0 * math.pi * RADIUS**3
    t_c = hertz(E, v, m_est)["duration_s"]
    duration = max(approach + 4.0 * t_c + 20 * sample, 3e-3)
    extra = {} if kappa is None else dict(kappa=kappa)
    if not adaptive:
        extra.update(adaptive=False, min_step=sample)
    opts = SimOptions(h=sample, gravity=None, **extra)
    sim = drop_simulator(target_tets=tets, height=height, speed=v, E=E, nu=NU, rho=RHO, options=opts)
    if viscosity:
        sim = Simulator(sim.model, Material.uniform(sim.model.num_tets, E, NU, RHO, viscosity=viscosity))
    t0 = time.perf_counter()
    tr = sim.rollout(int(math.ceil(duration / sample)))
    wall = time.perf_counter() - t0
    rm = rigid_motion(tr, 0)
    m = float(tr.vertex_masses.sum())
    a = np.diff(rm.lin_vel, axis=0) / np.diff(tr.times)[:, None]
    an = np.linalg.norm(a, axis=1)
    on = an > 20 * G
    zmin = tr.positions[:, :, 2].min(1)
    out = dict(E=E, tets=int(sim.model.num_tets), speed=v, viscosity=viscosity, mass_kg=m, wall_s=wall,
               kappa=float(np.nanmax(tr.diagnostics["kappa"])), restitution=float(rm.lin_vel[-1, 2] / v),
               lowest_vertex_min_m=float(zmin.min()), internal_steps=int(tr.diagnostics["substeps"].sum()),
               dissipated_J=float(tr.diagnostics["dissipated_J"].sum()))
    if on.any():
        out.update(duration_s=float(on.sum() * sample), peak_force_N=float(m * an.max()))
    return out


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 4, figsize=(18, 4))
    for r in result.get("hertz", []):
        lab = f"{r['tets']} tets" + ("" if r.get("kappa_scale") in (None, 1) else f", kappa x{r['kappa_scale']:g}")
        mk = "o" if r.get("kappa_scale") in (None, 1) else "x"
        if "duration_rel" in r:
            ax[0].plot(r["E"], r["duration_rel"], mk, label=lab)
            ax[1].plot(r["E"], r["peak_force_rel"], mk, label=lab)
    for a, t in zip(ax[:2], ("contact duration / Hertz", "peak force / Hertz")):
        a.set_xscale("log")
        a.axhline(1.0, color="grey", ls=":")
        a.axhspan(0.7, 1.3, color="grey", alpha=0.15)
        a.set_xlabel("E [Pa]")
        a.set_title(t)
    h, lab = ax[0].get_legend_handles_labels()
    ax[0].legend(dict(zip(lab, h)).values(), dict(zip(lab, h)).keys(), fontsize=7)
    sp = result.get("speed", {}).get("runs", [])
    if sp:
        v = np.array([r["speed"] for r in sp])
        e = np.array([r["restitution"] for r in sp])
        ax[2].loglog(v, 1 - e, "o-", label="rbadv")
        s = result["speed"].get("slope")
        if s is not None:
            ax[2].loglog(v, (1 - e[0]) * (v / v[0]) ** 0.2, ":", label="v^(1/5)")
        ax[2].set_xlabel("impact speed [m/s]")
        ax[2].set_ylabel("1 - e")
        ax[2].set_title(f"restitution vs speed (eta {result['speed']['viscosity']:g} Pa s, slope {s:.3f})")
        ax[2].legend()
    me = result.get("mesh", {}).get("runs", [])
    st = result.get("steps", {}).get("runs", [])
    if me:
        ax[3].plot([r["tets"] for r in me], [r["restitution"] for r in me], "o-", label="adaptive, by tets (5 m/s)")
    if st:
        fx = [r for r in st if r["kind"] == "fixed"]
        ax3b = ax[3].twiny()
        ax3b.semilogx([r["h"] for r in fx], [r["restitution"] for r in fx], "s--", color="C1",
                      label=f"fixed steps h ({st[0]['tets']} tets)")
        ax3b.axhline(st[0]["restitution"], color="C1", ls=":", label="adaptive default")
        ax3b.set_xlabel("fixed step h [s]")
        ax3b.legend(loc="lower right", fontsize=7)
    ax[3].set_xlabel("tets")
    ax[3].set_ylabel("restitution (damped)")
    ax[3].legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, default=REPO / "logs" / "contact_theory.json")
    ap.add_argument("--tets", default="1500,6000")
    ap.add_argument("--moduli", default="6.5e9,6.5e10,6.5e11")
    ap.add_argument("--kappa-scales", default="", help="extra hertz rows at 1.5k tets: fixed kappa = scale x adaptive")
    ap.add_argument("--sample", type=float, default=2e-5, help="output step [s]")
    ap.add_argument("--speeds", default="0.5,1,2,5,10")
    ap.add_argument("--viscosity", type=float, default=2e5, help="[Pa s] for the speed part")
    ap.add_argument("--speed-tets", type=int, default=1500)
    ap.add_argument("--damped-sample", type=float, default=1e-3, help="output step of the damped parts [s]")
    ap.add_argument("--mesh-tets", default="800,1500,3000,6000,9000")
    ap.add_argument("--fixed-steps", default="1e-5,4e-6,2e-6,1e-6")
    ap.add_argument("--parts", default="hertz,speed,mesh,steps")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    from rbadv.bench.harness import write_json_and_png
    from rbadv.recording.atomic import write_json

    args.json.parent.mkdir(parents=True, exist_ok=True)
    parts = set(args.parts.split(","))
    result = dict(sample_s=args.sample, radius_m=RADIUS, rho=RHO, nu=NU)
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    if "hertz" in parts:
        rows = []
        jobs = [(float(E), int(n), None) for n in args.tets.split(",") for E in args.moduli.split(",")]
        for E, n, ks in tqdm(jobs, desc="hertz", file=sys.stderr):
            r = drop(E, n, 5.0, args.sample)
            th = hertz(E, 5.0, r["mass_kg"])
            r.update(hertz=th, kappa_scale=1)
            if "duration_s" in r:
                r.update(duration_rel=r["duration_s"] / th["duration_s"], peak_force_rel=r["peak_force_N"] / th["peak_force_N"])
            log(f"[hertz] E {E:g} tets {r['tets']}: t_c {r.get('duration_rel')} F {r.get('peak_force_rel')} of Hertz,"
                f" lowest vertex {r['lowest_vertex_min_m']:.3g} m, e {r['restitution']:.4f} ({r['wall_s']:.0f} s)")
            rows.append(r)
            if ks is None and n == min(int(x) for x in args.tets.split(",")):
                for s in [float(x) for x in args.kappa_scales.split(",") if x]:
                    rk = drop(E, n, 5.0, args.sample, kappa=s * r["kappa"])
                    rk.update(hertz=th, kappa_scale=s)
                    if "duration_s" in rk:
                        rk.update(duration_rel=rk["duration_s"] / th["duration_s"],
                                  peak_force_rel=rk["peak_force_N"] / th["peak_force_N"])
                    log(f"[hertz] E {E:g} tets {rk['tets']} kappa x{s:g}: t_c {rk.get('duration_rel')} F"
                        f" {rk.get('peak_force_rel')}, lowest vertex {rk['lowest_vertex_min_m']:.3g} m")
                    rows.append(rk)
            result["hertz"] = rows
            write_json(args.json, result)
    if "speed" in parts:
        runs = []
        for v in tqdm([float(x) for x in args.speeds.split(",")], desc="speed", file=sys.stderr):
            r = drop(6.5e10, args.speed_tets, v, args.damped_sample, viscosity=args.viscosity)
            log(f"[speed] v {v:g}: e {r['restitution']:.4f} ({r['wall_s']:.0f} s)")
            runs.append(r)
            result["speed"] = dict(viscosity=args.viscosity, tets=args.speed_tets, runs=runs)
            write_json(args.json, result)
        v = np.array([r["speed"] for r in runs])
        e = np.array([r["restitution"] for r in runs])
        ok = (e < 1) & (e > 0)
        if ok.sum() >= 2:
            result["speed"]["slope"] = float(np.polyfit(np.log(v[ok]), np.log(1 - e[ok]), 1)[0])
        low = ok & (v <= 2.0)  # the theory's low-speed regime
        if low.sum() >= 2:
            result["speed"]["slope_low"] = float(np.polyfit(np.log(v[low]), np.log(1 - e[low]), 1)[0])
    if "mesh" in parts:
        rows = []
        for n in tqdm([int(x) for x in args.mesh_tets.split(",")], desc="mesh", file=sys.stderr):
            r = drop(6.5e10, n, 5.0, args.damped_sample, viscosity=args.viscosity)
            log(f"[mesh] {r['tets']} tets: e {r['restitution']:.4f} ({r['wall_s']:.0f} s)")
            rows.append(r)
            result["mesh"] = dict(viscosity=args.viscosity, runs=rows)
            write_json(args.json, result)
    if "steps" in parts:
        rows = [dict(drop(6.5e10, args.speed_tets, 5.0, args.damped_sample, viscosity=args.viscosity), kind="adaptive")]
        for h in tqdm([float(x) for x in args.fixed_steps.split(",")], desc="steps", file=sys.stderr):
            r = drop(6.5e10, args.speed_tets, 5.0, h, viscosity=args.viscosity, adaptive=False)
            rows.append(dict(r, kind="fixed", h=h))
            log(f"[steps] fixed h {h:g}: e {r['restitution']:.4f} ({r['wall_s']:.0f} s)")
            result["steps"] = dict(viscosity=args.viscosity, tets=args.speed_tets, runs=rows)
            write_json(args.json, result)
        log(f"[steps] adaptive (output {args.damped_sample:g} s): e {rows[0]['restitution']:.4f}")
    _, png = write_json_and_png(args.json, result, plot)
    log(f"wrote {args.json} and {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
