"""The differentiable FEM/IPC simulator: the model (never changes) and state (evolves), the
material, energies, contact, the BDF integrator, linear and Krylov solvers, the forward step
(``forward``) and its adjoint (``adjoint``). Names are imported on first use (torch, ipctk)."""
from __future__ import annotations

from rbadv.runtime.lazy import lazy_getattr

PUBLIC = {"Model": "model", "SimOptions": "model", "BodySpec": "model", "build_model": "model", "State": "state",
          "Material": "material", "Simulator": "simulator", "differentiable_rollout": "adjoint.rollout"}
__all__ = sorted(PUBLIC)

__getattr__ = lazy_getattr(__name__, PUBLIC)
