"""Rigid-body engines (MuJoCo, PyBullet) behind one engine-neutral scene description.

- :mod:`rbadv.rigid.spec`: :class:`RigidScene`, :class:`RigidBody`, obstacles
  (:class:`Plane`, :class:`Box`, :class:`Torus`, :class:`StaticMesh`), kinematic bodies
  (:class:`KinematicBody` with :class:`ConstantSpin` or :class:`PrescribedMotion`);
- :mod:`rbadv.rigid.engines`: the registry, engine name -> :class:`Engine` (its contact
  parameters, :class:`MujocoContactParams` in :mod:`rbadv.rigid.mujoco_params` and
  :class:`PybulletContactParams` in :mod:`rbadv.rigid.pybullet_params`; the calibration's knob;
  the runner);
- :func:`simulate_mujoco`, :func:`simulate_pybullet`, :func:`simulate` (by engine name):
  scene -> ``{body name: RigidTrajectory}`` sampled at ``scene.sample_times``;
- :mod:`rbadv.rigid.restitution`: :func:`first_impact`, :func:`measure_restitution`,
  :func:`calibrate_contact` (the one calibration: the evaluation's, never a setting that gains
  energy), :func:`calibrate_restitution` (its parameters-only form), :func:`knob_params`;
- :mod:`rbadv.rigid.energy`: mechanical energy of a run and the check that it gains none
  (:func:`first_contact_energy`, :data:`ENERGY_GAIN_TOL`);
- :mod:`rbadv.rigid.kinematics`: quaternion helpers, :func:`rigid_from_moments`,
  :func:`principal_frame`.

Importing this package imports neither engine; each is imported when first run.
"""
from rbadv.rigid.kinematics import principal_frame, rigid_from_moments
from rbadv.rigid.energy import ENERGY_GAIN_TOL, first_contact_energy
from rbadv.rigid.engines import ENGINES, Engine, get_engine
from rbadv.rigid.mujoco_params import MujocoContactParams
from rbadv.rigid.pybullet_params import PybulletContactParams
from rbadv.rigid.restitution import (
    Calibration,
    ImpactMeasure,
    calibrate_contact,
    calibrate_restitution,
    first_impact,
    knob_params,
    measure_restitution,
    simulate,
)
from rbadv.rigid.spec import (
    Box,
    ConstantSpin,
    KinematicBody,
    Plane,
    PrescribedMotion,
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
    "ENERGY_GAIN_TOL",
    "ENGINES",
    "Box",
    "Calibration",
    "ConstantSpin",
    "Engine",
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
    "calibrate_contact",
    "calibrate_restitution",
    "first_contact_energy",
    "first_impact",
    "get_engine",
    "knob_params",
    "measure_restitution",
    "principal_frame",
    "rigid_from_moments",
    "simulate",
    "simulate_mujoco",
    "simulate_pybullet",
]
