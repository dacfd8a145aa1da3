"""Tetrahedron quality metrics and the bounds every generated mesh is checked against."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rbadv.mesh.tetmesh import TetMesh

METRICS = ("radius_ratio", "mean_ratio")


def tet_quality(mesh: TetMesh, metric: str = "radius_ratio") -> np.ndarray:
    """Per-tet shape quality, shape (T,), in [0, 1]; 1 for the regular tetrahedron, 0 for
    a flat one, negative for an inverted tet.

    ``metric``:
    - ``"radius_ratio"``: 3 r_in / R_circ (inscribed over circumscribed radius,
      normalised); sensitive to every degenerate shape, slivers included.
    - ``"mean_ratio"``: 12 (3 V)^(2/3) / sum of squared edge lengths.
    """
    if metric not in METRICS:
        raise ValueError(f"metric: unknown {metric!r} (allowed: {', '.join(METRICS)})")
    x = mesh.vertices[mesh.tets]  # (T, 4, 3)
    d = x[:, 1:] - x[:, :1]
    vol = np.linalg.det(d) / 6.0
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    length = np.stack([np.linalg.norm(x[:, i] - x[:, j], axis=1) for i, j in pairs], 1)
    sign = np.sign(vol)
    if metric == "mean_ratio":
        q = 12.0 * np.cbrt(3.0 * np.abs(vol)) ** 2 / (length**2).sum(1)
        return sign * q
    # opposite edge pairs: (01, 23), (02, 13), (03, 12)
    aA = length[:, 0] * length[:, 5]
    bB = length[:, 1] * length[:, 4]
    cC = length[:, 2] * length[:, 3]
    prod = (aA + bB + cC) * (aA + bB - cC) * (aA - bB + cC) * (-aA + bB + cC)
    area = 0.0
    for f in ((1, 2, 3), (0, 2, 3), (0, 1, 3), (0, 1, 2)):
        area = area + 0.5 * np.linalg.norm(np.cross(x[:, f[1]] - x[:, f[0]], x[:, f[2]] - x[:, f[0]]), axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        r_in = 3.0 * np.abs(vol) / area
        r_circ = np.sqrt(np.maximum(prod, 0.0)) / (24.0 * np.abs(vol))
        q = np.where(np.abs(vol) > 0, 3.0 * r_in / r_circ, 0.0)
    return sign * q


@dataclass(frozen=True)
class QualityBound:
    """A bound on the radius-ratio quality of a generated mesh."""

    min_quality: float
    """smallest allowed per-tet radius ratio, in (0, 1)"""
    sliver_threshold: float
    """a tet with radius ratio below this counts as poor, in (0, 1)"""
    max_poor_fraction: float
    """largest allowed fraction of poor tets, in [0, 1]"""


DEFAULT_BOUND = QualityBound(min_quality=0.03, sliver_threshold=0.2, max_poor_fraction=0.03)
"""Every generator's bound: no tet with radius ratio below 0.03, at most 3 % below 0.2 (TetGen
runs with radius-edge ratio <= 1.5 and dihedral angles >= 10 degrees; the paper-size meshes'
margins: docs/scenes.md#meshes)."""


def check_quality(mesh: TetMesh, bound: QualityBound = DEFAULT_BOUND, *, name: str = "mesh") -> np.ndarray:
    """Raise RuntimeError if ``mesh`` violates ``bound``; return the radius ratios (T,)."""
    q = tet_quality(mesh)
    if not np.isfinite(q).all():
        raise RuntimeError(f"{name}: tet quality contains NaN or Inf")
    qmin = float(q.min())
    poor = float((q < bound.sliver_threshold).mean())
    if qmin < bound.min_quality:
        raise RuntimeError(
            f"{name}: min tet radius ratio {qmin:.4f} < bound {bound.min_quality} (tet {int(q.argmin())})"
        )
    if poor > bound.max_poor_fraction:
        raise RuntimeError(
            f"{name}: {100 * poor:.2f}% of tets have radius ratio < {bound.sliver_threshold}"
            f" (allowed: at most {100 * bound.max_poor_fraction:.1f}%)"
        )
    return q
