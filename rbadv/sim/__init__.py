"""The differentiable FEM/IPC simulator: the model (never changes) and state (evolves), the
material, energies, contact, the BDF integrator, linear and Krylov solvers, the forward step
(``forward``) and its adjoint (``adjoint``). Names are imported on first use (torch, ipctk)."""
from __future__ import annotations

import importlib

PUBLIC = {"Model": "model", "SimOptions": "model", "BodySpec": "model", "build_model": "model", "State": "state",
          "Material": "material", "Simulator": "simulator", "differentiable_rollout": "adjoint.rollout"}
__all__ = sorted(PUBLIC)


def __getattr__(name: str):
    if name in PUBLIC:
        return getattr(importlib.import_module(f"rbadv.sim.{PUBLIC[name]}"), name)
    raise AttributeError(f"module 'rbadv.sim' has no attribute {name!r}")
