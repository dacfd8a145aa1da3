"""The rigid engines by name: each engine's contact parameters, calibration knob and runner.

One :class:`Engine` per engine in :data:`ENGINES` ("mujoco", "pybullet"). Everything that picks
an engine by its name (the calibration, the evaluation, ``rbadv.rigid.simulate``) goes through
:func:`get_engine`. Adding an engine is one parameters module (its dataclass, ``KNOB`` and
``at_knob``), one engine module with ``simulate_<name>(scene, params)`` and one entry here.

Importing this module imports neither engine: the runner is imported on the first run.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Callable

from rbadv.rigid import mujoco_params, pybullet_params


@dataclass(frozen=True)
class Engine:
    """A rigid engine behind the engine-neutral scene description."""

    name: str
    params: type
    """its contact-parameter dataclass (defaults: the engine's uncalibrated settings)"""
    knob: str
    """the field of ``params`` the restitution calibration varies"""
    at_knob: Callable
    """(x in [0, 1], base params) -> params at knob position x; e falls as x grows"""
    runner: str
    """``"module:function"`` that runs a RigidScene: (scene, params) -> {body: RigidTrajectory}"""

    def simulate(self, scene, params=None):
        """Run ``scene`` (a RigidScene) with ``params`` (None: the defaults)."""
        module, function = self.runner.split(":")
        return getattr(importlib.import_module(module), function)(scene, params)

    def knob_params(self, x: float, base=None):
        """Contact parameters at knob position ``x`` in [0, 1], others as in ``base`` (default:
        the engine's defaults)."""
        base = base or self.params()
        if not isinstance(base, self.params):
            raise ValueError(f"base_params: expected {self.params.__name__} for engine {self.name!r}")
        return self.at_knob(x, base)

    def params_from_dict(self, d: dict):
        """Contact parameters from their dict (``dataclasses.asdict``)."""
        return self.params(**d)


ENGINES: dict[str, Engine] = {
    "mujoco": Engine("mujoco", mujoco_params.MujocoContactParams, mujoco_params.KNOB, mujoco_params.at_knob,
                     "rbadv.rigid.mujoco_engine:simulate_mujoco"),
    "pybullet": Engine("pybullet", pybullet_params.PybulletContactParams, pybullet_params.KNOB,
                       pybullet_params.at_knob, "rbadv.rigid.pybullet_engine:simulate_pybullet"),
}
"""every engine, by name"""

ENGINE_NAMES = tuple(ENGINES)
"""("mujoco", "pybullet")"""


def params_or_default(cls: type, params):
    """``params`` when it is a ``cls`` (an engine's contact parameters), ``cls()`` when None;
    ValueError naming the expected class otherwise."""
    params = params or cls()
    if not isinstance(params, cls):
        raise ValueError(f"params: expected {cls.__name__}, got {type(params).__name__}")
    return params


def get_engine(name: str) -> Engine:
    """The engine called ``name``; ValueError naming the known ones otherwise."""
    try:
        return ENGINES[name]
    except (KeyError, TypeError):
        raise ValueError(f"engine: {' or '.join(repr(n) for n in ENGINES)}, got {name!r}") from None
