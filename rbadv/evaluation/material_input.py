"""The evaluation's adversarial input: ``--material`` resolved to a field on the attacked mesh.

``reference``; ``random:SEED`` (a field drawn in the scene's bounds and projected exactly onto
the reference's ten moments); a structured field (``rattle[:ALPHA[:SKIN]]``, ``porous[:E]``:
``rbadv.field.structured``); a ``.npz`` path (``MaterialField.save``) on the attacked
template's mesh at the chosen size; or an exported object's ``manifest.json`` (``rbadv export``),
whose parts are read back onto that mesh.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rbadv.field.material_field import MaterialField, load_material
from rbadv.field.spec import parse_material_spec
from rbadv.scene import check_size

EVALUATE_KINDS = ("reference", "random", "structured", "file")
"""the material specs ``rbadv evaluate --material`` takes (``rbadv.field.spec``)"""


@dataclass
class MaterialInput:
    """The adversarial input of an evaluation."""

    field: MaterialField
    """per-tet material on the attacked template's mesh (shape (T,) arrays)"""
    spec: str
    """what was asked: "reference", "random:SEED" or a path"""
    description: str
    moments_reference: np.ndarray
    """ten moments of the uniform reference on the template mesh, (10,)"""
    moments_field: np.ndarray
    """ten moments of ``field`` on the template mesh, (10,)"""
    max_relative_moment_error: float
    """max |m_field - m_ref| / scale (scales m0, m0 L, m0 L²)"""
    path: str | None = None


def reference_field(scene, size: str) -> MaterialField:
    """The attacked template's uniform reference material on its mesh at ``size``."""
    from rbadv.scene.build import template_mesh

    tname = scene.attacked_template
    mesh = template_mesh(scene, tname, size)
    r = scene.templates[tname].reference
    return MaterialField.uniform(mesh.num_tets, r.E, r.nu, r.rho, 1.0)


def _random_field(scene, seed: int, mesh, m_ref, A, V):
    from rbadv.moments.projection import project_material_field

    raw = MaterialField.random(mesh.num_tets, scene.bounds, seed)
    fld, _ = project_material_field(raw, mesh.vertices, mesh.tets, scene.bounds, m_ref, A=A, volumes=V)
    return fld, f"random field (seed {seed}) in the scene's bounds, projected onto the reference's ten moments"


def spec_field(scene, spec: str, size: str, *, option: str = "material") -> MaterialField:
    """The field a structured spec or a ``.npz`` file names (``rbadv.field.spec``) on the scene's
    attacked template at ``size``; ValueError for a file made for another mesh or outside the bounds."""
    from rbadv.scene.build import template_mesh

    kind = parse_material_spec(spec, kinds=("structured", "file"), option=option).kind
    if kind == "structured":
        return structured_field(scene, size, spec)[0]
    tname = scene.attacked_template
    return _field_file(scene, spec, size, tname, template_mesh(scene, tname, size), option)


def _field_file(scene, spec: str, size: str, tname: str, mesh, option: str = "material") -> MaterialField:
    """A ``.npz`` field on the mesh, inside the scene's bounds; an object made from a palette
    (``rbadv export``'s object_field.npz) is checked against its palette's range instead: the
    scene's bounds are the continuous attack's search box, a palette's materials are real."""
    from rbadv.fabrication.export import palette_of_file, read_back

    if Path(spec).name == "manifest.json":  # an exported object: its parts read back onto the mesh
        fld, _ = read_back(Path(spec).parent, mesh.vertices, mesh.tets)
        return fld
    fld, stored = load_material(Path(spec))
    if fld.num_tets != mesh.num_tets:
        raise ValueError(f"{option}: {spec} has {fld.num_tets} tets, the {tname} mesh at size {size!r} has"
                         f" {mesh.num_tets} (was it made for another size?)")
    if palette_of_file(spec) is None or stored is None:
        fld.validate(scene.bounds, name=str(spec))
    return fld


def resolve_material(scene, spec: str, size: str = "small") -> MaterialInput:
    """Turn ``--material`` (``reference``, ``random:SEED``, a structured field or a ``.npz`` path)
    into a field on the attacked template's mesh; ValueError for a bad spec, seed, tet count or
    bound."""
    from rbadv.moments.matrix import body_size, moment_matrix, moment_scales, relative_moment_errors
    from rbadv.scene.build import template_mesh

    check_size(size)
    ms = parse_material_spec(spec, kinds=EVALUATE_KINDS)
    kind = ms.kind
    tname = scene.attacked_template
    mesh = template_mesh(scene, tname, size)
    A = moment_matrix(mesh.vertices, mesh.tets)
    V = mesh.volumes
    ref = reference_field(scene, size)
    m_ref = A @ ref.per_tet_mass(V)
    path = None
    if kind == "reference":
        fld, desc = ref, f"reference (uniform {tname})"
    elif kind == "random":
        fld, desc = _random_field(scene, ms.seed, mesh, m_ref, A, V)
    elif kind == "structured":
        fld, _ = structured_field(scene, size, spec)
        desc = f"structured field {spec} (rbadv.field.structured), projected onto the reference's ten moments"
    else:
        from rbadv.fabrication.export import palette_of_file

        fld = _field_file(scene, spec, size, tname, mesh)
        pal = palette_of_file(spec)
        desc = f"material file {spec}" + (f" (an object of palette {pal}, checked against its range)" if pal else "")
        if Path(spec).name == "manifest.json":
            desc = f"exported object {spec}: its parts' STL files read back onto the {tname} mesh (rbadv export)"
        path = str(Path(spec))
    m_f = A @ fld.per_tet_mass(V)
    err = float(relative_moment_errors(m_f, m_ref, moment_scales(m_ref[0], body_size(mesh.vertices))).max())
    return MaterialInput(fld, spec, desc, m_ref, m_f, err, path)


def structured_field(scene, size: str, spec: str):
    """The scene's attacked template at ``size`` with the structured field ``spec``: (field, record)."""
    from rbadv.field.structured import parse_spec, porous_field, rattle_field
    from rbadv.scene.build import template_mesh

    kind, kw = parse_spec(spec)
    tname = scene.attacked_template
    mesh = template_mesh(scene, tname, size)
    ref = scene.templates[tname].reference
    if kind == "porous":
        from rbadv.moments.matrix import moment_matrix
        from rbadv.moments.projection import project_material_field

        fld = porous_field(mesh.num_tets, scene.bounds, ref, **kw)
        m_ref = moment_matrix(mesh.vertices, mesh.tets) @ (np.full(mesh.num_tets, float(ref.rho)) * mesh.volumes)
        return project_material_field(fld, mesh.vertices, mesh.tets, scene.bounds, m_ref, volumes=mesh.volumes)
    return rattle_field(mesh, scene.bounds, ref, **kw)
