"""The simulator's material: validation of its per-tet arrays and the elastic law's parameters.

The simulator takes a ``Material`` (``rbadv.sim.simulator``) of per-tet arrays: Young's
modulus E [Pa], Poisson ratio nu [-], density rho [kg/m^3], occupancy alpha in (0, 1]
(SIMP: stiffness and viscosity x alpha^3, density x alpha) and, optionally, the Kelvin-Voigt
shear viscosity [Pa s] of the material damping (``energies.damping``; None: undamped).
This module checks them against their physical
ranges and turns (E, nu) into stable Neo-Hookean's (mu, lambda).

The vocabulary: ``Material`` is this per-tet input of the simulator; ``MaterialField``
(``rbadv.field.material_field``) is the attack's field inside a scene's ``MaterialBounds``, in a
normalised parameterisation; ``UniformMaterial`` (``rbadv.scene.schema``) is a scene file's
one (E, nu, rho) of a body (its reference, the stiff baseline); ``MaterialInput``
(``rbadv.evaluation``) is the evaluation's resolved ``--material`` choice.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

# physical ranges (a scene's attack bounds are narrower: see rbadv.field.material_field)
PHYSICAL_RANGES = {
    "E": "(0, inf) Pa",
    "nu": "(-1, 0.5)",
    "rho": "(0, inf) kg/m^3",
    "alpha": "(0, 1]",
    "viscosity": "[0, inf) Pa s",
}


def validate_material_arrays(E, nu, rho, alpha, num_tets: int, *, name: str = "material", viscosity=None) -> None:
    """Raise ValueError naming the field and its allowed range for any bad entry."""
    fields = [("E", E), ("nu", nu), ("rho", rho), ("alpha", alpha)]
    if viscosity is not None:
        fields.append(("viscosity", viscosity))
    for field, arr in fields:
        a = np.asarray(arr.detach().cpu() if hasattr(arr, "detach") else arr, dtype=np.float64)
        if a.shape != (num_tets,):
            raise ValueError(f"{name}.{field}: expected shape ({num_tets},) (one value per tet), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"{name}.{field}: contains NaN or Inf (allowed: {PHYSICAL_RANGES[field]})")
        if field in ("E", "rho"):
            bad = a <= 0
        elif field == "nu":
            bad = (a <= -1) | (a >= 0.5)
        elif field == "viscosity":
            bad = a < 0
        else:
            bad = (a <= 0) | (a > 1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"{name}.{field}: {int(bad.sum())} values outside the allowed range {PHYSICAL_RANGES[field]}"
                f" (first: tet {i}, value {a[i]:g})"
            )


def lame(E, nu):
    """Lamé parameters (mu_L, lambda_L) [Pa] of Young's modulus and Poisson ratio."""
    mu = E / (2.0 * (1.0 + nu))
    lam = E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    return mu, lam


def stable_neo_hookean_params(E, nu):
    """(mu, lambda) of stable Neo-Hookean that linearise to the Lamé pair of (E, nu):
    mu = mu_L, lambda = lambda_L + mu_L (DESIGN §3)."""
    mu_l, lam_l = lame(E, nu)
    return mu_l, lam_l + mu_l


@dataclass
class Material:
    """Per-tet material tensors (float64, shape (T,)); may require grad (the adjoint)."""

    E: torch.Tensor
    """Young's modulus [Pa]"""
    nu: torch.Tensor
    """Poisson ratio"""
    rho: torch.Tensor
    """density [kg/m^3]"""
    alpha: torch.Tensor
    """occupancy in (0, 1]: stiffness and viscosity x alpha^3, density x alpha"""
    viscosity: torch.Tensor | None = None
    """Kelvin-Voigt shear viscosity [Pa s] on the Green strain rate (``energies.damping``);
    None: undamped (the same as zeros, and nothing of the damping is built)"""

    @staticmethod
    def uniform(num_tets: int, E: float, nu: float, rho: float, alpha: float = 1.0,
                viscosity: float = 0.0) -> "Material":
        f = lambda x: torch.full((num_tets,), float(x), dtype=torch.float64)  # noqa: E731
        return Material(f(E), f(nu), f(rho), f(alpha), f(viscosity) if viscosity else None)

    @property
    def damped(self) -> bool:
        """Whether any tet has a positive viscosity."""
        return self.viscosity is not None and bool((self.viscosity > 0).any())

    def tensors(self) -> tuple:
        """(E, nu, rho, alpha, viscosity) with zeros for an undamped material's viscosity."""
        eta = self.viscosity if self.viscosity is not None else torch.zeros_like(self.E)
        return self.E, self.nu, self.rho, self.alpha, eta

    def detached(self) -> "Material":
        return Material(*(None if x is None else x.detach() for x in
                          (self.E, self.nu, self.rho, self.alpha, self.viscosity)))

    def validate(self, num_tets: int) -> None:
        validate_material_arrays(self.E, self.nu, self.rho, self.alpha, num_tets, viscosity=self.viscosity)
