"""``rbadv moments SCENE [--material PATH | --random SEED] [--json]``.

Prints a scene body's reference moments of mass beside an adversarial field's, in the layout of
the paper's Table 1: m0 [kg]; m1 x y z [kg m]; then the inertia tensor about the mesh origin,
I = tr(m2) Id - m2 [kg m^2], as xx yy zz xy xz yz; with each column's error relative to its scale
(m0, m0 L, m0 L^2; L = max_v ‖x_v‖ the body size). ``--random SEED`` draws a field uniformly in
the scene's normalised bounds and projects it onto the reference's moments; ``--material PATH``
reads a field saved by ``MaterialField.save`` (shown as it is, not projected); with neither the
reference is compared with itself. ``--json``: stdout carries only the JSON of ``moments_report``.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from rbadv.field.material_field import MaterialBounds, MaterialField, load_material
from rbadv.mesh.tetmesh import TetMesh
from rbadv.moments.matrix import (
    body_size,
    inertia_about_origin,
    moment_matrix,
    moment_scales,
    relative_moment_errors,
)
from rbadv.moments.projection import project_material_field
from rbadv.scene import SIZES

COLUMNS = ("m0", "m1_x", "m1_y", "m1_z", "I_xx", "I_yy", "I_zz", "I_xy", "I_xz", "I_yz")
"""Table 1's columns: mass [kg], first moment [kg m], inertia tensor about the origin [kg m^2]"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scene", help="scene name (scenes/<scene>.toml), e.g. ball, star, bunny, cubes, bat")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--material", metavar="PATH", help="a material field .npz (MaterialField.save)")
    src.add_argument("--random", metavar="SEED", type=int,
                     help="draw a random field inside the scene's bounds and project it onto the reference's moments")
    parser.add_argument("--json", action="store_true", help="print only JSON on stdout")
    parser.add_argument("--size", choices=SIZES, default="full", help="mesh size (small: reduced)")


def _load_scene_body(scene_name: str, size: str = "full") -> tuple[TetMesh, MaterialField, MaterialBounds]:
    """(mesh, reference material, attack bounds) of a scene's attacked body template
    (its mesh in its own frame; the moments are those of the paper's Table 1 layout)."""
    from rbadv.scene import load_scene
    from rbadv.scene.build import template_mesh

    scene = load_scene(scene_name)
    name = scene.attacked_template
    mesh = template_mesh(scene, name, size)
    ref = scene.templates[name].reference
    return mesh, MaterialField.uniform(mesh.num_tets, ref.E, ref.nu, ref.rho), scene.bounds


def table_moments(m) -> np.ndarray:
    """(10,) moments m0, m1, m2 -> Table 1's row: m0, m1 x y z, I about the origin xx yy zz xy xz yz."""
    I = inertia_about_origin(m)
    return np.array([m[0], m[1], m[2], m[3], I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]])


def moments_report(mesh: TetMesh, reference: MaterialField, adversarial: MaterialField) -> dict:
    """Table 1 of one body: reference vs adversarial moments (``COLUMNS`` order) and errors.

    Keys: columns, reference, adversarial (10 numbers each), scales (10: m0, m0 L (3), m0 L^2 (6)),
    relative_errors (10: |adv - ref| / scale), max_relative_error, body_size_m (L), num_tets.
    """
    V = mesh.volumes
    A = moment_matrix(mesh.vertices, mesh.tets)
    m_ref = A @ reference.per_tet_mass(V)
    m_adv = A @ adversarial.per_tet_mass(V)
    L = body_size(mesh.vertices)
    ref_row, adv_row = table_moments(m_ref), table_moments(m_adv)
    scales = moment_scales(m_ref[0], L)
    errs = relative_moment_errors(adv_row, ref_row, scales)
    return {
        "columns": list(COLUMNS),
        "reference": ref_row.tolist(),
        "adversarial": adv_row.tolist(),
        "scales": scales.tolist(),
        "relative_errors": errs.tolist(),
        "max_relative_error": float(errs.max()),
        "body_size_m": L,
        "num_tets": mesh.num_tets,
    }


def random_adversarial(mesh: TetMesh, reference: MaterialField, bounds: MaterialBounds, seed: int) -> MaterialField:
    """A field drawn uniformly in the normalised bounds (``seed``), projected onto the reference's moments."""
    m_ref = moment_matrix(mesh.vertices, mesh.tets) @ reference.per_tet_mass(mesh.volumes)
    field = MaterialField.random(mesh.num_tets, bounds, seed)
    projected, _ = project_material_field(field, mesh.vertices, mesh.tets, bounds, m_ref)
    return projected


def format_report(report: dict, title: str = "") -> str:
    """The report as a Table-1 style text block."""
    head = ["m0", "m1 x", "m1 y", "m1 z", "I xx", "I yy", "I zz", "I xy", "I xz", "I yz"]
    lines = []
    if title:
        lines.append(title)
    lines.append(f"{report['num_tets']} tets, body size L = {report['body_size_m']:.4g} m; m0 [kg], m1 [kg m],"
                 " I = inertia tensor about the mesh origin [kg m^2]; errors relative to m0, m0 L, m0 L^2")
    lines.append(f"{'':12s}" + "".join(f"{h:>11s}" for h in head))
    for label, key, fmt in (("reference", "reference", "{:>11.3e}"), ("adversarial", "adversarial", "{:>11.3e}"),
                            ("rel. error", "relative_errors", "{:>11.1e}")):
        lines.append(f"{label:12s}" + "".join(fmt.format(v) for v in report[key]))
    lines.append(f"max relative error: {report['max_relative_error']:.3e}")
    return "\n".join(lines)


def run(args, load_body=None) -> int:
    """The command. ``load_body(scene) -> (TetMesh, MaterialField, MaterialBounds)`` defaults to
    ``_load_scene_body`` (another loader serves bodies that are not scenes, e.g. in tests). Input
    errors raise ValueError (``rbadv.cli.main`` prints them on one line, exit code 2)."""
    return _run(args, load_body or (lambda n: _load_scene_body(n, getattr(args, "size", "full"))))


def _run(args, load_body) -> int:
    mesh, reference, bounds = load_body(args.scene)
    if args.random is not None:
        adversarial = random_adversarial(mesh, reference, bounds, args.random)
        what = f"random field (seed {args.random}) projected onto the reference's moments"
    elif args.material:
        adversarial, _ = load_material(args.material)
        adversarial.validate(bounds, num_tets=mesh.num_tets, name=args.material)
        what = f"material {args.material}"
    else:
        adversarial, what = reference, "reference (no --material or --random given)"
    report = moments_report(mesh, reference, adversarial)
    if args.json:
        json.dump(report, sys.stdout)
        sys.stdout.write("\n")
    else:
        print(format_report(report, f"{args.scene}: reference vs {what}"))
    return 0
