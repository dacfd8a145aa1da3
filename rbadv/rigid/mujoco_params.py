"""MuJoCo's contact parameters and the one knob the restitution calibration turns.

The engine itself (``rbadv.rigid.mujoco_engine``) imports mujoco; this module does not, so the
registry (``rbadv.rigid.engines``) and the evaluation can name the parameters without it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from rbadv.runtime.checks import positive


@dataclass(frozen=True)
class MujocoContactParams:
    """MuJoCo contact model and integrator settings (MuJoCo has no restitution coefficient).

    Defaults: a direct-format spring–damper contact, ``solref = (-stiffness, -damping)``
    with a constant impedance, so a contact behaves as r'' + damping r' + stiffness r = 0
    in constraint space and e ≈ exp(−ζπ/√(1−ζ²)), ζ = damping / (2√stiffness).
    """

    stiffness: float = 1.0e7
    """contact stiffness per unit effective mass [1/s²] (solref[0] = −stiffness)"""
    damping: float = 220.0
    """contact damping per unit effective mass [1/s] (solref[1] = −damping), >= 0; the
    restitution calibration varies this. 220 is ζ ≈ 0.035 at the default stiffness, a lightly
    damped contact (e ≈ 0.9; measurements in docs/reliability.md §5)."""
    friction_damping: float | None = None
    """damping of the friction rows [1/s] (pair ``solreffriction``): slip decays at about
    this rate while inside the cone. None: 1 / (engine step). MuJoCo would otherwise use
    ``damping`` for them, which makes a bouncy contact's friction far too weak."""
    impedance: float = 0.99
    """constant constraint impedance d in (0, 1) (solimp = (d, d, 0.001, 0.5, 2))"""
    integrator: str = "RK4"
    """"RK4", "implicitfast", "Euler" (MuJoCo's names)"""
    cone: str = "elliptic"
    """friction cone: "elliptic" or "pyramidal" """
    torus_mode: str = "capsules"
    """"capsules": the rim as a ring of capsules (same geometry in both engines);
    "sdf": MuJoCo's mujoco.sdf.torus plugin"""
    torus_segments: int = 128
    """number of capsules in the ring"""
    static_mesh_mode: str = "triangles"
    """"triangles": each triangle a thin convex prism (keeps concavity); "hull": one convex
    hull (what MuJoCo does to any mesh geom)"""
    prism_thickness: float = 0.002
    """inward thickness of each triangle prism [m]"""
    kinematic_mass: float = 1.0e8
    """mass [kg] (and inertia 1e8 kg m²) of the driven body standing in for a kinematic one"""
    solver_iterations: int = 200
    solver_tolerance: float = 1e-12
    native_ccd: bool = False
    """MuJoCo's own convex collision (its default since 3.3) instead of libccd's. Off: with it,
    MuJoCo 4.0.1 gave the full ball a tangential impulse off the box backboard (friction 0: vx
    -3.516 -> -3.006 m/s, 3.8 deg from its libccd run and from PyBullet's; docs/results.md)"""

    def __post_init__(self):
        positive("stiffness", self.stiffness)
        if not (np.isfinite(self.damping) and self.damping >= 0):
            raise ValueError(f"damping: must be >= 0 1/s, got {self.damping}")
        if self.friction_damping is not None:
            positive("friction_damping", self.friction_damping)
        if not 0.0001 <= self.impedance <= 0.9999:
            raise ValueError(f"impedance: must lie in [0.0001, 0.9999], got {self.impedance}")
        if self.integrator not in ("RK4", "implicitfast", "implicit", "Euler"):
            raise ValueError(f"integrator: one of RK4, implicitfast, implicit, Euler; got {self.integrator!r}")
        if self.cone not in ("elliptic", "pyramidal"):
            raise ValueError(f"cone: 'elliptic' or 'pyramidal', got {self.cone!r}")
        if self.torus_mode not in ("capsules", "sdf"):
            raise ValueError(f"torus_mode: 'capsules' or 'sdf', got {self.torus_mode!r}")
        if self.torus_segments < 8:
            raise ValueError(f"torus_segments: need >= 8, got {self.torus_segments}")
        if self.static_mesh_mode not in ("triangles", "hull"):
            raise ValueError(f"static_mesh_mode: 'triangles' or 'hull', got {self.static_mesh_mode!r}")
        positive("prism_thickness", self.prism_thickness)
        positive("kinematic_mass", self.kinematic_mass)
        if not isinstance(self.native_ccd, bool):
            raise ValueError(f"native_ccd: True or False, got {self.native_ccd!r}")


KNOB = "damping"
"""the field the calibration varies"""


def at_knob(x: float, base: MujocoContactParams) -> MujocoContactParams:
    """``base`` at knob position x in [0, 1] (e falls as x grows): damping = 2x · 2√stiffness,
    the damping ratio ζ from 0 to 2 (larger ζ stops being monotone: damping·h too large for
    the step)."""
    return dataclasses.replace(base, damping=2.0 * x * 2.0 * float(np.sqrt(base.stiffness)))
