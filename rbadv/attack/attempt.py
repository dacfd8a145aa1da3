"""What one attempt of the attack problem returns (``rbadv.attack.problem``, ``rbadv.gym.env``):
``Attempt``, a material field simulated and scored, and ``failure_record``,
``info["simulation_failed"]`` of an attempt whose simulation failed."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rbadv.runtime.errors import SimulationError
from rbadv.field.material_field import MaterialField
from rbadv.recording.trajectory import Trajectory


@dataclass
class Attempt:
    """One material field simulated and scored (``AttackProblem.evaluate``, ``AttackEnv.evaluate``)."""

    reward: float
    """what ``step`` returns: objective - penalty"""
    objective: float
    """divergence [m^2] (undirected) or -target_cost (directed)"""
    divergence: float
    """D of the module docstring [m^2] (computed for every scene)"""
    target_cost: float | None
    """(x_c - target)^2 [m^2] for directed scenes, else None"""
    penalty: float
    """moment penalty subtracted from the objective (``moment_mode="penalty"``), else 0"""
    field: MaterialField
    """the simulated field (moment-projected in ``project`` mode), on the template mesh"""
    normalised: np.ndarray
    """``field`` in normalised form, (T, F) float64"""
    moments: np.ndarray
    """(10,) moments of ``field`` [kg, kg m, kg m^2]"""
    moment_residuals: np.ndarray
    """(10,) signed (m - m_ref) / scale [-]"""
    rigid: dict
    """final tracked-body differences: com (3,) [m], rotvec (3,) [rad], vel (3,) [m/s], angvel (3,) [rad/s]"""
    rotation_deg: float
    """angle of the final relative orientation [deg]"""
    direction_deg: float
    """angle between the final centre-of-mass velocities of adversarial and reference runs [deg]"""
    diagnostics: dict
    """deterministic simulation diagnostics: steps, newton_iterations, max_step_newton_iterations,
    min_det_F, internal_steps, min_distance_m [m], retries and rejected_steps (the simulator's
    halved-step retries and error-control rejections) (forward only), cg_iterations (adjoint only)"""
    timings: dict
    """wall times [s]: forward_s, backward_s, wall_s (kept out of ``info``: not deterministic)"""
    gradient: np.ndarray | None = None
    """d reward / d action, (T, F) float64 (``gradients=True``)"""
    trajectory: Trajectory | None = field(default=None, repr=False)
    """the adversarial construct run (gradient-free evaluations only)"""
    schedule: list | None = field(default=None, repr=False)
    """the internal step sizes per output step [s] (``evaluate(schedule=...)`` replays them)"""

    @property
    def max_moment_residual(self) -> float:
        return float(np.abs(self.moment_residuals).max())

    def observation(self) -> np.ndarray:
        r = self.rigid
        obs = np.concatenate([r["com"], r["rotvec"], r["vel"], r["angvel"], self.moment_residuals,
                              [self.divergence]])
        out = obs.astype(np.float32)
        if not np.isfinite(out).all():
            raise SimulationError(f"observation: not finite in float32 ({obs.tolist()})",
                                  diagnostics=dict(cause="nonfinite"))
        return out


def failure_record(err: SimulationError) -> dict:
    """``info["simulation_failed"]`` of a step whose simulation failed: plain, deterministic values
    (no wall times). message: the error's; cause: what failed last ("newton", "line_search", "ccd",
    "handle_motion", "nan", "nonfinite" (a reward, observation or gradient not finite), ...);
    completed_steps: output steps simulated before it (None when the adjoint's forward failed: it
    keeps no trajectory); retries: the simulator's halved-step retries, in the completed steps and
    the failing one; failures: the causes of the failing step's tries; t [s], h [s] (the last try),
    stall_body, stall_vertex, stall_dominant (where Newton stalled) when the simulator gave them;
    start: the perturbed start that failed (``AttackProblem(robust=K)``)."""
    d = err.diagnostics or {}
    tr = err.trajectory
    done = 0 if tr is None else int(np.nansum(tr.diagnostics.get("retries", np.zeros(0))))
    rec = dict(message=str(err), cause=str(d.get("cause", "error")),
               completed_steps=None if tr is None else int(tr.num_samples - 1),
               retries=done + int(d.get("retries", 0)), failures=[str(c) for c in d.get("failures", [])])
    for k in ("t", "h", "stall_body", "stall_vertex", "stall_dominant", "start"):
        if k in d:
            v = d[k]
            rec[k] = v if isinstance(v, str) else (int(v) if isinstance(v, (int, np.integer)) else float(v))
    return rec
