"""Search a surface resolution so TetGen meets a tet-count target, then check the result."""
from __future__ import annotations

from typing import Callable

import numpy as np

from rbadv.mesh.tetmesh import TetMesh, validate_mesh
from rbadv.mesh.quality import DEFAULT_BOUND, QualityBound, check_quality
from rbadv.mesh.tetgen import FIT_AIM, TOLERANCE, check_count, relative_miss, tetrahedralize_to_target

Surface = tuple[np.ndarray, np.ndarray]


def finish(mesh: TetMesh, target_tets: int, *, name: str, bound: QualityBound = DEFAULT_BOUND) -> TetMesh:
    """Validate a generated mesh (orientation, closed surface), its count and its quality;
    raise (ValueError for a missed count, RuntimeError for poor quality) or return it."""
    validate_mesh(mesh, name=name)
    check_count(mesh, target_tets, name=name)
    check_quality(mesh, bound, name=name)
    return mesh


def _passes(mesh: TetMesh, bound: QualityBound) -> bool:
    try:
        check_quality(mesh, bound)
        return True
    except RuntimeError:
        return False


def fit_resolution(
    build: Callable[[int], Surface],
    res0: int,
    target_tets: int,
    *,
    name: str,
    res_min: int,
    res_max: int,
    bound: QualityBound = DEFAULT_BOUND,
    max_tries: int = 8,
) -> TetMesh:
    """Tetrahedralise ``build(res)`` (a closed surface, finer for larger integer ``res``)
    to ``target_tets``, starting at ``res0``.

    Stops at the first mesh within 5 % of the target that meets ``bound``; otherwise the
    resolution is stepped (towards the target count, or to a neighbour when only the
    quality failed), at most ``max_tries`` surfaces. Returns the mesh closest to the target
    among those meeting ``bound`` (ties: the coarser surface), checked by ``finish``.
    """
    tried: dict[int, tuple[TetMesh, bool]] = {}
    res = int(np.clip(res0, res_min, res_max))
    for _ in range(max_tries):
        v, f = build(res)
        mesh = tetrahedralize_to_target(v, f, target_tets)
        ok = _passes(mesh, bound)
        tried[res] = (mesh, ok)
        miss = relative_miss(mesh.num_tets, target_tets)
        if abs(miss) <= FIT_AIM and ok:
            break
        if abs(miss) <= FIT_AIM:  # right size, poor quality: try the nearest untried neighbour
            candidates = [r for d in range(1, 4) for r in (res + d, res - d)]
        else:  # the count of a surface-limited mesh grows about like res^2.5
            factor = (target_tets / mesh.num_tets) ** (1 / 2.5)
            step = int(round(res * factor)) - res or (-1 if miss > 0 else 1)
            sign = 1 if step > 0 else -1
            candidates = [res + step + sign * k for k in range(0, 4)]
        candidates = [r for r in candidates if res_min <= r <= res_max and r not in tried]
        if not candidates:
            break
        res = candidates[0]

    def rank(r):
        mesh, ok = tried[r]
        return (not ok, abs(relative_miss(mesh.num_tets, target_tets)) > TOLERANCE,
                abs(relative_miss(mesh.num_tets, target_tets)), r)

    best = min(tried, key=rank)
    return finish(tried[best][0], target_tets, name=name, bound=bound)
