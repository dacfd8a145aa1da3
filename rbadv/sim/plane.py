"""The analytic plane obstacle, one class for the FEM and the rigid engines.

A scene's ``plane`` obstacle becomes this :class:`Plane` in both descriptions built from it:
the simulator's model (``rbadv.sim.model.build_model(planes=...)``, an ipctk hyperplane) and
the engine-neutral rigid scene (``rbadv.rigid.spec.RigidScene``). Both modules re-export it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rbadv.runtime.checks import direction, vector


@dataclass(frozen=True, eq=False)
class Plane:
    """A static infinite plane {x : n · (x − p) = 0}; the half-space below it is solid and
    bodies stay on the n side."""

    normal: np.ndarray
    """outward unit normal, shape (3,) (normalised here)"""
    point: np.ndarray
    """a point on the plane [m], shape (3,)"""
    name: str = "plane"

    def __post_init__(self):
        object.__setattr__(self, "normal", direction(f"{self.name}.normal", self.normal))
        object.__setattr__(self, "point", vector(f"{self.name}.point", self.point, (3,)))
