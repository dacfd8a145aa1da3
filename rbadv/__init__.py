"""rbadv: rigid body adversarial attacks.

A differentiable FEM/IPC simulator in torch (float64), moment-exact material fields, rigid
engines (MuJoCo, PyBullet) to compare against, and a Gymnasium attacker environment.

The names a library user needs (imported on first use, so ``import rbadv`` stays light)::

    scene = rbadv.load_scene("ball")                      # scenes/ball.toml, validated
    stage = rbadv.build_stage(scene, "construct", size="small")
    traj = stage.simulator("reference").rollout(stage.steps)
    qs, vs = rbadv.differentiable_rollout(stage.model, material, steps)   # torch autograd
    problem = rbadv.AttackProblem(scene, size="small")    # action -> field -> rollout -> reward

Packages by pipeline stage (docs/design.md, code map), in the layers of ``PIPELINE_LAYERS``:
a package imports only packages of its own layer or below (``tests/test_package.py``).
"""
from __future__ import annotations

from rbadv.runtime.lazy import lazy_getattr

__version__ = "0.1.0"

PIPELINE_LAYERS = (("cli", "gym"), ("attack", "sweep", "bench"), ("evaluation", "rigid", "fabrication"), ("scene",),
                   ("sim", "field", "moments"), ("mesh",), ("recording", "runtime"))
"""the packages from the top of the pipeline (entry points) down to its foundations"""

PUBLIC = {
    "load_scene": "scene",
    "build_stage": "scene.build",
    "Simulator": "sim.simulator",
    "Material": "sim.material",
    "differentiable_rollout": "sim.adjoint.rollout",
    "MaterialField": "field.material_field",
    "MaterialBounds": "field.material_field",
    "project_material_field": "moments.projection",
    "moment_matrix": "moments.matrix",
    "AttackConfig": "attack.config",
    "AttackProblem": "attack.problem",
    "run_attack": "attack.run",
    "evaluate": "evaluation.pipeline",
    "Trajectory": "recording.trajectory",
    "SimulationError": "runtime.errors",
}
"""public name -> the module that defines it (relative to rbadv)"""

__all__ = sorted(PUBLIC)


__getattr__ = lazy_getattr(__name__, PUBLIC)


def __dir__():
    return sorted(set(globals()) | set(PUBLIC))


from rbadv import gym as _gym  # noqa: E402,F401  registers the rbadv/* environments
