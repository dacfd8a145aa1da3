"""Palettes (rbadv.fabrication.palette): the shipped ones load, a bad file is one line naming the
file and the key, and the infill model is Gibson-Ashby's."""
from __future__ import annotations

import numpy as np
import pytest

from rbadv.fabrication.palette import AIR_DENSITY, PALETTES_DIR, VOID_ALPHA, load_palette


def test_shipped_palettes_load_with_sources():
    names = sorted(p.stem for p in PALETTES_DIR.glob("*.toml"))
    assert names == ["pla_steel", "pla_tpu_steel"]
    for n in names:
        pal = load_palette(n)
        assert pal.name == n and pal.void and 0 < pal.infill_min < 1
        assert all(m.source for m in pal.materials) and pal.source
        assert any(m.infill for m in pal.materials)


def test_effective_properties_follow_gibson_ashby_and_voids_hold_air():
    pal = load_palette("pla_steel")
    pla, steel = pal.materials
    idx = np.array([0, 0, 1, 2])
    phi = np.array([1.0, 0.5, 1.0, 1.0])
    e = pal.effective(idx, phi)
    assert e["E"][0] == pla.E and e["E"][1] == pytest.approx(pla.E * 0.25, rel=1e-15)
    assert e["rho"][1] == pytest.approx(pla.rho * 0.5, rel=1e-15) and e["alpha"][1] == 1.0
    assert e["viscosity"][1] == pytest.approx(pla.viscosity * 0.25, rel=1e-15)
    assert e["E"][2] == steel.E and e["rho"][2] == steel.rho
    assert e["alpha"][3] == VOID_ALPHA and pal.density(idx, phi)[3] == pytest.approx(AIR_DENSITY, rel=1e-15)


@pytest.mark.parametrize("edit, expect", [
    (("E = 2.3465e9", "E = -1.0"), "material[0] (pla).E: got -1.0 (allowed: (0, inf) Pa)"),
    (("infill_min = 0.15", "infill_min = 1.5"), "infill_min: got 1.5 (allowed: (0, 1])"),
    (("nu = 0.36", "nu = 0.6"), "material[0] (pla).nu: got 0.6"),
    (("viscosity = 7.5e3", "viscosity = 7.5e3\ncolour = 3"), "material[0].colour: unknown key"),
    (('name = "pla"\n', ""), "material[0].name: missing"),
    (("infill = true", 'infill = "yes"'), "material[0].infill: expected true or false"),
])
def test_bad_palettes_are_one_line_naming_file_and_key(tmp_path, edit, expect):
    text = (PALETTES_DIR / "pla_steel.toml").read_text().replace(*edit, 1)
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ValueError) as e:
        load_palette(f)
    msg = str(e.value)
    assert str(f) in msg and expect in msg and "\n" not in msg


def test_unknown_palette_names_the_shipped_ones():
    with pytest.raises(ValueError, match="shipped: pla_steel, pla_tpu_steel"):
        load_palette("nosuch")
