"""Tet meshes of a user's surface file (OBJ/PLY/STL/OFF...): in its units, repaired and coarsened
on request.

The file is read by ``rbadv.mesh.io.load_surface``: coincident vertices welded (a textured OBJ
splits them along UV seams), then checked closed and free of self-intersections. A scan with holes
or self-intersections is refused unless the scene asks for ``repair = true``; then MeshFix
(pymeshfix) closes it. Coordinates are scaled by ``units`` and ``scale`` to metres and, with
``center = true``, moved so that a uniform fill's centre of mass is the origin. A surface too fine
for ``target_tets`` is coarsened (``rbadv.mesh.coarsen``) within ``max_hausdorff``; TetGen meshes the
result. Why MeshFix + TetGen and not fTetWild: docs/reliability.md; the coarsening's measurements:
docs/measurements/meshing/README.md. What was done is in ``metadata["surface"]`` and on stderr.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from rbadv.mesh.checks import check_bool, check_positive, check_target_tets
from rbadv.mesh.coarsen import (DEFAULT_FEATURE_ANGLE, DEFAULT_MAX_HAUSDORFF, check_hausdorff, coarsen_surface,
                                surface_change, surface_moments, tet_moments)
from rbadv.mesh.fit import finish
from rbadv.mesh.io import load_surface
from rbadv.mesh.quality import DEFAULT_BOUND, QualityBound
from rbadv.mesh.tetgen import TOLERANCE, surface_volume, tetrahedralize_to_target
from rbadv.mesh.tetmesh import TetMesh, surface_mesh

UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "in": 0.0254, "ft": 0.3048}
"""length unit of a surface file's coordinates -> metres"""


AXES = ("x", "y", "z")


def _check_scale(scale) -> np.ndarray:
    values = scale if isinstance(scale, (list, tuple, np.ndarray)) else [scale]
    if len(values) not in (1, 3):
        raise ValueError(f"scale: {scale!r} (allowed: one factor, or three: x, y, z)")
    return np.array([check_positive("scale", x, high=1e6) for x in values], np.float64)


def _axes_matrix(axes) -> np.ndarray:
    """Rotation taking file coordinates to body coordinates: row i picks the file axis ``axes[i]``."""
    if axes is None:
        return np.eye(3)
    allowed = "three of x, y, z (each once, a sign allowed: -y), a rotation"
    if not isinstance(axes, (list, tuple)) or len(axes) != 3 or not all(isinstance(a, str) for a in axes):
        raise ValueError(f"axes: {axes!r} (allowed: {allowed})")
    r = np.zeros((3, 3))
    for i, a in enumerate(axes):
        sign, name = (-1.0, a[1:]) if a.startswith("-") else (1.0, a.lstrip("+"))
        if name not in AXES:
            raise ValueError(f"axes: {axes!r} (allowed: {allowed})")
        r[i, AXES.index(name)] = sign
    if not np.isclose(abs(np.linalg.det(r)), 1.0):
        raise ValueError(f"axes: {axes!r} uses an axis twice (allowed: {allowed})")
    if np.linalg.det(r) < 0:
        raise ValueError(f"axes: {axes!r} mirrors the body (allowed: {allowed}; flip one sign)")
    return r


def from_surface_file(path: str | Path, target_tets: int = 5000, repair: bool = False, units: str = "m",
                      scale: float | list = 1.0, axes: list | None = None, center: bool = False, coarsen: bool = True,
                      max_hausdorff: float = DEFAULT_MAX_HAUSDORFF, feature_angle: float = DEFAULT_FEATURE_ANGLE,
                      *, bound: QualityBound = DEFAULT_BOUND) -> TetMesh:
    """Tet mesh of the closed surface in ``path``, about ``target_tets`` tets (±15 %).

    ``repair``: a surface with holes or self-intersections is repaired (MeshFix) instead of
    refused. ``units`` (one of UNITS) and ``scale`` take the file's coordinates to metres;
    ``scale`` is one factor or one per body axis (x, y, z). ``axes``: which file axis becomes each
    body axis, e.g. ``["z", "x", "y"]`` (signs allowed, "-y"; a rotation, not a mirror), applied
    before ``scale``;
    ``center``: translate so the uniform fill's centre of mass is the origin, the tet mesh's own
    (else the file's origin is kept). ``coarsen``: a surface too fine for the target is remeshed coarser, refused
    (ValueError naming ``max_hausdorff``) if that moves it by more than ``max_hausdorff`` of its
    bounding-box diagonal; edges sharper than ``feature_angle`` [deg] are kept. Without coarsening,
    a target below what TetGen needs for the surface raises ValueError. Quality bound: ``bound``.
    ``metadata["surface"]``: the weld/repair/coarsening record, the size in metres and what
    meshing changed (``rbadv.mesh.coarsen.surface_change``).
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"path: {str(path)!r} is not a file (allowed: an existing OBJ/PLY/STL/OFF surface)")
    repair, center, coarsen = (check_bool(k, x) for k, x in (("repair", repair), ("center", center),
                                                               ("coarsen", coarsen)))
    if units not in UNITS:
        raise ValueError(f"units: {units!r} is not a length unit (allowed: {', '.join(UNITS)})")
    scales = _check_scale(scale)
    rotation = _axes_matrix(axes)
    max_hausdorff = check_positive("max_hausdorff", max_hausdorff, high=1.0)
    feature_angle = check_positive("feature_angle", feature_angle, high=180.0)
    check_target_tets(target_tets)
    v, f, rec = load_surface(p, repair=repair)
    v = (v @ rotation.T) * (UNITS[units] * scales)
    vol = surface_volume(v, f)
    if vol < 0:
        f = f[:, [0, 2, 1]]
    if center:
        m, first, _ = surface_moments(v, f)
        rec["shift_m"] = (-first / m).tolist()
        v = v - first / m
    name = f"surface {p.name}"
    mesh = None
    if not (coarsen and len(f) / 2 > target_tets * (1 + TOLERANCE)):  # else certainly too fine
        mesh = tetrahedralize_to_target(v, np.asarray(f, np.int64), target_tets)
        if coarsen and mesh.num_tets > target_tets * (1 + TOLERANCE):
            mesh = None
    if mesh is None:
        mesh, _, _, rec["coarsening"] = coarsen_surface(v, f, target_tets, name=str(p), bound=bound,
                                                        feature_angle=feature_angle)
    mesh = finish(mesh, target_tets, name=name, bound=bound)
    if center:  # the meshed body's own centre of mass (a coarsened surface's differs from the file's)
        m, first, _ = tet_moments(mesh)
        mesh = TetMesh(mesh.vertices - first / m, mesh.tets, metadata=dict(mesh.metadata))
        v = v - first / m
        rec["shift_m"] = (np.asarray(rec["shift_m"]) - first / m).tolist()
    change = surface_change(v, f, *surface_mesh(mesh.vertices, mesh.tets), mesh)
    size = (mesh.vertices.max(0) - mesh.vertices.min(0)).tolist()
    rec.update(units=units, scale=scales.tolist(), axes=list(axes or AXES), size_m=size, surface_volume_m3=abs(vol), tet_volume_m3=float(mesh.volumes.sum()),
               tet_volume_change=change["volume_change"], change=change, max_hausdorff=max_hausdorff)
    mesh.metadata["surface"] = rec
    notes = []
    if rec["vertices_welded"]:
        notes.append(f"welded {rec['vertices_welded']} coincident vertices (duplicates, texture or normal seams)")
    if rec["repaired"]:
        r = rec["repair"]
        what = "" if r["volume_change"] is None else f", volume {100 * r['volume_change']:+.2f}%"
        notes.append(f"repaired with MeshFix ({r['problems']}; {r['faces_in']} -> {r['faces_out']} faces{what})")
    if "coarsening" in rec:
        c, mo = rec["coarsening"], change["moments"]
        notes.append(f"coarsened {c['faces_in']} -> {c['faces_out']} faces in {c['seconds']:.1f} s: Hausdorff"
                     f" {100 * change['hausdorff_rel']:.2f}% of the diagonal, volume {100 * change['volume_change']:+.2f}%,"
                     f" uniform-fill moments: mass {100 * mo['mass_change']:+.2f}%, com shift"
                     f" {100 * mo['com_shift']:.2f}% of the diagonal, second moments {100 * mo['second_moment_change']:.2f}%")
    notes.append(f"{mesh.num_tets} tets, {size[0]:.4g} x {size[1]:.4g} x {size[2]:.4g} m")
    print(f"rbadv: {p}: " + "; ".join(notes), file=sys.stderr)
    if "coarsening" in rec:
        check_hausdorff(change, max_hausdorff, name=str(p), target_tets=target_tets)
    return mesh
