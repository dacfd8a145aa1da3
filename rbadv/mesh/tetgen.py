"""TetGen, the one wrapper: a closed surface tetrahedralised, with a working volume bound, and to
a target tet count (its maximum tet volume searched)."""
from __future__ import annotations

import numpy as np

from rbadv.mesh.tetmesh import TetMesh, orient_tets

TOLERANCE = 0.15
"""allowed relative deviation of a generated mesh's tet count from its target"""
_AIM = 0.03  # stop the volume-bound search once within 3 %
FIT_AIM = 0.05  # stop the surface-resolution search once within 5 %
SLIVER_DIHEDRAL = 160.0
"""TetGen's optimisation target for the largest dihedral angle [deg] of the generators' meshes
(its default 177 leaves slivers made of four surface points; docs/scenes.md#meshes)"""


def tetrahedralize(vertices: np.ndarray, faces: np.ndarray, *, max_volume: float | None = None,
                   min_ratio: float = 1.5, opt_max_dihedral: float | None = None) -> TetMesh:
    """TetGen quality mesh (``-pq<min_ratio>/10``) of a closed outward triangle surface
    (vertices (N, 3) [m], faces (F, 3)); every tet positively oriented.

    max_volume [m^3] bounds the tets' volume (smaller: more tets; None: unbounded); the tetgen
    wrapper ignores ``maxvolume`` unless ``fixedvolume`` is set, so both are passed.
    opt_max_dihedral [deg]: the target of TetGen's optimisation pass (None: TetGen's default).
    """
    import tetgen

    kw = dict(order=1, mindihedral=10.0, minratio=min_ratio, quality=True, verbose=0)
    if opt_max_dihedral is not None:
        kw["optmaxdihedral"] = float(opt_max_dihedral)
    if max_volume is not None:
        if not (np.isfinite(max_volume) and max_volume > 0):
            raise ValueError(f"max_volume: {max_volume!r} outside the allowed range (0, inf) m^3")
        kw.update(maxvolume=float(max_volume), fixedvolume=True)
    tg = tetgen.TetGen(np.asarray(vertices, np.float64), np.asarray(faces, np.int32))
    v, t = tg.tetrahedralize(**kw)[:2]
    v = np.asarray(v, np.float64)
    t = np.asarray(t, np.int64)
    return TetMesh(v, orient_tets(v, t))


def tetrahedralize_bounded(vertices: np.ndarray, faces: np.ndarray, max_volume: float | None) -> TetMesh:
    """The generators' mesh: :func:`tetrahedralize` with the sliver pass (``SLIVER_DIHEDRAL``)."""
    return tetrahedralize(vertices, faces, max_volume=max_volume, opt_max_dihedral=SLIVER_DIHEDRAL)


def surface_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume [m^3] of a closed outward triangle surface (divergence theorem)."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def relative_miss(num_tets: int, target_tets: int) -> float:
    """(num_tets - target) / target."""
    return (num_tets - target_tets) / target_tets


def tetrahedralize_to_target(
    vertices: np.ndarray, faces: np.ndarray, target_tets: int, *, max_iterations: int = 10
) -> TetMesh:
    """TetGen quality mesh of a closed surface with about ``target_tets`` tets.

    Starts from the mesh without a volume bound (the fewest tets TetGen makes for this
    surface) and then searches the maximum tet volume [m^3] on a log scale (secant steps).
    Returns the closest mesh found; the caller checks the tolerance (a surface that is
    too fine for the target cannot be fixed here).
    """
    vol = abs(surface_volume(vertices, faces))
    if not vol > 0:
        raise ValueError(f"surface: enclosed volume {vol:g} m^3 (allowed: a closed surface enclosing a volume)")
    best = tetrahedralize_bounded(vertices, faces, None)
    if best.num_tets >= target_tets * (1 - _AIM):
        return best
    # log T ~ log(vol / maxvol) for volume-limited meshes: start with a guess and use secant steps
    history = []
    x = np.log(vol / target_tets * 2.0)  # TetGen's tets average well below the bound
    for _ in range(max_iterations):
        mesh = tetrahedralize_bounded(vertices, faces, float(np.exp(x)))
        y = np.log(mesh.num_tets / target_tets)
        if abs(relative_miss(mesh.num_tets, target_tets)) < abs(relative_miss(best.num_tets, target_tets)):
            best = mesh
        if abs(relative_miss(mesh.num_tets, target_tets)) <= _AIM:
            break
        history.append((x, y))
        if len(history) >= 2:
            (x0, y0), (x1, y1) = history[-2], history[-1]
            slope = (y1 - y0) / (x1 - x0) if x1 != x0 else -1.0
            slope = min(max(slope, -3.0), -0.3)  # T decreases with the bound
        else:
            slope = -1.0
        x = x - y / slope
    return best


def check_count(mesh: TetMesh, target_tets: int, *, name: str) -> None:
    """Raise ValueError (naming ``target_tets``) if the best mesh found misses the target by
    more than TOLERANCE: the target is out of reach for this shape and size."""
    miss = relative_miss(mesh.num_tets, target_tets)
    if abs(miss) > TOLERANCE:
        raise ValueError(
            f"target_tets: {target_tets} is out of reach for this {name}: the closest mesh has"
            f" {mesh.num_tets} tets ({100 * miss:+.1f}%; allowed: within ±{100 * TOLERANCE:.0f}%)"
        )

