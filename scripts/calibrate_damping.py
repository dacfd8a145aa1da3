"""The viscosity that gives a scene's first impact a target restitution (what a scene file states).

For each scene, bisection in log(eta) on the construct stage's first-impact normal restitution of
the reference material (``rbadv.bench.impacts.restitution``, the same reading as the impact benchmark),
at the scene's step control; then the stiff baseline's viscosity that gives the reference's
measured restitution (its rule, ``schema.stiff_viscosity``, is run and recorded too). The two
values are what a scene states as ``reference.viscosity`` and ``stiff_viscosity``. Writes JSON
(``--json``) and a PNG of restitution against viscosity beside it.

    python scripts/calibrate_damping.py --scenes ball --targets 0.8 --json logs/calibrate_damping.json
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

from rbadv.bench.impacts import MEASURED, run_stage

REPO = Path(__file__).resolve().parents[1]


def with_viscosity(scene, template: str, eta: float, stiff_eta: float | None = None):
    t = scene.templates[template]
    ref = dataclasses.replace(t.reference, viscosity=float(eta))
    t = dataclasses.replace(t, reference=ref, stiff_viscosity=stiff_eta)
    return dataclasses.replace(scene, templates={**scene.templates, template: t})


def bisect(e_of, target: float, lo: float, hi: float, iterations: int):
    """log-bisection of a decreasing e(eta) for e = target in [lo, hi]: (eta, None) or (None, why)."""
    e_lo, e_hi = e_of(lo), e_of(hi)
    if not (e_lo > target > e_hi):
        return None, f"target {target:.4g} not bracketed: e({lo:g}) = {e_lo}, e({hi:g}) = {e_hi}"
    a, b = math.log(lo), math.log(hi)
    for _ in range(iterations):
        m = 0.5 * (a + b)
        if e_of(math.exp(m)) > target:
            a = m
        else:
            b = m
    return math.exp(0.5 * (a + b)), None


def calibrate(name: str, target: float, size: str, lo: float, hi: float, iterations: int, log) -> dict:
    """The reference's viscosity for ``target``, then the stiff baseline's for the reference's
    measured restitution (starting from ``schema.stiff_viscosity``'s rule, which the barrier's
    compliance makes too lossy for E = 1e13)."""
    from rbadv.scene import load_scene
    from rbadv.scene.schema import stiff_viscosity

    scene = load_scene(name)
    template = MEASURED.get(name, scene.attacked_template)
    samples = []

    def runner(material, eta_ref):
        def e_of(eta):
            sc = with_viscosity(scene, template, eta_ref if material == "stiff" else eta,
                                eta if material == "stiff" else None)
            r = run_stage(sc, size, material, {})
            samples.append(dict(material=material, viscosity=eta, restitution=r.get("restitution"),
                                wall_s=r.get("wall_s"), failed=r.get("failed")))
            log(f"[{name} {material}] eta {eta:.4g} Pa s: e = {r.get('restitution')} ({r.get('wall_s', 0):.1f} s)")
            return r.get("restitution", math.nan)
        return e_of

    out = dict(scene=name, template=template, target=target, size=size, samples=samples)
    eta, why = bisect(runner("reference", None), target, lo, hi, iterations)
    if eta is None:
        return dict(out, failed=why)
    e_ref = runner("reference", None)(eta)
    rule = stiff_viscosity(with_viscosity(scene, template, eta).templates[template], scene.stiff)
    e_rule = runner("stiff", eta)(rule)
    out.update(viscosity=eta, restitution_reference=e_ref, stiff_viscosity_rule=rule, restitution_stiff_rule=e_rule)
    eta_s, why = bisect(runner("stiff", eta), e_ref, eta, 2.0 * rule, iterations)
    if eta_s is None:
        return dict(out, stiff_failed=why)
    out.update(stiff_viscosity=eta_s, restitution_stiff=runner("stiff", eta)(eta_s))
    return out


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for i, r in enumerate(result["scenes"]):
        for mat, mk in (("reference", "o-"), ("stiff", "x--")):
            pts = sorted((s["viscosity"], s["restitution"]) for s in r["samples"]
                         if s["restitution"] is not None and s["material"] == mat)
            if pts:
                ax.plot([p[0] for p in pts], [p[1] for p in pts], mk, color=f"C{i}",
                        label=f"{r['scene']} {mat} (target {r['target']})")
        for key in ("viscosity", "stiff_viscosity"):
            if key in r:
                ax.axvline(r[key], ls=":", color=f"C{i}")
    ax.set_xscale("log")
    ax.set_xlabel("viscosity eta [Pa s]")
    ax.set_ylabel("first-impact restitution")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="ball")
    ap.add_argument("--targets", default="0.8", help="one restitution per scene, comma-separated")
    ap.add_argument("--size", default="small", choices=("small", "full"))
    ap.add_argument("--lo", type=float, default=1e3, help="smallest viscosity tried [Pa s]")
    ap.add_argument("--hi", type=float, default=1e9, help="largest viscosity tried [Pa s]")
    ap.add_argument("--iterations", type=int, default=7)
    ap.add_argument("--json", type=Path, default=REPO / "logs" / "calibrate_damping.json")
    args = ap.parse_args(argv)
    from rbadv.bench.harness import write_json_and_png
    from rbadv.recording.atomic import write_json

    scenes = [s for s in args.scenes.split(",") if s]
    targets = [float(x) for x in args.targets.split(",")]
    if len(targets) == 1:
        targets *= len(scenes)
    if len(targets) != len(scenes) or not all(0 < t < 1 for t in targets):
        print(f"calibrate_damping: --targets: one restitution in (0, 1) per scene ({len(scenes)}), got"
              f" {args.targets!r}", file=sys.stderr)
        return 2
    result = dict(size=args.size, scenes=[])
    for s, t in zip(scenes, targets):
        result["scenes"].append(calibrate(s, t, args.size, args.lo, args.hi, args.iterations,
                                          lambda m: print(m, file=sys.stderr, flush=True)))
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_json(args.json, result)
    _, png = write_json_and_png(args.json, result, plot)
    print(f"wrote {args.json} and {png}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
