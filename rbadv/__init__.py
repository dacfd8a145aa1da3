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

import importlib

__version__ = "0.1.0"

PIPELINE_LAYERS = (("cli", "gym"), ("attack", "sweep", "bench"), ("evaluation", "rigid"), ("scene",),
                   ("sim", "field", "moments"), ("mesh",), ("recording", "runtime"))
"""the packages from the top of the pipeline (entry points) down to its foundations"""

PUBLIC = {
    "load_scene": "rbadv.scene",
    "build_stage": "rbadv.scene.build",
    "Simulator": "rbadv.sim.simulator",
    "Material": "rbadv.sim.material",
    "differentiable_rollout": "rbadv.sim.adjoint.rollout",
    "MaterialField": "rbadv.field.material_field",
    "MaterialBounds": "rbadv.field.material_field",
    "project_material_field": "rbadv.moments.projection",
    "moment_matrix": "rbadv.moments.matrix",
    "AttackConfig": "rbadv.attack.config",
    "AttackProblem": "rbadv.attack.problem",
    "run_attack": "rbadv.attack.run",
    "evaluate": "rbadv.evaluation.pipeline",
    "Trajectory": "rbadv.recording.trajectory",
    "SimulationError": "rbadv.runtime.errors",
}
"""public name -> the module that defines it"""

__all__ = sorted(PUBLIC)


def __getattr__(name: str):
    if name in PUBLIC:
        value = getattr(importlib.import_module(PUBLIC[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'rbadv' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(PUBLIC))


from rbadv import gym as _gym  # noqa: E402,F401  registers the rbadv/* environments
