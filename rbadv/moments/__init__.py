"""The ten moments of mass of a tet mesh (``matrix``), the moment projection that keeps them exact
inside per-tet bounds (``projection``) and its Jacobian for torch autograd (``jacobian``)."""
from rbadv.moments.matrix import MOMENT_NAMES, moment_matrix, moment_penalty, moment_scales, moments
from rbadv.moments.projection import MomentProjection, mass_bounds, project_material_field, project_moments

__all__ = ["MOMENT_NAMES", "MomentProjection", "mass_bounds", "moment_matrix", "moment_penalty", "moment_scales",
           "moments", "project_material_field", "project_moments"]
