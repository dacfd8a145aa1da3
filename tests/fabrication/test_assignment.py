"""A continuous field rounded onto a palette (rbadv.fabrication.assignment): the ten moments exact
by infill inside its printable range, regions a printer can make, and refusals that say why."""
from __future__ import annotations

import numpy as np
import pytest

from rbadv.fabrication.assignment import assign_palette, fit_infill, round_to_palette, tet_neighbours
from rbadv.fabrication.regions import edge_defects
from rbadv.fabrication.palette import Palette, PaletteMaterial, load_palette
from rbadv.moments.matrix import body_size, moment_scales, relative_moment_errors


@pytest.fixture(scope="module")
def ball(glass_ball_field):
    """A 600-tet glass ball, its reference moments and a random field projected onto them."""
    return glass_ball_field(3)


@pytest.mark.parametrize("palette", ["pla_steel", "pla_tpu_steel"])
def test_assignment_keeps_the_ten_moments_exactly(ball, palette):
    mesh, A, m_ref, fld = ball
    pal = load_palette(palette)
    a = assign_palette(fld, pal, mesh.vertices, mesh.tets, m_ref)
    scales = moment_scales(m_ref[0], body_size(mesh.vertices))
    m = A @ a.material_field().per_tet_mass(mesh.volumes)
    assert relative_moment_errors(m, m_ref, scales).max() <= 1e-12
    assert a.relative_moment_errors.max() <= 1e-12
    infilled = np.isin(a.index, [k for k, mm in enumerate(pal.materials) if mm.infill])
    assert (a.infill[infilled] >= pal.infill_min).all() and (a.infill <= 1.0).all()
    assert (a.infill[~infilled] == 1.0).all()
    counts = a.counts()
    assert counts["steel"] > 0 and counts["pla"] > 0  # glass's 2500 kg/m^3 needs both
    for k in range(len(pal.materials)):  # every material's region a closed 2-manifold once vertex contacts split
        if (a.index == k).any():
            assert len(edge_defects(mesh.vertices, mesh.tets, a.index == k)) == 0


def test_the_infill_fit_is_what_makes_the_moments_exact(ball):
    """After tets change material (as the manifold repair does) the moments are off; the fit closes
    them (a fit that did nothing would fail)."""
    mesh, A, m_ref, fld = ball
    pal = load_palette("pla_steel")
    index, phi0 = round_to_palette(fld, pal, mesh.vertices, mesh.tets, m_ref)
    moved = np.flatnonzero(index == 0)[:5]
    index[moved], phi0[moved] = 1, 1.0
    scales = moment_scales(m_ref[0], body_size(mesh.vertices))
    before = relative_moment_errors(A @ (pal.density(index, phi0) * mesh.volumes), m_ref, scales).max()
    infill, errs = fit_infill(pal, index, phi0, mesh.vertices, mesh.tets, m_ref)
    assert before > 1e-4 and errs.max() <= 1e-12
    assert np.abs(infill - phi0).max() > 1e-3


def test_smoothing_makes_fewer_separate_inserts(ball):
    """Neighbour averaging before the rounding: fewer face-connected steel bodies than without."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    mesh, A, m_ref, fld = ball
    pal = load_palette("pla_steel")
    i, j = tet_neighbours(mesh.tets)

    def bodies(idx):
        s = idx == 1
        keep = s[i] & s[j]
        g = sp.coo_matrix((np.ones(keep.sum()), (i[keep], j[keep])), shape=(len(s), len(s)))
        n, lab = connected_components(g, directed=False)
        return len(np.unique(lab[s]))

    rough = bodies(round_to_palette(fld, pal, mesh.vertices, mesh.tets, m_ref, smoothing=0)[0])
    smooth = bodies(round_to_palette(fld, pal, mesh.vertices, mesh.tets, m_ref, smoothing=4)[0])
    assert smooth < rough


def test_a_palette_without_infill_or_too_light_is_refused_with_the_reason(ball):
    mesh, A, m_ref, fld = ball
    solid = Palette("solid", (PaletteMaterial("steel", 2e11, 0.29, 7870.0),), infill_min=1.0)
    with pytest.raises(ValueError, match="no material may be infilled"):
        assign_palette(fld, solid, mesh.vertices, mesh.tets, m_ref)
    light = Palette("light", (PaletteMaterial("pla", 2.3e9, 0.36, 1240.0, infill=True),), infill_min=0.15)
    with pytest.raises(ValueError, match="palette light: its materials cannot make an object with the reference's"
                                         " ten moments .infeasible moments: target mass"):
        assign_palette(fld, light, mesh.vertices, mesh.tets, m_ref)
