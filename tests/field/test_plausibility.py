"""rbadv.field.plausibility: the effective-stiffness range and the fractions of tets at a bound."""
import numpy as np

from rbadv.field.material_field import MaterialBounds, MaterialField
from rbadv.field.plausibility import field_plausibility, inverted


def test_field_plausibility_counts_bounds_and_effective_stiffness():
    b = MaterialBounds()
    f = MaterialField.uniform(10, 1e10, 0.3, 2500.0, alpha=0.5)
    f.E[:2] = b.E_max
    f.alpha[2:5] = b.alpha_min
    f.rho[9] = b.rho_min * (1 + 1e-4)  # within the tolerance of the bound
    p = field_plausibility(f, b)
    assert p["fraction_at_bound"]["E_max"] == 0.2
    assert p["fraction_at_bound"]["alpha_min"] == 0.3
    assert p["fraction_at_bound"]["rho_min"] == 0.1
    assert p["fraction_at_bound"]["E_min"] == 0.0
    assert p["fraction_at_any_bound"] == 0.6
    assert np.isclose(p["E_eff_pa"][0], 1e10 * b.alpha_min ** 3)
    assert np.isclose(p["E_eff_pa"][2], b.E_max * 0.125)
    assert np.isclose(p["E_eff_decades"], np.log10(b.E_max * 0.125 / (1e10 * 1e-9)))


def test_inverted():
    assert inverted(-0.2) is True and inverted(0.4) is False and inverted(None) is None
