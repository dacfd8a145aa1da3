"""``rbadv scene new TEMPLATE --mesh FILE --out my.toml [--material resin] ...``.

Writes a commented, valid scene for a user's own surface file from a template
(``rbadv.scene.template``; ``drop``: tossed onto a table), meshing the body once to place it. The
file is checked by the scene reader before it is written, written atomically, and an existing file
is never replaced unless ``--force``. Then ``rbadv attack my.toml --size small`` runs on it.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    from rbadv.mesh.generators.from_file import UNITS
    from rbadv.scene.template import MATERIALS, TEMPLATES

    sub = p.add_subparsers(dest="action", required=True)
    new = sub.add_parser("new", help="write a scene for your own surface file")
    new.add_argument("template", choices=TEMPLATES, help="drop: the object tossed, tilted, onto a table")
    new.add_argument("--mesh", required=True, metavar="FILE", help="a closed (or, with --repair, scanned) surface")
    new.add_argument("--out", required=True, metavar="PATH", help="the scene file to write (.toml)")
    new.add_argument("--material", default="resin", choices=tuple(MATERIALS),
                     help="the reference material (datasheet values: rbadv.scene.template.MATERIALS)")
    new.add_argument("--units", default="m", choices=tuple(UNITS), help="the surface file's length unit")
    new.add_argument("--scale", type=float, default=1.0, help="a further factor on the coordinates")
    new.add_argument("--target-tets", type=int, default=3000, help="tets at --size full")
    new.add_argument("--small-tets", type=int, default=800, help="tets at --size small")
    new.add_argument("--repair", action="store_true", help="close holes and remove self-intersections (MeshFix)")
    new.add_argument("--max-hausdorff", type=float, default=0.01,
                     help="largest surface change of a coarsening at --size full, relative to the diagonal")
    new.add_argument("--small-max-hausdorff", type=float, default=0.05, help="the same at --size small")
    new.add_argument("--force", action="store_true", help="replace an existing --out")


def run(args) -> int:
    from rbadv.recording.atomic import write_text
    from rbadv.scene import load_scene
    from rbadv.scene.template import new_scene_text

    out = Path(args.out)
    if out.suffix != ".toml":
        raise ValueError(f"--out: {str(out)!r} does not end in .toml (allowed: a scene file name, e.g. my.toml)")
    if out.exists() and not args.force:
        raise ValueError(f"--out: {str(out)} exists (allowed: a new file, or --force to replace it)")
    text = new_scene_text(args.template, args.mesh, material=args.material, out=out, target_tets=args.target_tets,
                          small_tets=args.small_tets, units=args.units, scale=args.scale, repair=args.repair,
                          max_hausdorff=args.max_hausdorff, small_max_hausdorff=args.small_max_hausdorff)
    import tomllib

    from rbadv.scene.schema import parse_scene

    parse_scene(tomllib.loads(text), str(out.resolve()))  # the reader's checks, before anything is written
    write_text(out, text)
    scene = load_scene(out)
    print(f"wrote {out}: scene {scene.name!r} ({args.template}, {args.material});"
          f" next: rbadv attack {out} --size small", file=sys.stderr)
    return 0
