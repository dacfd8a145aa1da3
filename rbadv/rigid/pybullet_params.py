"""PyBullet's contact parameters and the one knob the restitution calibration turns.

The engine itself (``rbadv.rigid.pybullet_engine``) imports pybullet; this module does not.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from rbadv.runtime.checks import positive


@dataclass(frozen=True)
class PybulletContactParams:
    """PyBullet contact settings. Restitution combines as the product of both objects'
    coefficients; every object gets √restitution so that every pair's product is
    ``restitution`` (likewise friction)."""

    restitution: float = 0.9
    """restitution coefficient of every contact pair, in [0, 1]; the calibration varies this"""
    contact_stiffness: float | None = None
    """optional contact stiffness [N/m] (with contact_damping; None: rigid LCP contact with ERP)"""
    contact_damping: float | None = None
    """optional contact damping [N s/m]"""
    erp: float = 0.0
    """contactERP: fraction of the penetration removed per step, in [0, 1]. Bullet's
    multibody solver turns that correction into velocity (its split impulse is disabled),
    which adds ≈ erp·depth/h to every rebound (docs/reliability.md §5). With
    0 a penetration (≈ v·h after an impact) stays as it is instead. (Maximal coordinates,
    whose split impulse works, mishandled the inertial frame: not offered.)"""
    restitution_velocity_threshold: float = 1e-3
    """normal speed [m/s] under which no restitution is applied"""
    contact_breaking_threshold: float = 1e-7
    """distance [m] under which Bullet keeps (speculative) contact points; it is a
    process-wide global in Bullet, so every call sets it. A speculative contact at distance
    d rebounds with e·v − d/h instead of e·v, so it must be small: Bullet's default 0.02 m
    stopped a falling body at the surface with no bounce at all. Exactly 0 lost contacts
    between a rotated convex hull and a plane (the body fell through)."""
    solver_iterations: int = 200
    torus_mode: str = "capsules"
    """"capsules": the rim as a ring of capsules; "mesh": a static concave triangle mesh"""
    torus_segments: int = 128
    torus_tube_segments: int = 24
    kinematic_mass: float = 1.0e8
    """mass [kg] of the driven body standing in for a kinematic one"""

    def __post_init__(self):
        if not (np.isfinite(self.restitution) and 0.0 <= self.restitution <= 1.0):
            raise ValueError(f"restitution: must lie in [0, 1], got {self.restitution}")
        if (self.contact_stiffness is None) != (self.contact_damping is None):
            raise ValueError("contact_stiffness, contact_damping: give both or neither")
        if self.contact_stiffness is not None:
            positive("contact_stiffness", self.contact_stiffness)
            if not self.contact_damping >= 0:
                raise ValueError(f"contact_damping: must be >= 0, got {self.contact_damping}")
        if not 0.0 <= self.erp <= 1.0:
            raise ValueError(f"erp: must lie in [0, 1], got {self.erp}")
        if not self.contact_breaking_threshold >= 0:
            raise ValueError("contact_breaking_threshold: must be >= 0 m")
        if not self.restitution_velocity_threshold >= 0:
            raise ValueError("restitution_velocity_threshold: must be >= 0 m/s")
        if self.torus_mode not in ("capsules", "mesh"):
            raise ValueError(f"torus_mode: 'capsules' or 'mesh', got {self.torus_mode!r}")
        if self.torus_segments < 8 or self.torus_tube_segments < 6:
            raise ValueError("torus_segments >= 8 and torus_tube_segments >= 6 are needed")
        positive("kinematic_mass", self.kinematic_mass)


KNOB = "restitution"
"""the field the calibration varies"""


def at_knob(x: float, base: PybulletContactParams) -> PybulletContactParams:
    """``base`` at knob position x in [0, 1] (e falls as x grows): restitution = 1 − x."""
    return dataclasses.replace(base, restitution=1.0 - x)
