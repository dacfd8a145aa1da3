"""Hitting a target tet count with TetGen: iterate its maximum tet volume."""
from __future__ import annotations

import numpy as np

from rbadv.mesh import TetMesh, orient_tets

TOLERANCE = 0.15
"""allowed relative deviation of a generated mesh's tet count from its target"""
_AIM = 0.03  # stop the volume-bound search once within 3 %
FIT_AIM = 0.05  # stop the surface-resolution search once within 5 %


def tetrahedralize_bounded(vertices: np.ndarray, faces: np.ndarray, max_volume: float | None) -> TetMesh:
    """TetGen quality mesh (``-pq1.5/10``, as ``rbadv.mesh.tetrahedralize``) of a closed
    surface, with a working volume bound ``max_volume`` [m^3] (None: unbounded).

    Not the shared function itself, for two reasons (tetgen 0.8.4; docs/scenes.md#meshes): it
    passes ``maxvolume`` without ``fixedvolume=True``, which that wrapper then ignores (the
    same tet count for every bound); and TetGen's optimisation pass with a target maximum
    dihedral angle of 160 degrees (default 177) removes most slivers made of four surface
    points.
    """
    import tetgen

    kw = dict(order=1, mindihedral=10.0, minratio=1.5, quality=True, verbose=0, optmaxdihedral=160.0)
    if max_volume is not None:
        kw.update(maxvolume=float(max_volume), fixedvolume=True)
    tg = tetgen.TetGen(np.asarray(vertices, np.float64), np.asarray(faces, np.int32))
    v, t = tg.tetrahedralize(**kw)[:2]
    v = np.asarray(v, np.float64)
    t = np.asarray(t, np.int64)
    return TetMesh(v, orient_tets(v, t))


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
