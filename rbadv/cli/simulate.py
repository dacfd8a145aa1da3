"""``rbadv simulate SCENE --stage construct|demo [--material reference|stiff|PATH|rattle[:ALPHA[:SKIN]]|porous[:E]]``.

Runs a scene stage with the FEM simulator, shows progress (stderr), prints a summary and
writes ``logs/<run>/report.json``, a trajectory ``.npz``, rerun ``.rrd`` and ``.mcap`` logs
and a PNG of the centre-of-mass path, each atomically, into a new folder (``--out`` must be new or
empty; ``--force`` moves an earlier run aside: ``rbadv.runtime.run_folder``). With ``--json`` stdout
carries only the report.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from rbadv.field.spec import parse_material_spec
from rbadv.runtime.jsonable import jsonable

from rbadv.scene import SIZES
from rbadv.scene.accuracy import HELP as ACCURACY_HELP, PRESETS, with_accuracy


def add_arguments(p):
    p.add_argument("scene", help="scene name (scenes/NAME.toml) or path to a scene file")
    p.add_argument("--stage", choices=("construct", "demo"), default="construct")
    p.add_argument("--material", default="reference", help="reference | stiff | PATH to a material .npz | rattle[:ALPHA[:SKIN]] | porous[:E]"
                   " (a structured field, rbadv.field.structured)")
    p.add_argument("--size", choices=SIZES, default="full", help="small: the reduced-size meshes")
    p.add_argument("--accuracy", choices=tuple(PRESETS), default="default",
                   help=ACCURACY_HELP)
    p.add_argument("--out", type=Path, default=None,
                   help="output folder, new or empty (default logs/<scene>-<stage>-<material>-<time>, made unique)")
    p.add_argument("--force", action="store_true", help="--out holds an earlier run: move it aside (DIR.old-<time>)")
    p.add_argument("--no-logs", action="store_true", help="skip the .rrd/.mcap files")
    p.add_argument("--json", action="store_true", help="print only the report JSON on stdout")


def run_stage(scene_name: str, stage: str, material: str = "reference", *, size: str = "full", out: Path | None = None,
              logs: bool = True, progress: bool = True, force: bool = False, accuracy: str = "default") -> dict:
    """Simulate ``stage`` and write its outputs, each atomically, into a folder claimed by
    ``rbadv.runtime.run_folder.claim`` (``out`` must be new or empty; ``force`` moves an earlier run
    aside; None: a new folder under ``logs/``) before the simulation starts."""
    from rbadv.runtime.errors import SimulationError
    from rbadv.scene import load_scene
    from rbadv.scene.build import build_stage
    from rbadv.scene.outcome import evaluate_outcome, rigid_motion

    scene = with_accuracy(load_scene(scene_name), accuracy)
    sm = build_stage(scene, stage, size=size)
    field = None
    which = material
    kind = parse_material_spec(material, kinds=("reference", "stiff", "structured", "file")).kind
    if kind in ("structured", "file"):
        from rbadv.evaluation.material_input import spec_field

        field = spec_field(scene, material, size)
        which = "adversarial"
    sim = sm.simulator(which, field)
    from rbadv.recording.atomic import savez, write_json
    from rbadv.runtime.run_folder import claim, timestamp

    default = Path("logs") / f"{scene.name}-{stage}-{material if which != 'adversarial' else 'adv'}-{timestamp()}"
    out = claim(out, default, command="simulate", force=force, log=lambda m: print(m, file=sys.stderr))
    t0 = time.perf_counter()
    error = None
    try:
        tr = sim.rollout(sm.steps, progress=progress)
    except SimulationError as e:  # keep what was computed
        tr, error = e.trajectory, str(e)
    wall = time.perf_counter() - t0
    tr.metadata.update(scene=scene.name, stage=stage, material=material, size=size, preroll_s=sm.preroll_time)
    motions = {b: rigid_motion(tr, b) for b in tr.body_names}
    outcome = evaluate_outcome(scene.outcome, motions) if (stage == "demo" and error is None) else None
    d = tr.diagnostics
    report = dict(
        scene=scene.name, stage=stage, material=material, size=size, accuracy=accuracy, tets=sm.model.num_tets,
        active_terms=sm.model.active_terms, preroll_s=sm.preroll_time, steps=int(tr.num_samples - 1),
        steps_planned=sm.steps, newton_iterations=int(d["newton_iterations"].sum()) if len(d["newton_iterations"]) else 0,
        wall_s=wall, min_distance_m=float(np.nanmin(d["min_distance_m"])) if len(d["min_distance_m"]) else None,
        min_det_F=float(d["min_det_F"].min()) if len(d["min_det_F"]) else None, outcome=outcome, error=error,
        dissipated_J=float(np.nansum(d["dissipated_J"])) if len(d["dissipated_J"]) else 0.0,
        body_size_m=_body_sizes(scene, stage, size),
        com_path={b: motions[b].com.tolist() for b in tr.body_names}, times=tr.times.tolist(), out=str(out))
    savez(out / "trajectory.npz", compressed=True, times=tr.times, positions=tr.positions, velocities=tr.velocities,
          tets=tr.tets, faces=tr.surface_faces, **{f"diag_{k}": v for k, v in d.items()})
    if logs:
        from rbadv.recording.schema import run_metadata
        from rbadv.recording.mcap_log import write_mcap
        from rbadv.recording.rrd import write_rrd

        from_file = field is not None and Path(material).is_file()  # else reference, stiff or a structured spec
        meta = run_metadata(scene=scene.name, material_file=material if from_file else None, material=material,
                            stage=stage)
        colors = None if field is None else np.log10(sim.material.E.numpy())
        write_rrd(out / "simulation.rrd", tr, None, material_colors=colors, metadata=meta)
        write_mcap(out / "simulation.mcap", tr, None, metadata=meta, material_colors=colors)
    _plot(report, out / "com_path.png")
    write_json(out / "report.json", jsonable(report))  # last: its presence means the folder is complete
    return report


def _body_sizes(scene, stage: str, size: str) -> dict:
    """Each body template's rest bounding box [m] (x, y, z extents in its own frame) in this stage."""
    from rbadv.scene.build import template_mesh

    used = {b.template for b in scene.stage(stage).bodies}
    out = {}
    for name in sorted(used):
        v = template_mesh(scene, name, size).vertices
        out[name] = (v.max(0) - v.min(0)).tolist()
    return out


def _plot(report: dict, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(report["times"])
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.5))
    for b, c in report["com_path"].items():
        c = np.asarray(c)
        for k, lab in enumerate("xyz"):
            ax[k].plot(t[: len(c)], c[:, k], label=b)
            ax[k].set_xlabel("t [s]")
            ax[k].set_ylabel(f"centre of mass {lab} [m]")
    ax[0].legend()
    fig.suptitle(f"{report['scene']} {report['stage']} ({report['material']})")
    fig.tight_layout()
    from rbadv.recording.atomic import savefig

    savefig(fig, path, dpi=90)
    plt.close(fig)


def run(args) -> int:
    rep = run_stage(args.scene, args.stage, args.material, size=args.size, out=args.out, logs=not args.no_logs,
                    progress=True, force=args.force, accuracy=args.accuracy)
    if args.json:
        print(json.dumps(jsonable(rep)))
    else:
        short = {k: rep[k] for k in ("scene", "stage", "material", "size", "accuracy", "tets", "steps", "newton_iterations", "wall_s",
                                     "min_distance_m", "min_det_F", "dissipated_J", "outcome", "error", "out")}
        for k, v in short.items():
            print(f"{k:>18}: {v}", file=sys.stderr if args.json else sys.stdout)
    return 1 if rep["error"] else 0
