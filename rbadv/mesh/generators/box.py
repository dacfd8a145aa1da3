"""Solid boxes: the paper's 5 cm cube, bars for stretch tests."""
from __future__ import annotations

import itertools

import numpy as np

from rbadv.mesh.tetmesh import TetMesh, orient_tets
from rbadv.mesh.checks import check_positive, check_target_tets
from rbadv.mesh.fit import finish, fit_resolution
from rbadv.mesh.generators.grid import grid_tets, lattice_points
from rbadv.mesh.tetgen import TOLERANCE, relative_miss
from rbadv.mesh.generators.surfaces import box_surface

METHODS = ("auto", "structured", "tetgen")
MAX_CELL_ASPECT = 2.0
"""largest allowed ratio of a structured cell's longest to shortest side"""


def structured_counts(size, target_tets: int) -> tuple[tuple[int, int, int], float] | None:
    """Cells per axis (nx, ny, nz) whose 6 nx ny nz tets come closest to ``target_tets``
    with cells no more elongated than MAX_CELL_ASPECT; returns (counts, relative miss),
    or None if no such grid exists. Among grids within 3 % of the target the most cubic
    cells win (the paper cube: 12^3 at +2 % rather than 11 x 11 x 14 at 0 %)."""
    size = np.asarray(size, np.float64)
    h = (size.prod() * 6.0 / target_tets) ** (1 / 3)
    ranges = [range(max(1, int(s / h / 1.5)), int(np.ceil(1.5 * s / h)) + 2) for s in size]
    best = None
    for c in itertools.product(*ranges):
        cell = size / np.array(c)
        aspect = cell.max() / cell.min()
        if aspect > MAX_CELL_ASPECT:
            continue
        miss = relative_miss(6 * int(np.prod(c)), target_tets)
        key = (abs(miss) > 0.03, round(aspect, 12) if abs(miss) <= 0.03 else 0.0, round(abs(miss), 12), c)
        if best is None or key < best[0]:
            best = (key, c, miss)
    return None if best is None else (tuple(int(k) for k in best[1]), best[2])


def box(size=(0.05, 0.05, 0.05), target_tets: int = 10164, method: str = "auto") -> TetMesh:
    """Tet mesh of an axis-aligned box of ``size`` (3,) [m] centred at the origin, about
    ``target_tets`` tets (±15 %); the paper's 5 cm cube has ~2,167 verts / 10,164 tets.

    ``method``: ``"structured"`` splits a grid of nx x ny x nz cells into six tets each
    (Freudenthal; the 5 cm cube at the paper size: 12^3 cells, 2,197 verts / 10,368
    tets, every tet congruent); ``"tetgen"`` meshes the box's surface with TetGen;
    ``"auto"`` (default) uses the structured grid when one with cells no more than
    MAX_CELL_ASPECT elongated hits the target within ±15 %, else TetGen.
    The volume is exact either way. Quality bound: ``quality.DEFAULT_BOUND``.
    """
    if method not in METHODS:
        raise ValueError(f"method: unknown {method!r} (allowed: {', '.join(METHODS)})")
    if isinstance(size, (str, bytes)) or np.ndim(size) != 1 or len(size) != 3:
        raise ValueError(f"size: {size!r} (allowed: three lengths [m], each in (0, 1000])")
    size = np.array([check_positive(f"size[{k}]", s, low=0.0, high=1e3) for k, s in enumerate(size)])
    check_target_tets(target_tets)
    fit = structured_counts(size, target_tets) if method != "tetgen" else None
    if method == "structured" and (fit is None or abs(fit[1]) > TOLERANCE):
        raise ValueError(
            f"target_tets: {target_tets} cannot be met within ±{100 * TOLERANCE:.0f}% by a structured grid of"
            f" size {tuple(size)} with cells at most {MAX_CELL_ASPECT}x elongated (allowed: method='tetgen' or 'auto')"
        )
    if fit is not None and abs(fit[1]) <= TOLERANCE:
        counts = fit[0]
        v = lattice_points(-size / 2, size / 2, counts)
        mesh = TetMesh(v, orient_tets(v, grid_tets(counts)))
        return finish(mesh, target_tets, name="box")
    h0 = (size.prod() * 6.0 / target_tets) ** (1 / 3)

    def build(res: int):
        counts = np.maximum(1, np.round(size / (h0 * 20.0 / res))).astype(int)
        return box_surface(size, counts)

    return fit_resolution(build, 20, target_tets, name="box", res_min=2, res_max=200)
