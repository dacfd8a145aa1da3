"""The speed/accuracy trade as one setting: ``draft``, ``default`` (the scene file's tolerances)
or ``fine``.

A preset scales both tolerances that decide a run's accuracy, for every stage: the adaptive step
controller's ``step_tol`` (the local error allowed per internal step) and Newton's ``newton_tol``
(the residual, as a velocity [m/s]). ``draft`` loosens both 4x, ``fine`` tightens both 4x (as the
robust evaluation's tightened-tolerance check does, ``rbadv.scene.perturb.fine_scene``). The
output step h, the meshes and the contact parameters are not touched. What each preset costs and
how far it lands from ``fine``, per scene: docs/speed-accuracy.md#accuracy-presets.
"""
from __future__ import annotations

import copy
import dataclasses

PRESETS = {"draft": 4.0, "default": 1.0, "fine": 0.25}
"""preset -> factor on step_tol and newton_tol"""


HELP = "step and Newton tolerances: draft (x4), default (the scene's), fine (/4)"
"""the ``--accuracy`` option's help, on every command"""


def check_accuracy(preset) -> str:
    """``preset`` if it is one of PRESETS, else ValueError naming ``accuracy``."""
    if preset not in PRESETS:
        raise ValueError(f"accuracy: {preset!r} is not a preset (allowed: {', '.join(PRESETS)})")
    return preset


def with_tolerances(scene, factor: float, stages=("construct", "demo")):
    """A copy of ``scene`` whose stages' step and Newton tolerances are ``factor`` times theirs
    (a stage's own override, else the scene's)."""
    sc = copy.deepcopy(scene)
    for name in stages:
        st = sc.stage(name)
        tol = st.step_tol if st.step_tol is not None else sc.step_tol
        ntol = st.newton_tol if st.newton_tol is not None else sc.newton_tol
        setattr(sc, name, dataclasses.replace(st, step_tol=tol * factor, newton_tol=ntol * factor))
    return sc


def with_accuracy(scene, preset: str = "default"):
    """``scene`` at the accuracy ``preset`` (``default``: the scene itself, unchanged)."""
    check_accuracy(preset)
    return scene if preset == "default" else with_tolerances(scene, PRESETS[preset])
