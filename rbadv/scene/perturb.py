"""Perturbed and refined copies of a scene: does an effect survive a small change of the world,
and of the discretisation?

``perturbed_scene`` moves a stage's thrown bodies (those with an initial velocity and no
Dirichlet swing) by a seeded perturbation of their release state: position by up to
``POSITION_M`` [m] per axis, speed by up to ``SPEED_REL``, direction by up to ``DIRECTION_DEG``
about a random axis normal to it. ``fine_scene`` tightens a stage's step and Newton tolerances
``FINE_FACTOR`` times.
"""
from __future__ import annotations

import copy
import dataclasses

import numpy as np

POSITION_M = 0.01
SPEED_REL = 0.02
DIRECTION_DEG = 1.0
FINE_FACTOR = 4.0
"""the fine-tolerance run divides step_tol and newton_tol by this"""


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).apply(v)


def perturbed_scene(scene, rng: np.random.Generator, stage: str = "demo"):
    """A copy of ``scene`` whose ``stage``'s thrown bodies have perturbed release states."""
    sc = copy.deepcopy(scene)
    st = sc.stage(stage)
    bodies = []
    for b in st.bodies:
        v = np.asarray(b.velocity, float)
        if b.swing is not None or not np.linalg.norm(v) > 0:
            bodies.append(b)
            continue
        pos = b.position + rng.uniform(-POSITION_M, POSITION_M, 3)
        speed = np.linalg.norm(v) * (1.0 + rng.uniform(-SPEED_REL, SPEED_REL))
        u = v / np.linalg.norm(v)
        axis = np.cross(u, rng.standard_normal(3))
        u = _rotate(u, axis, np.radians(rng.uniform(-DIRECTION_DEG, DIRECTION_DEG)))
        bodies.append(dataclasses.replace(b, position=pos, velocity=speed * u))
    setattr(sc, stage, dataclasses.replace(st, bodies=bodies))
    return sc


def fine_scene(scene, stage: str = "demo"):
    """A copy of ``scene`` with the stage's step tolerance and Newton tolerance / FINE_FACTOR."""
    from rbadv.scene.accuracy import with_tolerances

    return with_tolerances(scene, 1.0 / FINE_FACTOR, stages=(stage,))
