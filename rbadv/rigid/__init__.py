"""Rigid-body engines (MuJoCo, PyBullet) behind one engine-neutral scene description.

- :mod:`rbadv.rigid.spec`: :class:`RigidScene`, :class:`RigidBody`, obstacles
  (:class:`Plane`, :class:`Box`, :class:`Torus`, :class:`StaticMesh`), kinematic bodies
  (:class:`KinematicBody` with :class:`ConstantSpin` or :class:`PrescribedMotion`) and the
  per-engine contact parameters (:class:`MujocoContactParams`, :class:`PybulletContactParams`);
- :func:`simulate_mujoco`, :func:`simulate_pybullet`, :func:`simulate` (by engine name):
  scene -> ``{body name: RigidTrajectory}`` sampled at ``scene.sample_times``;
- :mod:`rbadv.rigid.restitution`: :func:`first_impact`, :func:`measure_restitution`,
  :func:`calibrate_restitution`;
- :mod:`rbadv.rigid.kinematics`: quaternion helpers, :func:`rigid_from_moments`,
  :func:`principal_frame`.

Importing this package imports neither engine; each is imported when first run.
"""
from rbadv.rigid.kinematics import principal_frame, rigid_from_moments
from rbadv.rigid.restitution import (
    ImpactMeasure,
    calibrate_restitution,
    first_impact,
    measure_restitution,
    simulate,
)
from rbadv.rigid.spec import (
    Box,
    ConstantSpin,
    KinematicBody,
    MujocoContactParams,
    Plane,
    PrescribedMotion,
    PybulletContactParams,
    RigidBody,
    RigidContactParams,
    RigidScene,
    StaticMesh,
    Torus,
)


def simulate_mujoco(scene, params=None):
    """See :func:`rbadv.rigid.mujoco_engine.simulate_mujoco` (imports mujoco on first use)."""
    from rbadv.rigid.mujoco_engine import simulate_mujoco as run

    return run(scene, params)


def simulate_pybullet(scene, params=None):
    """See :func:`rbadv.rigid.pybullet_engine.simulate_pybullet` (imports pybullet on first use)."""
    from rbadv.rigid.pybullet_engine import simulate_pybullet as run

    return run(scene, params)


__all__ = [
    "Box",
    "ConstantSpin",
    "ImpactMeasure",
    "KinematicBody",
    "MujocoContactParams",
    "Plane",
    "PrescribedMotion",
    "PybulletContactParams",
    "RigidBody",
    "RigidContactParams",
    "RigidScene",
    "StaticMesh",
    "Torus",
    "calibrate_restitution",
    "first_impact",
    "measure_restitution",
    "principal_frame",
    "rigid_from_moments",
    "simulate",
    "simulate_mujoco",
    "simulate_pybullet",
]
