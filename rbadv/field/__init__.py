"""Material fields: per-tet E, nu, rho, alpha (and viscosity) inside a scene's bounds, their
normalised form (the attack's action), structured fields (rattle, porous) and plausibility."""
from rbadv.field.material_field import ALL_FIELDS, MaterialBounds, MaterialField, from_normalised_torch, load_material

__all__ = ["ALL_FIELDS", "MaterialBounds", "MaterialField", "from_normalised_torch", "load_material"]
