"""The evaluation: MuJoCo and PyBullet against the FEM on a scene's ``demo`` stage.

:func:`evaluate` is the pipeline (``pipeline.py``) over single-job modules:

- ``material_input``: ``--material`` -> :class:`MaterialInput` (:func:`resolve_material`);
- ``calibration`` (with ``cache``): each engine's contact knob calibrated so that the uniform
  reference object's first rebound in the ``construct`` stage has the normal restitution the
  stiff FEM baseline shows there (:func:`calibrate_scene`, cached under
  ``.cache/calibration/``); never tuned on an adversarial object;
- ``runs``: the seven runs (:data:`RUN_NAMES`) from the same demo state, with their energy
  checks; the result is a :class:`DemoEvaluation`;
- ``measures``: surface-point deviations, the scene's direction rule, first-impact ends;
- ``report``: the JSON-ready report (each run's outcome, the rigid reference vs adversarial
  deviation per engine, the angles of :data:`ANGLE_PAIRS`, the calibration) and
  :func:`format_table`;
- ``outputs``: :func:`write_outputs` (the report, a figure, ``trajectories.npz``, ``.rrd`` /
  ``.mcap`` logs) and :func:`plot`.

The engines come from the registry ``rbadv.rigid.engines``.
"""
from rbadv.evaluation.cache import CACHE_DIR, CALIBRATION_VERSION, KEYED_SOURCES
from rbadv.evaluation.calibration import (
    RIGID_CALIBRATION_SPAN,
    calibrate_knob,
    calibrate_scene,
    calibration_body,
    calibration_normal,
    calibration_scene,
    default_calibration,
    fem_first_rebound,
    params_from_dict,
)
from rbadv.evaluation.material_input import MaterialInput, reference_field, resolve_material
from rbadv.evaluation.measures import angle_rule, direction_after, first_impact_end, max_deviation, surface_points
from rbadv.evaluation.outputs import COLOURS, plot, write_outputs
from rbadv.evaluation.pipeline import evaluate
from rbadv.evaluation.report import ANGLE_PAIRS, ROUND_OFF, build_report, calibration_line, format_table
from rbadv.evaluation.runs import RUN_NAMES, DemoEvaluation, simulate_fem, simulate_rigid
from rbadv.rigid.engines import ENGINE_NAMES as ENGINES
from rbadv.rigid.restitution import KNOBS, knob_params
from rbadv.scene import SIZES

__all__ = [
    "ANGLE_PAIRS", "CACHE_DIR", "CALIBRATION_VERSION", "COLOURS", "ENGINES", "KEYED_SOURCES", "KNOBS",
    "RIGID_CALIBRATION_SPAN", "ROUND_OFF", "RUN_NAMES", "SIZES", "DemoEvaluation", "MaterialInput",
    "angle_rule", "build_report", "calibrate_knob", "calibration_line", "calibrate_scene", "calibration_body", "calibration_normal",
    "calibration_scene", "default_calibration", "direction_after", "evaluate", "fem_first_rebound",
    "first_impact_end", "format_table", "knob_params", "max_deviation", "params_from_dict", "plot",
    "reference_field", "resolve_material", "simulate_fem", "simulate_rigid", "surface_points", "write_outputs",
]
