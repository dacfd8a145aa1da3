"""rbadv: rigid body adversarial attacks.

A differentiable FEM/IPC simulator in torch (float64), moment-exact material fields, rigid
engines (MuJoCo, PyBullet) to compare against, and a Gymnasium attacker environment.
Heavy optional pieces (rigid engines, loggers, gym) are imported lazily.
"""
__version__ = "0.1.0"
from . import gym as _gym  # registers rbadv/* environments
