"""A continuous material field rounded onto a palette, with the ten moments kept exact by infill.

``assign_palette`` (docs/design.md, "Palettes"):
1. *Smoothing.* The field's mass density rho alpha and log10 of its stiffness E alpha^3 are averaged
   over face-neighbouring tets ``smoothing`` times: a part must be a region a printer can make,
   not a salt-and-pepper of single tets.
2. *Continuous projection.* The smoothed per-tet mass is projected onto the reference's ten
   moments inside the palette's hull (from the lightest entry, air or the sparsest infill, to the
   densest solid). The projection adds a quadratic polynomial of position to the mass density,
   so its level sets, where the rounding switches material, are smooth (for moment-only goals
   the best material boundary is a quadric: Spin-It Faster, Sawhney et al. 2017).
3. *Rounding.* A tet whose projected density only a solid material reaches (above every infill's
   range) becomes that solid where it is above a threshold chosen so the solid takes the mass the
   projection gave those tets; otherwise the infilled material whose range holds its density and
   whose stiffness at that infill is closest to the field's, or void (air) below every range.
4. *Exact moments.* The infill fractions are re-fitted (``fit_infill``): the per-tet masses of
   the infilled tets are projected onto the ten moments inside the boxes their infill allows
   (phi rho_s V, phi in [infill_min, 1]), solids and voids fixed; E and the viscosity follow
   (Gibson-Ashby). A palette without an infilled material has no continuous knob, and an object
   whose solid parts leave the infill no room is refused, with the projection's reason.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rbadv.fabrication.palette import AIR_DENSITY, Palette
from rbadv.field.material_field import MaterialField
from rbadv.moments.matrix import body_size, moment_matrix, relative_moment_errors
from rbadv.moments.projection import project_moments

FORMAT_VERSION = 1


@dataclass
class PaletteAssignment:
    """Which palette entry each tet is built from, at which infill."""

    palette: Palette
    index: np.ndarray
    """(T,) int: position in ``palette.names`` (the last one 'void' where the palette allows it)"""
    infill: np.ndarray
    """(T,) infill fraction [-] (1 for solid materials and voids)"""
    relative_moment_errors: np.ndarray
    """(10,) |moments - reference| / scale of the assigned object"""
    smoothing: int = 0
    """passes of neighbour averaging before the rounding"""
    manifold_changes: int = 0
    """tets reassigned to make every material's region manifold"""

    @property
    def num_tets(self) -> int:
        return int(self.index.shape[0])

    def material_field(self) -> MaterialField:
        """The assignment as the simulator's per-tet field (alpha 1, but VOID_ALPHA in voids)."""
        e = self.palette.effective(self.index, self.infill)
        return MaterialField(e["E"], e["nu"], e["rho"], e["alpha"], e["viscosity"])

    def densities(self) -> np.ndarray:
        """(T,) mass per volume as built [kg/m^3] (air in voids)"""
        return self.palette.density(self.index, self.infill)

    def counts(self) -> dict[str, int]:
        """tets per palette entry"""
        return {n: int((self.index == k).sum()) for k, n in enumerate(self.palette.names)}

    def save(self, path) -> None:
        """Atomic ``.npz`` (the palette by name; ``load`` takes the palette itself)."""
        from rbadv.recording.atomic import savez

        savez(path, format_version=FORMAT_VERSION, palette=self.palette.name, names=np.array(self.palette.names),
              index=self.index, infill=self.infill, relative_moment_errors=self.relative_moment_errors,
              smoothing=self.smoothing, manifold_changes=self.manifold_changes)

    @classmethod
    def load(cls, path, palette: Palette) -> "PaletteAssignment":
        with np.load(path) as z:
            if int(z["format_version"]) != FORMAT_VERSION or tuple(z["names"]) != palette.names:
                raise ValueError(f"{path}: palette: written for {str(z['palette'])} {tuple(z['names'])}, not"
                                 f" {palette.name} {palette.names}")
            return cls(palette, z["index"].astype(np.int64), z["infill"].astype(np.float64),
                       z["relative_moment_errors"], int(z["smoothing"]), int(z["manifold_changes"]))


def tet_neighbours(tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Face-adjacent tet pairs (i, j), each pair once: two (P,) int arrays."""
    from rbadv.mesh.tetmesh import _TET_FACES

    faces = np.sort(tets[:, _TET_FACES].reshape(-1, 3), axis=1)
    owner = np.repeat(np.arange(len(tets)), 4)
    order = np.lexsort(faces.T[::-1])
    f, o = faces[order], owner[order]
    same = (f[1:] == f[:-1]).all(axis=1)
    return o[:-1][same], o[1:][same]


def smooth(values: np.ndarray, volumes: np.ndarray, pairs, rounds: int) -> np.ndarray:
    """``rounds`` passes of the volume-weighted mean over each tet and its face neighbours."""
    i, j = pairs
    v = np.asarray(values, dtype=np.float64).copy()
    for _ in range(rounds):
        num = v * volumes
        den = volumes.copy()
        np.add.at(num, i, v[j] * volumes[j])
        np.add.at(den, i, volumes[j])
        np.add.at(num, j, v[i] * volumes[i])
        np.add.at(den, j, volumes[i])
        v = num / den
    return v


def _mass_box(palette: Palette, index: np.ndarray, V: np.ndarray):
    """Per-tet mass bounds [kg] of an assignment: infill range x rho V; fixed for solids and voids."""
    S = len(palette.materials)
    rho = np.array([m.rho for m in palette.materials] + [AIR_DENSITY])
    lo_f = np.array([palette.infill_range(k)[0] for k in range(S)] + [1.0])
    return rho[index] * lo_f[index] * V, rho[index] * V


def round_to_palette(field: MaterialField, palette: Palette, vertices, tets, m_ref, *, smoothing: int = 2):
    """Steps 1-3 of the module doc: (index (T,), infill guess (T,))."""
    from rbadv.mesh.tetmesh import signed_volumes

    vertices = np.asarray(vertices, dtype=np.float64)
    tets = np.asarray(tets)
    V = signed_volumes(vertices, tets)
    pairs = tet_neighbours(tets)
    r = smooth(field.rho * field.alpha, V, pairs, smoothing)
    logE = smooth(np.log10(np.maximum(field.E * field.alpha**3, 1e-30)), V, pairs, smoothing)
    S = len(palette.materials)
    rho = np.array([m.rho for m in palette.materials])
    lo_f = np.array([palette.infill_range(k)[0] for k in range(S)])
    fill = np.array([m.infill for m in palette.materials])
    if not fill.any():
        raise ValueError(f"palette {palette.name}: no material may be infilled, so no continuous knob keeps the"
                         " ten moments exact (allowed: at least one material with infill = true)")
    r_lo = min(AIR_DENSITY if palette.void else np.inf, float((rho * lo_f).min()))
    r_hi = float(rho.max())
    A = moment_matrix(vertices, tets)
    L = body_size(vertices)
    top_fill = float(rho[fill].max())
    solids = [k for k in np.argsort(-rho) if not fill[k] and rho[k] > top_fill]
    index = np.full(len(V), -1, dtype=np.int64)
    phi = np.ones(len(V))
    # the continuous projection inside the hull; then, while some free tet needs a density no infill
    # reaches, the densest solid takes the free tets where the projection puts the most mass: as
    # many as carry half the free tets' mass above the densest infill's mid-range, and the rest is
    # projected again around them (the solid grows where the moments want mass)
    mid = top_fill * (1.0 + palette.infill_min) / 2.0
    w0 = np.clip(r, r_lo, mid) * V
    d, added, share = None, None, 0.5
    for _ in range(2 * len(V) + 2):
        free = index < 0
        lo_w = np.where(free, r_lo * V, rho[np.maximum(index, 0)] * V)
        hi_w = np.where(free, r_hi * V, lo_w)
        try:
            d = project_moments(np.clip(w0, lo_w, hi_w), A, m_ref, lo_w, hi_w, length=L).w / V
        except ValueError as e:
            if added is None:
                raise ValueError(f"palette {palette.name}: its materials cannot make an object with the reference's"
                                 f" ten moments ({e})") from None
            index[added] = -1  # that growth overshot: undo it and grow by half as much
            if len(added) == 1:
                raise ValueError(f"palette {palette.name}: no placement of its solid found that the infill can"
                                 f" balance to the reference's ten moments ({e})") from None
            share, added = share / 2.0, None
            continue
        over = free & (d > top_fill * (1 + 1e-9))
        if not over.any():
            break
        if not solids:
            raise ValueError(f"palette {palette.name}: densities up to {d.max():.6g} kg/m^3 are needed, the densest"
                             f" infill reaches {top_fill:g} kg/m^3 and there is no denser solid")
        k = solids[0]
        ids = np.flatnonzero(free)[np.argsort(-d[free])]
        excess = float(((d[ids] - mid) * V[ids]).sum())
        gain = np.cumsum((rho[k] - mid) * V[ids])
        n = max(1, int(np.searchsorted(gain, share * max(excess, 0.0))))
        added = ids[:n]
        index[added] = k
    rest = index < 0
    cand = [k for k in range(S) if fill[k]]
    best = np.full(len(V), np.inf)
    for k in cand:
        ph = np.clip(d / rho[k], lo_f[k], 1.0)
        inside = (d >= rho[k] * lo_f[k] * (1 - 1e-12)) | (rho[k] * lo_f[k] == rho[fill].min() * lo_f[fill].min())
        c = np.abs(np.log10(palette.infill_coefficient * ph**palette.infill_exponent * palette.materials[k].E) - logE)
        c = np.where(inside, c, c + 1e3)  # a range that holds the density first
        take = rest & (c < best)
        best[take] = c[take]
        index[take] = k
        phi[take] = ph[take]
    if palette.void:
        light = rest & (d < (AIR_DENSITY + float((rho * lo_f)[fill].min())) / 2)
        index[light] = S
        phi[light] = 1.0
    return index, phi


def fit_infill(palette: Palette, index: np.ndarray, phi0: np.ndarray, vertices, tets, m_ref, *,
               tol: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Step 3: the infill (T,) closest to ``phi0`` in mass whose object has the ten moments
    ``m_ref``, and its relative moment errors (10,). ValueError with the projection's reason."""
    from rbadv.mesh.tetmesh import signed_volumes

    vertices = np.asarray(vertices, dtype=np.float64)
    V = signed_volumes(vertices, np.asarray(tets))
    A = moment_matrix(vertices, tets)
    rho = np.array([m.rho for m in palette.materials] + [AIR_DENSITY])
    lo, hi = _mass_box(palette, index, V)
    w0 = np.clip(rho[index] * phi0 * V, lo, hi)
    proj = project_moments(w0, A, m_ref, lo, hi, length=body_size(vertices), tol=tol)
    infill = np.where(hi > lo, proj.w / (rho[index] * V), 1.0)
    infill = np.clip(infill, palette.infill_min, 1.0)  # rounding only: w is inside [lo, hi]
    w = palette.density(index, infill) * V
    return infill, relative_moment_errors(A @ w, m_ref, proj.scales)


def assign_palette(field: MaterialField, palette: Palette, vertices, tets, m_ref, *, tol: float = 1e-12,
                   smoothing: int = 2, manifold: bool = True) -> PaletteAssignment:
    """Round ``field`` onto ``palette`` and make its ten moments ``m_ref`` exact by infill (module doc);
    ``manifold``: every material's region is then made a closed 2-manifold
    (``rbadv.fabrication.export.make_manifold``) before the infill is fitted. ValueError (with the
    projection's reason) when no infill reaches the moments."""
    from rbadv.mesh.tetmesh import signed_volumes

    V = signed_volumes(np.asarray(vertices, dtype=np.float64), np.asarray(tets))
    index, phi0 = round_to_palette(field, palette, vertices, tets, m_ref, smoothing=smoothing)
    changed = 0
    if manifold:
        from rbadv.fabrication.regions import make_manifold

        index, changed = make_manifold(index, vertices, np.asarray(tets), list(range(len(palette.materials))), V)
        phi0 = np.where(index < len(palette.materials), phi0, 1.0)
    infill, errs = fit_infill(palette, index, phi0, vertices, tets, m_ref, tol=tol)
    return PaletteAssignment(palette, index, infill, errs, smoothing, changed)
