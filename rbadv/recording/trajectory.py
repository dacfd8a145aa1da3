"""Trajectories: what a simulation (FEM or rigid engine) produces, in memory.

These are plain numpy containers shared by the simulator, the rigid engines, the loggers
(rerun, MCAP) and the evaluation. Samples are indexed k = 0..S-1 at ``times[k]``; sample 0
is the initial state and step k (k = 0..S-2) produces sample k+1, so per-step
diagnostics have length S-1.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Trajectory:
    """A deformable (FEM) trajectory of one or more bodies sharing one vertex array."""

    times: np.ndarray
    """sample times [s], shape (S,), float64"""
    positions: np.ndarray
    """vertex positions [m], shape (S, N, 3), float64 (all simulated vertices)"""
    velocities: np.ndarray
    """vertex velocities [m/s], shape (S, N, 3), float64"""
    tets: np.ndarray
    """tetrahedra, shape (T, 4), int64, global vertex ids"""
    surface_faces: np.ndarray
    """outward surface triangles, shape (F, 3), int64, global vertex ids"""
    body_names: list[str]
    """one name per body"""
    body_vertex_ranges: list[tuple[int, int]]
    """per body, its vertices are positions[:, start:stop]"""
    vertex_masses: np.ndarray
    """lumped (row-sum) vertex masses [kg], shape (N,), for centres of mass"""
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)
    """per-step records, each shape (S-1,): newton_iterations, residual, min_distance_m,
    min_det_F, energy_J, wall_s, ..."""
    obstacles: list[dict] = field(default_factory=list)
    """static obstacles for display: {"name", "kind": "plane"|"mesh", "vertices" (n,3),
    "faces" (m,3)} or for planes {"normal" (3,), "point" (3,)}"""
    metadata: dict = field(default_factory=dict)
    """scene name, stage, material description, versions ..."""

    @property
    def num_samples(self) -> int:
        return int(self.times.shape[0])

    def body_positions(self, b: int) -> np.ndarray:
        s, e = self.body_vertex_ranges[b]
        return self.positions[:, s:e]

    def centre_of_mass(self, b: int = 0) -> np.ndarray:
        """Centre of mass of body b at every sample [m], shape (S, 3)."""
        s, e = self.body_vertex_ranges[b]
        m = self.vertex_masses[s:e]
        return np.einsum("n,snk->sk", m, self.positions[:, s:e]) / m.sum()


@dataclass
class RigidTrajectory:
    """A rigid body's motion (from MuJoCo, PyBullet, or read off an FEM body)."""

    times: np.ndarray
    """sample times [s], shape (S,)"""
    com: np.ndarray
    """centre of mass [m], shape (S, 3)"""
    quat: np.ndarray
    """orientation of the body frame relative to its rest (mesh) frame, (w, x, y, z), shape (S, 4)"""
    lin_vel: np.ndarray
    """centre-of-mass velocity [m/s], shape (S, 3)"""
    ang_vel: np.ndarray
    """angular velocity in world frame [rad/s], shape (S, 3)"""
    name: str = "body"
    source: str = ""
    """"mujoco", "pybullet", "fem", ..."""
