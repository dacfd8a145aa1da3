"""``rbadv export RUN --palette NAME --out DIR``: an attack's field as an object you can make.

RUN is an attack's run folder (its ``config.json`` names the scene and the size; the field is
``best_field.npz``, or ``--field final`` / a ``.npz`` path). A palette attack's object is exported
as it was simulated (its ``best_assignment.npz``); a continuous field is rounded onto the palette
(a shipped name, ``palettes/<name>.toml``, or a TOML file) with the ten moments kept exact by infill
(``rbadv.fabrication.assignment``), and DIR receives the parts (STL per material and per infill
band, all in one 3MF), the exact assignment (VTU), the object's field for ``rbadv evaluate
--material DIR/object_field.npz``, a manifest of volumes, masses and moments recomputed from the
exported surfaces, and a cut-away PNG (``rbadv.fabrication.export``). DIR must be new or empty
(``--force`` writes into it).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from rbadv.fabrication.palette import PALETTES_DIR

    shipped = ", ".join(sorted(p.stem for p in PALETTES_DIR.glob("*.toml")))
    parser.add_argument("run", help="an attack's run folder (config.json, best_field.npz)")
    parser.add_argument("--palette", default=None,
                        help=f"a shipped palette ({shipped}) or a palette TOML file (default: a palette attack's own)")
    parser.add_argument("--out", required=True, help="a new (or empty) folder for the files")
    parser.add_argument("--field", default="best", help="best (default), final, or a .npz material field on the run's mesh")
    parser.add_argument("--infill-step", type=float, default=0.05,
                        help="width of the infill bands printed as one infill (default 0.05)")
    parser.add_argument("--smoothing", type=int, default=2,
                        help="passes of neighbour averaging before rounding (default 2; 0: none)")
    parser.add_argument("--force", action="store_true", help="write into a folder that is not empty")
    parser.add_argument("--json", action="store_true", help="print the manifest's summary as JSON on stdout")


def run(args) -> int:
    from rbadv.fabrication.assignment import assign_palette
    from rbadv.fabrication.export import export_object
    from rbadv.fabrication.palette import PALETTES_DIR, load_palette
    from rbadv.field.material_field import load_material
    from rbadv.moments.matrix import moment_matrix
    from rbadv.scene import load_scene
    from rbadv.scene.build import template_mesh

    run_dir = Path(args.run)
    cfg_path = run_dir / "config.json"
    if not cfg_path.is_file():
        raise ValueError(f"run: {run_dir}: no config.json (allowed: an attack's run folder)")
    if args.smoothing < 0:
        raise ValueError(f"--smoothing: got {args.smoothing} (allowed: integers >= 0)")
    try:
        cfg = json.loads(cfg_path.read_text())
        scene_name, size = cfg["scene"], cfg["size"]
    except (ValueError, KeyError, TypeError):
        raise ValueError(f"run: {cfg_path}: not an attack's config (allowed: a run folder's config.json with"
                         " scene and size)") from None
    field_path = {"best": run_dir / "best_field.npz", "final": run_dir / "final_field.npz"}.get(args.field,
                                                                                            Path(args.field))
    fld, _ = load_material(field_path)
    run_palette = cfg.get("palette")
    if args.palette is None and run_palette is None:
        raise ValueError(f"--palette: {run_dir} is a continuous attack (allowed: --palette NAME or FILE; shipped:"
                         f" {', '.join(sorted(p.stem for p in PALETTES_DIR.glob('*.toml')))})")
    palette = load_palette(args.palette or run_palette)
    own = field_path.with_name(field_path.name.replace("_field.npz", "_assignment.npz"))
    if run_palette is not None and own.is_file() and args.palette not in (None, run_palette):
        raise ValueError(f"--palette: {args.palette} is not the palette of the attack in {run_dir} ({run_palette})")
    scene = load_scene(scene_name)
    name = scene.attacked_template
    mesh = template_mesh(scene, name, size)
    if fld.num_tets != mesh.num_tets:
        raise ValueError(f"--field: {field_path} has {fld.num_tets} tets, the {name} mesh at size {size!r} has"
                         f" {mesh.num_tets}")
    r = scene.templates[name].reference
    m_ref = moment_matrix(mesh.vertices, mesh.tets) @ (r.rho * mesh.volumes)
    if run_palette is not None and own.is_file():  # a palette attack's object: exported as it was simulated
        from rbadv.fabrication.assignment import PaletteAssignment

        a = PaletteAssignment.load(own, palette)
    else:
        a = assign_palette(fld, palette, mesh.vertices, mesh.tets, m_ref, smoothing=args.smoothing)
    log = (lambda m: print(m, file=sys.stderr)) if args.json else print
    man = export_object(a, mesh.vertices, mesh.tets, m_ref, args.out, infill_step=args.infill_step,
                        force=args.force, log=log)
    summary = dict(out=str(args.out), palette=palette.name, scene=scene_name, size=size, field=str(field_path),
                   counts=man["counts"], parts=[p["file"] for p in man["parts"]],
                   bands=sum(len(p.get("infill_bands", [])) for p in man["parts"]),
                   all_watertight=all(s["watertight"] for p in man["parts"]
                                      for s in [p["surface"]] + [b["surface"] for b in p.get("infill_bands", [])]),
                   max_relative_error_assigned=man["max_relative_error_assigned"],
                   max_relative_error_exported=man["max_relative_error_exported"],
                   max_relative_error_stl_read_back=man["max_relative_error_stl_read_back"])
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(f"{palette.name}: {', '.join(f'{k} {v}' for k, v in man['counts'].items())} tets; "
              f"{len(man['parts'])} parts, {summary['bands']} infill bands, all closed and manifold: "
              f"{summary['all_watertight']}")
        print(f"ten moments against the reference (max relative error): assigned {summary['max_relative_error_assigned']:.2g},"
              f" exported {summary['max_relative_error_exported']:.2g}, STL read back"
              f" {summary['max_relative_error_stl_read_back']:.2g}")
        print(f"wrote {args.out}/ (manifest.json, object.3mf, parts/, object.vtu, object_field.npz, cutaway.png);"
              f" evaluate it: rbadv evaluate {scene_name} --size {size} --material {args.out}/object_field.npz")
    return 0
