"""Physical plausibility of an adversarial material field, reported beside each attack.

An attack can win by using the corners of its box: tets at the occupancy floor (a near-void
that the FEM still has to carry), stiffness at a bound, or a soft layer that inverts so the
core passes through it (no real object does). These figures say how far a field goes there:
the range of the effective stiffness E alpha^3 that the energy actually sees, the fraction of
tets at each bound, and (from a simulation) the smallest det F of the body.
"""
from __future__ import annotations

import numpy as np

from rbadv.field.material_field import MaterialBounds, MaterialField

BOUND_RTOL = 1e-3
"""a value within this relative distance of a bound counts as at the bound"""


def _at(v: np.ndarray, bound: float) -> np.ndarray:
    return np.abs(v - bound) <= BOUND_RTOL * abs(bound)


def field_plausibility(field: MaterialField, bounds: MaterialBounds) -> dict:
    """Figures of ``field`` against ``bounds`` (fractions are of the body's tets):
    ``E_eff_pa`` (min, median, max of E alpha^3 [Pa]), ``E_eff_decades`` (log10 max / min),
    ``fraction_at_bound`` per field (``E_min``, ``E_max``, ..., ``alpha_min``, ``alpha_max``,
    ``viscosity_min``, ``viscosity_max`` where the viscosity is a field), ``fraction_at_any_bound``
    (a tet with at least one field at a bound) and, for a field with a viscosity, ``viscosity_pa_s``
    (min, median, max of alpha^3 eta [Pa s], what the tets damp with)."""
    E_eff = field.E * field.alpha ** 3
    at = dict(E_min=_at(field.E, bounds.E_min), E_max=_at(field.E, bounds.E_max),
              nu_min=_at(field.nu, bounds.nu_min), nu_max=_at(field.nu, bounds.nu_max),
              rho_min=_at(field.rho, bounds.rho_min), rho_max=_at(field.rho, bounds.rho_max))
    if bounds.optimise_alpha:
        at.update(alpha_min=_at(field.alpha, bounds.alpha_min), alpha_max=_at(field.alpha, 1.0))
    if bounds.optimise_viscosity and field.viscosity is not None:
        at.update(viscosity_min=_at(field.viscosity, bounds.viscosity_min),
                  viscosity_max=_at(field.viscosity, bounds.viscosity_max))
    any_at = np.zeros(field.num_tets, bool)
    for m in at.values():
        any_at |= m
    out = dict(E_eff_pa=[float(E_eff.min()), float(np.median(E_eff)), float(E_eff.max())],
               E_eff_decades=float(np.log10(E_eff.max() / E_eff.min())),
               fraction_at_bound={k: float(m.mean()) for k, m in at.items()},
               fraction_at_any_bound=float(any_at.mean()))
    if field.viscosity is not None:
        eta = field.viscosity * field.alpha ** 3
        out["viscosity_pa_s"] = [float(eta.min()), float(np.median(eta)), float(eta.max())]
    return out


def inverted(min_det_F: float | None) -> bool | None:
    """Whether a simulation's smallest det F says some tet turned inside out (det F <= 0)."""
    return None if min_det_F is None else bool(min_det_F <= 0.0)
