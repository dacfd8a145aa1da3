"""The viscosity that gives a scene's first impact a target restitution (what a scene file states).

For each scene, bisection in log(eta) on the construct stage's first-impact normal restitution of
the reference material (``bench_impacts.restitution``, the same reading as the impact benchmark),
at the scene's step control; the stiff baseline then runs at its rule's viscosity
(``schema.stiff_viscosity``) to show how close its restitution lands. Writes JSON (``--json``) and
a PNG of restitution against viscosity beside it.

    python scripts/calibrate_damping.py --scenes ball --targets 0.8 --json logs/calibrate_damping.json
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))


def with_viscosity(scene, template: str, eta: float):
    t = scene.templates[template]
    ref = dataclasses.replace(t.reference, viscosity=float(eta))
    return dataclasses.replace(scene, templates={**scene.templates, template: dataclasses.replace(t, reference=ref)})


def restitution_at(scene, template, eta, size, material="reference") -> dict:
    from bench_impacts import run_stage

    return run_stage(with_viscosity(scene, template, eta), size, material, {})


def calibrate(name: str, target: float, size: str, lo: float, hi: float, iterations: int, log) -> dict:
    from bench_impacts import MEASURED

    from rbadv.scenes import load_scene

    scene = load_scene(name)
    template = MEASURED.get(name, scene.attacked_template)
    samples = []

    def e_of(eta):
        r = restitution_at(scene, template, eta, size)
        samples.append(dict(viscosity=eta, restitution=r.get("restitution"), wall_s=r.get("wall_s"),
                            failed=r.get("failed")))
        log(f"[{name}] eta {eta:.4g} Pa s: e = {r.get('restitution')} ({r.get('wall_s', 0):.1f} s)")
        return r.get("restitution", math.nan)

    e_lo, e_hi = e_of(lo), e_of(hi)
    if not (e_lo > target > e_hi):
        return dict(scene=name, template=template, target=target, samples=samples,
                    failed=f"target {target} not bracketed: e({lo:g}) = {e_lo}, e({hi:g}) = {e_hi}")
    a, b = math.log(lo), math.log(hi)
    for _ in range(iterations):
        m = 0.5 * (a + b)
        if e_of(math.exp(m)) > target:
            a = m
        else:
            b = m
    eta = math.exp(0.5 * (a + b))
    ref = restitution_at(scene, template, eta, size)
    stiff = restitution_at(scene, template, eta, size, "stiff")
    return dict(scene=name, template=template, target=target, size=size, viscosity=eta,
                restitution_reference=ref.get("restitution"), restitution_stiff=stiff.get("restitution"),
                stiff_failed=stiff.get("failed"), samples=samples)


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for r in result["scenes"]:
        pts = sorted((s["viscosity"], s["restitution"]) for s in r["samples"] if s["restitution"] is not None)
        ax.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=f"{r['scene']} (target {r['target']})")
        if "viscosity" in r:
            ax.axvline(r["viscosity"], ls=":", color="grey")
    ax.set_xscale("symlog", linthresh=1e2)
    ax.set_xlabel("viscosity eta [Pa s]")
    ax.set_ylabel("first-impact restitution (reference)")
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
    from rbadv.logging.atomic import write_json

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
    plot(result, args.json.with_suffix(".png"))
    print(f"wrote {args.json} and {args.json.with_suffix('.png')}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
