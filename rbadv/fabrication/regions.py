"""Regions of a tet mesh (the tets of one material) as surfaces a printer can take: their
boundary with vertex contacts split (``region_surface``), the edges where a region meets itself
(``edge_defects``), and the repair that removes those (``make_manifold``)."""
from __future__ import annotations

import numpy as np

from rbadv.mesh.tetmesh import surface_mesh

def region_surface(vertices: np.ndarray, tets: np.ndarray, mask: np.ndarray, *,
                   split: bool = True, with_ids: bool = False):
    """(vertices, faces) of the boundary of the tets in ``mask``, outward, renumbered.

    ``split``: where the region touches itself at a vertex only (two fans of faces sharing it), the
    vertex gets one copy per fan (per set of the region's tets joined through faces at it), each
    moved ``NUDGE`` x the body's size towards its own tets, so an STL reader, which merges equal
    positions, sees a closed 2-manifold (parts that kiss at a point are printed a micrometre apart).
    Edges the region meets itself along stay (``edge_defects``). ``with_ids``: also each output
    vertex's mesh vertex."""
    from rbadv.mesh.tetmesh import _TET_FACES

    sub = np.asarray(tets)[mask]
    if not split:
        return surface_mesh(vertices, sub)
    n = len(sub)
    corner = np.arange(4 * n).reshape(n, 4)  # corner (t, i) -> id 4 t + i
    parent = np.arange(4 * n)

    def find(x):
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:
            parent[x], x = root, parent[x]
        return root

    fl = sub[:, _TET_FACES].reshape(-1, 3)  # (4n, 3), face f of tet f // 4, local face f % 4
    key = np.sort(fl, axis=1)
    order = np.lexsort(key.T[::-1])
    ks = key[order]
    same = np.flatnonzero((ks[1:] == ks[:-1]).all(axis=1))
    for s0 in same:  # an interior face: join the two tets' corners at its three vertices
        f1, f2 = order[s0], order[s0 + 1]
        t1, t2 = f1 // 4, f2 // 4
        for v in fl[f1]:
            a = find(corner[t1, int(np.flatnonzero(sub[t1] == v)[0])])
            b = find(corner[t2, int(np.flatnonzero(sub[t2] == v)[0])])
            if a != b:
                parent[a] = b
    counts = np.zeros(len(fl), dtype=np.int64)
    np.add.at(counts, order[same], 1)
    np.add.at(counts, order[same + 1], 1)
    bnd = np.flatnonzero(counts == 0)
    tri_local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
    roots = np.array([find(c) for c in range(4 * n)])
    cf = roots[(4 * (bnd // 4))[:, None] + tri_local[bnd % 4]]  # boundary faces in corner roots
    used, inverse = np.unique(cf, return_inverse=True)
    vid = sub.reshape(-1)[used]  # the mesh vertex of each copy
    pos = np.asarray(vertices, dtype=np.float64)[vid].copy()
    multi = np.bincount(vid, minlength=len(vertices))[vid] > 1
    if multi.any():
        size = float(np.linalg.norm(np.ptp(vertices, axis=0)))
        cent = np.asarray(vertices)[sub].mean(axis=1)  # (n, 3)
        for j in np.flatnonzero(multi):  # towards the centroid of the tets holding this copy
            ts = np.flatnonzero((roots.reshape(n, 4) == used[j]).any(axis=1))
            d = cent[ts].mean(axis=0) - pos[j]
            pos[j] += NUDGE * size * d / max(np.linalg.norm(d), 1e-300)
    if with_ids:
        return pos, inverse.reshape(cf.shape), vid
    return pos, inverse.reshape(cf.shape)


NUDGE = 1e-7
"""how far a split vertex's copies move apart, relative to the body's size (0.1 m: 10 nm, a few float32
ulps at that size, below any printer's resolution)"""


def edge_defects(vertices, tets, mask) -> np.ndarray:
    """Mesh-vertex pairs (E, 2) of the edges that the split surface of ``mask``'s region (``region_surface``)
    does not have in exactly two faces: where the region meets itself along an edge."""
    _, f, vid = region_surface(vertices, tets, mask, with_ids=True)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    key, counts = np.unique(e, axis=0, return_counts=True)
    return np.unique(np.sort(vid[key[counts != 2]], axis=1), axis=0)


def make_manifold(index: np.ndarray, vertices, tets: np.ndarray, materials: list[int], volumes: np.ndarray, *,
                  movable: np.ndarray | None = None, max_rounds: int = 2000) -> tuple[np.ndarray, int]:
    """Reassign tets until every region in ``materials`` has a closed 2-manifold split surface
    (``region_surface``: vertex contacts are split, edge contacts are not). At an edge where region R
    meets itself, the tets around it either all join R (fill) or R's tets there all take the
    material with most volume among the others (clear), whichever moves less volume. Returns
    (new index, tets changed); RuntimeError after ``max_rounds`` repairs. ``movable`` (T,) bool: only
    these tets may change."""
    index = index.copy()
    tets = np.asarray(tets)
    movable = np.ones(len(index), dtype=bool) if movable is None else np.asarray(movable, dtype=bool)
    changed = np.zeros(len(index), dtype=bool)
    for _ in range(max_rounds):
        fixed = False
        for k in materials:
            mask = index == k
            if not mask.any():
                continue
            edges = edge_defects(vertices, tets, mask)
            if not len(edges):
                continue
            for a, b in edges:  # the ring of each edge, while it is still a defect of this region
                ring = np.flatnonzero((tets == a).any(axis=1) & (tets == b).any(axis=1) & movable)
                if (index[ring] == k).any() and not (index[ring] == k).all():
                    _fill_or_clear(index, ring, k, volumes, changed)
            fixed = True
            break
        if not fixed:
            return index, int(changed.sum())
    raise RuntimeError(f"make_manifold: regions still not manifold after {max_rounds} rounds")


def _fill_or_clear(index, ids, k, volumes, changed) -> None:
    """Around one defect of region k (tets ``ids``): fill or clear, whichever moves less volume."""
    vals = index[ids]
    inside = vals == k
    v_in, v_out = volumes[ids][inside].sum(), volumes[ids][~inside].sum()
    if v_out <= v_in:
        moved, to = ids[~inside], k
    else:
        others = vals[~inside]
        to = max(set(others.tolist()), key=lambda m: volumes[ids][vals == m].sum())
        moved = ids[inside]
    index[moved] = to
    changed[moved] = True


