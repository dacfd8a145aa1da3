"""A scene file for a user's own object, written from a template (``rbadv scene new``).

``drop``: the object, tilted, is tossed onto a table top. The attack is built on the first impact
(the throw pre-rolled to just above the table, as the ball's and bunny's constructs are), the demo
runs the whole throw onto a table standing on the floor, and the outcome is the direction the
object travels after the first bounce (``direction``): the rebound's angle is what stiffness,
density distribution and damping inside the object change. The body is meshed here once (small
size) to place it: the file's numbers are derived from its size and written with their reasons.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class NamedMaterial:
    E: float
    """Young's modulus [Pa]"""
    nu: float
    rho: float
    """[kg/m^3]"""
    source: str


MATERIALS = {
    "resin": NamedMaterial(2.8e9, 0.35, 1180.0, "SLA photopolymer (Formlabs Clear V4 datasheet: E 2.8 GPa, 1.18 g/cm^3)"),
    "abs": NamedMaterial(2.2e9, 0.35, 1040.0, "ABS (MatWeb typical injection-moulding grade: E 2.2 GPa, 1.04 g/cm^3)"),
    "pla": NamedMaterial(3.5e9, 0.36, 1240.0, "PLA filament (NatureWorks Ingeo 4043D: E 3.6 GPa, 1.24 g/cm^3)"),
    "aluminium": NamedMaterial(6.9e10, 0.33, 2700.0, "aluminium 6061-T6 (ASM: E 68.9 GPa, nu 0.33, 2.70 g/cm^3)"),
    "glass": NamedMaterial(7.0e10, 0.22, 2500.0, "soda-lime glass (E 70 GPa, nu 0.22, 2.50 g/cm^3)"),
    "steel": NamedMaterial(2.0e11, 0.29, 7850.0, "carbon steel (E 200 GPa, nu 0.29, 7.85 g/cm^3)"),
}
"""materials a new scene can name (isotropic, linear-elastic datasheet values)"""

TEMPLATES = ("drop",)
DROP_HEIGHT = 0.4
"""[m] the throw's start: the body's lowest point this far above the table"""


def _toml_num(x: float) -> str:
    x = float(x)
    return repr(x) if x == 0 or 1e-3 <= abs(x) < 1e5 else f"{x:.6g}"


def _vec(v) -> str:
    return "[" + ", ".join(_toml_num(round(float(c), 6)) for c in v) + "]"


def new_scene_text(template: str, mesh_path: str | Path, *, material: str = "resin", out: str | Path,
                   target_tets: int = 3000, small_tets: int = 800, units: str = "m", scale: float = 1.0,
                   repair: bool = False, max_hausdorff: float = 0.01, small_max_hausdorff: float = 0.05,
                   name: str | None = None) -> str:
    """The TOML text of a new scene of ``template`` for the surface in ``mesh_path`` made of
    ``material`` (one of MATERIALS), to be written at ``out`` (the mesh path is written relative to
    it). The body is meshed once at ``small_tets`` to read its size; ValueError (naming the option)
    for anything that cannot be used."""
    from rbadv.mesh.checks import check_target_tets
    from rbadv.mesh.generators import generate

    if template not in TEMPLATES:
        raise ValueError(f"template: {template!r} is not a scene template (allowed: {', '.join(TEMPLATES)})")
    if material not in MATERIALS:
        raise ValueError(f"--material: {material!r} is not a named material (allowed: {', '.join(MATERIALS)})")
    check_target_tets(target_tets)
    check_target_tets(small_tets)
    mesh_path, out = Path(mesh_path).resolve(), Path(out).resolve()
    if not mesh_path.is_file():
        raise ValueError(f"--mesh: {str(mesh_path)!r} is not a file (allowed: an OBJ/PLY/STL/OFF surface)")
    mat = MATERIALS[material]
    params = dict(units=units, scale=float(scale), center=True, repair=bool(repair))
    generate("file", path=str(mesh_path), target_tets=target_tets, max_hausdorff=float(max_hausdorff), **params)
    mesh = generate("file", path=str(mesh_path), target_tets=small_tets, max_hausdorff=float(small_max_hausdorff),
                    **params)
    size = mesh.vertices.max(0) - mesh.vertices.min(0)
    diag = float(np.linalg.norm(size))
    mass = float(mesh.volumes.sum()) * mat.rho
    tilt = (25.0, 15.0, 0.0)
    # the start: lowest point DROP_HEIGHT above the table (z = 0) once tilted; the body's radius
    # bounds how far below its centre it can reach
    radius = float(np.linalg.norm(mesh.vertices, axis=1).max())
    z0 = DROP_HEIGHT + radius
    vx, vz = 1.0, -1.0
    fall = (vz + math.sqrt(vz * vz + 2 * 9.8 * DROP_HEIGHT)) / 9.8  # until the lowest point may touch
    dhat = min(1e-3, 0.01 * diag)
    rel = os.path.relpath(mesh_path, out.parent)
    name = name or out.stem
    return f'''name = "{name}"
description = """{mat.source.split(' (')[0]} object from {mesh_path.name} ({size[0]:.3g} x {size[1]:.3g} x {size[2]:.3g} m,
{mass:.4g} kg) tossed, tilted, onto a table top (rbadv scene new {template}). The attack is built on the
first impact; the outcome is the direction it travels after that bounce."""

[physics]
gravity = [0.0, 0.0, -9.8]
dhat = {_toml_num(dhat)}   # [m] barrier distance: 1 mm, or 1 % of the body's diagonal if smaller
kappa = "adaptive"
friction = 0.0   # a frictionless table: the rebound's direction is set by the normal impulse and the tilt

[integrator]
h = 0.01   # [s] largest step; adaptive steps resolve the impact
bdf_order = 2
newton_tol = 1e-5

[bounds]
# what the attack may put inside: a decade either side of {material}'s E, a quarter to four times its
# density, voids (occupancy down to alpha_min)
E = [{_toml_num(mat.E / 10)}, {_toml_num(mat.E * 10)}]
nu = [0.2, 0.45]
rho = [{_toml_num(mat.rho / 4)}, {_toml_num(mat.rho * 4)}]
alpha_min = 1e-3
optimise_alpha = true

[bodies.object]
# {mesh_path.name} in {units} (x {scale:g}), its centre of mass moved to the origin
mesh = {{ generator = "file", path = "{rel}", target_tets = {target_tets}, units = "{units}", scale = {_toml_num(scale)}, center = true, repair = {str(bool(repair)).lower()}, max_hausdorff = {_toml_num(max_hausdorff)} }}
small_mesh = {{ target_tets = {small_tets}, max_hausdorff = {_toml_num(small_max_hausdorff)} }}   # the quick size: a coarser surface allowed
# {mat.source}
# undamped (viscosity 0): to state a restitution, calibrate a viscosity with scripts/calibrate_damping.py
reference = {{ E = {_toml_num(mat.E)}, nu = {mat.nu}, rho = {_toml_num(mat.rho)} }}
attacked = true

[construct]
duration = 0.15   # [s] the first impact and the start of the rebound
[[construct.bodies]]
body = "object"
position = {_vec([0.0, 0.0, z0])}
rotation_deg = {_vec(tilt)}
velocity = {_vec([vx, 0.0, vz])}
preroll_clearance = {_toml_num(max(2 * dhat, 0.005 * diag))}   # [m] ballistic until this close to the table
[[construct.obstacles]]
name = "table_top"
type = "plane"
normal = [0.0, 0.0, 1.0]
point = [0.0, 0.0, 0.0]

[demo]
duration = {_toml_num(round(fall + 0.45, 3))}   # [s] the fall ({fall:.2f} s) and 0.45 s after it
[[demo.bodies]]
body = "object"
position = {_vec([0.0, 0.0, z0])}
rotation_deg = {_vec(tilt)}
velocity = {_vec([vx, 0.0, vz])}
[[demo.obstacles]]
name = "table"   # a 2 m x 2 m table top, 5 cm thick, its top at z = 0
type = "box"
center = [0.0, 0.0, -0.025]
size = [2.0, 2.0, 0.05]
[[demo.obstacles]]
name = "floor"
type = "plane"
normal = [0.0, 0.0, 1.0]
point = [0.0, 0.0, -0.75]

[outcome]
rule = "direction"
body = "object"
after = {_toml_num(round(fall + 0.1, 3))}   # [s] from just after the first bounce to the end
effect_deg = 5.0   # directions further apart than this are another outcome

[objective]
kind = "divergence"
'''

