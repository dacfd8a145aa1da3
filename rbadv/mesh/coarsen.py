"""A surface too fine for its tet target, coarsened, and what coarsening changed.

Isotropic remeshing (Botsch & Kobbelt 2004, ``gpytoolbox.remesh_botsch``: split, collapse, flip,
tangential smoothing, every vertex projected back onto the input; sharp edges above
``feature_angle`` kept as feature lines) to the edge length whose TetGen mesh meets the target.
A very fine input (more than ``PRE_DECIMATE`` times the faces asked) is first reduced by quadric
decimation (``fast_simplification``) so the remesher's cost stays bounded; the change is always
measured against the surface as read. Why isotropic and not quadric decimation alone (its
skinny triangles make TetGen's meshes fail the quality bound): docs/measurements/meshing/README.md.

The change is recorded as the symmetric Hausdorff distance relative to the bounding-box diagonal
(exact point-to-triangle distances from every vertex and face centroid of each surface to the
other), the volume change, and the ten moments of a uniform fill of the tet mesh against those of
the surface as read (:func:`moment_change`).
"""
from __future__ import annotations

import sys
import time

import numpy as np

from rbadv.mesh.repair import boundary_counts, self_intersections
from rbadv.mesh.quality import DEFAULT_BOUND, QualityBound, check_quality
from rbadv.mesh.tetgen import (FIT_AIM, TOLERANCE, relative_miss, surface_volume, tetrahedralize_bounded,
                               tetrahedralize_to_target)
from rbadv.mesh.tetmesh import TetMesh

DEFAULT_MAX_HAUSDORFF = 0.01
"""largest allowed Hausdorff distance of a coarsened surface, relative to its bounding-box diagonal"""
DEFAULT_FEATURE_ANGLE = 45.0
"""[deg] an edge whose faces meet at more than this (dihedral turn) is a sharp feature and is kept"""
TETS_PER_FACE = 1.8
"""first guess: TetGen's tets per surface triangle for an isotropic surface (measured 1.8-2.1)"""
PRE_DECIMATE = 4
"""a surface with more than this many times the faces asked is first decimated to that many"""
MAX_FACES = 2_000_000
"""largest surface accepted for coarsening (a million faces takes about 20 s here)"""
REMESH_ITERATIONS = 10
MAX_TRIES = 7


def _area(v: np.ndarray, f: np.ndarray) -> float:
    a = v[f]
    return float(0.5 * np.linalg.norm(np.cross(a[:, 1] - a[:, 0], a[:, 2] - a[:, 0]), axis=1).sum())


def diagonal(v: np.ndarray) -> float:
    """Bounding-box diagonal [m]."""
    return float(np.linalg.norm(v.max(0) - v.min(0)))


def hausdorff(v1: np.ndarray, f1: np.ndarray, v2: np.ndarray, f2: np.ndarray) -> float:
    """Symmetric Hausdorff distance [m] between two triangle surfaces, sampled at every vertex and
    face centroid of each (exact distances to the other surface's triangles: an AABB tree,
    ``gpytoolbox.squared_distance``). A lower bound of the exact value, tight at these samples."""
    import gpytoolbox

    def one_way(va, fa, vb, fb):
        p = np.vstack([va, va[fa].mean(1)])
        d2 = gpytoolbox.squared_distance(p, vb, np.asarray(fb, np.int32), use_cpp=True)[0]
        return float(np.sqrt(np.max(d2)))

    return max(one_way(v1, f1, v2, f2), one_way(v2, f2, v1, f1))


def _moments_of_tets(x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Unit-density (volume, first moments (3,), second moments (3, 3)) of signed tets x (T, 4, 3)."""
    vol = np.linalg.det(x[:, 1:] - x[:, :1]) / 6.0
    s = x.sum(1)
    first = (vol[:, None] * s).sum(0) / 4.0
    outer = np.einsum("tki,tkj->tij", x, x) + np.einsum("ti,tj->tij", s, s)
    second = (vol[:, None, None] * outer).sum(0) / 20.0
    return float(vol.sum()), first, second


def surface_moments(v: np.ndarray, f: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Ten moments of a uniform unit-density fill of a closed outward surface: (volume [m^3], first
    moments [m^4] (3,), second moments [m^5] (3, 3)) by the divergence theorem (cones from the origin)."""
    a = v[f]
    x = np.concatenate([np.zeros((len(f), 1, 3)), a], axis=1)
    return _moments_of_tets(x)


def tet_moments(mesh: TetMesh) -> tuple[float, np.ndarray, np.ndarray]:
    """Ten moments of a uniform unit-density fill of a tet mesh (as :func:`surface_moments`)."""
    return _moments_of_tets(mesh.vertices[mesh.tets])


def moment_change(v: np.ndarray, f: np.ndarray, mesh: TetMesh) -> dict:
    """The tet mesh's uniform-fill moments against the surface's: relative mass (volume) change,
    centre-of-mass shift relative to the diagonal, and the largest change of the second moments
    about the surface's centre of mass relative to their largest principal value."""
    m0, c0, s0 = surface_moments(v, f)
    m1, c1, s1 = tet_moments(mesh)
    com0, com1 = c0 / m0, c1 / m1

    def central(m, c, s, about):  # second moments about ``about``
        return s - np.outer(c, about) - np.outer(about, c) + m * np.outer(about, about)

    j0, j1 = central(m0, c0, s0, com0), central(m1, c1, s1, com0)
    scale = float(np.abs(np.linalg.eigvalsh(j0)).max())
    return dict(mass_change=(m1 - m0) / m0, com_shift=float(np.linalg.norm(com1 - com0)) / diagonal(v),
                second_moment_change=float(np.abs(j1 - j0).max()) / scale)


def closed_and_clean(v: np.ndarray, f: np.ndarray) -> bool:
    """Closed, manifold and free of self-intersections (what TetGen needs)."""
    open_e, nonmanifold = boundary_counts(f)
    return not open_e and not nonmanifold and self_intersections(v, f) == 0


def _pre_decimate(v: np.ndarray, f: np.ndarray, faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation to ``faces`` faces (unchanged if it would leave the surface open,
    non-manifold or self-intersecting)."""
    import fast_simplification

    v2, f2 = fast_simplification.simplify(np.ascontiguousarray(v, np.float64), np.ascontiguousarray(f, np.int32),
                                          target_count=int(faces))
    v2, f2 = np.asarray(v2, np.float64), np.asarray(f2, np.int64)
    return (v2, f2) if closed_and_clean(v2, f2) else (v, f)


def remesh(v: np.ndarray, f: np.ndarray, edge: float, *, feature_angle: float = DEFAULT_FEATURE_ANGLE):
    """Isotropic remesh of a closed manifold surface to edge length ``edge`` [m], projected onto
    it, edges sharper than ``feature_angle`` [deg] kept."""
    import warnings

    import gpytoolbox

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        v2, f2 = gpytoolbox.remesh_botsch(np.ascontiguousarray(v, np.float64), np.ascontiguousarray(f, np.int32),
                                          i=REMESH_ITERATIONS, h=float(edge), project=True,
                                          detect_feature_edges=True, feature_dihedral_threshold=float(feature_angle))
    return np.asarray(v2, np.float64), np.asarray(f2, np.int64)


def _say(message: str, t0: float, progress: bool) -> None:
    if progress and time.perf_counter() - t0 > 2.0:
        print(f"rbadv: coarsening: {message} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)


def coarsen_surface(v: np.ndarray, f: np.ndarray, target_tets: int, *, name: str, bound: QualityBound = DEFAULT_BOUND,
                    feature_angle: float = DEFAULT_FEATURE_ANGLE, progress: bool = True):
    """The finest isotropic remesh of the closed surface (v, f) whose TetGen mesh (no volume bound)
    has at most ``target_tets`` (+5 %) tets and at least 75 % of them, and whose mesh at the target
    (the volume-bound search fills up to it) meets ``bound``. Sharp edges are kept where that gives
    a clean surface and a mesh within ``bound``, else smoothed (a scan's filled holes).
    Returns (tet mesh, vertices, faces, record); ValueError naming ``target_tets`` if no remesh
    comes within reach."""
    if len(f) > MAX_FACES:
        raise ValueError(f"{name}: {len(f)} faces (allowed: at most {MAX_FACES} for coarsening;"
                         " decimate the surface first, e.g. in MeshLab)")
    t0 = time.perf_counter()
    faces_asked = target_tets / TETS_PER_FACE
    vin, fin = v, f
    if len(f) > PRE_DECIMATE * faces_asked:
        vin, fin = _pre_decimate(v, f, PRE_DECIMATE * faces_asked)
        _say(f"{len(f)} -> {len(fin)} faces by quadric decimation", t0, progress)
    edge = float(np.sqrt(4.0 * _area(vin, fin) / (np.sqrt(3.0) * faces_asked)))
    tries, found = [], None
    for _ in range(MAX_TRIES):
        n = None
        # a kept sharp edge folds the surface at some lengths and not at others 1-2 % away; where
        # it does not fold but its mesh misses the quality bound, the edge is smoothed instead
        plan = [(1.0, feature_angle), (0.985, feature_angle), (1.015, feature_angle), (1.0, 180.0)]
        i = 0
        while i < len(plan):
            stretch, angle = plan[i]
            i += 1
            v2, f2 = remesh(vin, fin, edge * stretch, feature_angle=angle)
            entry = dict(edge_m=edge * stretch, feature_angle=angle, faces=int(len(f2)), clean=closed_and_clean(v2, f2))
            tries.append(entry)
            if not entry["clean"]:
                continue
            n = entry["tets_unbounded"] = tetrahedralize_bounded(v2, f2, None).num_tets
            _say(f"edge {edge * stretch:.3g} m: {len(f2)} faces, {n} tets", t0, progress)
            if not target_tets * 0.75 <= n <= target_tets * (1 + FIT_AIM):
                break  # the size is wrong whatever the features
            mesh = tetrahedralize_to_target(v2, f2, target_tets)
            try:
                check_quality(mesh, bound)
            except RuntimeError:
                entry["quality"] = False
                i = len(plan) - 1 if angle != 180.0 else len(plan)
                continue
            if abs(relative_miss(mesh.num_tets, target_tets)) <= TOLERANCE:
                found = (mesh, v2, f2)
                break
        if found is not None:
            break
        if n is None:
            edge *= 0.93  # folded or poor at this size: a slightly finer surface
        else:  # tets ~ faces ~ edge^-2
            edge *= float(np.clip((n / target_tets) ** 0.5 * (1.02 if n > target_tets else 0.98), 0.7, 1.4))
    if found is None:
        raise ValueError(f"target_tets: {target_tets} is out of reach for {name}: no coarsened surface meshes to it"
                         f" within the quality bound (unbounded tets tried: {[t.get('tets_unbounded') for t in tries]};"
                         " allowed: another target_tets)")
    rec = dict(tool=f"gpytoolbox.remesh_botsch (isotropic, projected; sharp edges > {feature_angle:g} deg kept"
               " where clean)", faces_in=int(len(f)), faces_remeshed_from=int(len(fin)), faces_out=int(len(found[2])),
               features_kept=tries[-1]["feature_angle"] < 180.0, tries=tries, seconds=time.perf_counter() - t0)
    return found[0], found[1], found[2], rec


def surface_change(v: np.ndarray, f: np.ndarray, vc: np.ndarray, fc: np.ndarray, mesh: TetMesh) -> dict:
    """What meshing changed: Hausdorff distance of the coarsened surface (vc, fc) from (v, f)
    relative to the diagonal, its volume change, and :func:`moment_change` of the tet mesh."""
    vol0 = abs(surface_volume(v, f))
    vol1 = abs(surface_volume(vc, fc))
    return dict(hausdorff_rel=hausdorff(v, f, vc, fc) / diagonal(v), diagonal_m=diagonal(v),
                volume_change=(vol1 - vol0) / vol0, moments=moment_change(v, f, mesh))


def check_hausdorff(change: dict, max_hausdorff: float, *, name: str, target_tets: int) -> None:
    """ValueError naming ``max_hausdorff`` when the coarsening moved the surface too far."""
    if change["hausdorff_rel"] > max_hausdorff:
        raise ValueError(f"max_hausdorff: coarsening {name} to {target_tets} tets moves its surface by"
                         f" {100 * change['hausdorff_rel']:.2f}% of its diagonal (allowed: <= {100 * max_hausdorff:.2f}%;"
                         " ask for more target_tets, or a larger max_hausdorff)")


__all__ = ["DEFAULT_MAX_HAUSDORFF", "DEFAULT_FEATURE_ANGLE", "closed_and_clean", "coarsen_surface", "surface_change",
           "check_hausdorff", "hausdorff", "surface_moments", "tet_moments", "moment_change", "remesh", "diagonal"]
