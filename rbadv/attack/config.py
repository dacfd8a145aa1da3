"""What an attack is, validated once: :class:`ProblemConfig` (the attack problem: scene, size,
moment mode, objective, simulator overrides, robust starts), which ``AttackProblem``, the
Gymnasium env and a sweep trial take as it is, and :class:`AttackConfig` (a run: the optimiser and
its run folder's ``config.json``), whose problem is :meth:`AttackConfig.problem_config`."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

def _bad(name: str, value, allowed: str):
    raise ValueError(f"{name}: {value!r} (allowed: {allowed})")


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class ProblemConfig:
    """The attack problem's options (``rbadv.attack.problem``), checked when made: a bad one is a
    ValueError naming it and what is allowed."""

    scene: object = "ball"
    """a scene name (``scenes/NAME.toml``), a path or a loaded ``Scene``"""
    size: str = "full"
    """"full" or "small" (the scene's reduced meshes)"""
    moment_mode: str = "project"
    """"project" (moment-exact fields), "penalty" or "none" (``rbadv.moments``)"""
    penalty_coefficient: float = 1.0
    """c >= 0 of the penalty mode [m^2]"""
    max_steps: int | None = None
    """simulate at most this many construct steps (None: the stage's duration)"""
    horizon: float | None = None
    """tau >= 0 [s] of the divergence's velocity term (None: demo minus construct duration)"""
    orientation_weight: float | None = None
    """w >= 0 of the divergence's non-centre-of-mass part (None: the scene's, else 1)"""
    newton_tol: float | None = None
    """override of the scene's Newton tolerance [m/s]"""
    linear_solver: str = "auto"
    """the simulator's backend ("auto": CHOLMOD, except in a forked child: cholespy, else scipy)"""
    checkpoint: bool = False
    """the adjoint's low-memory mode (refactorise in backward)"""
    robust: int = 0
    """K > 0: the mean over K construct stages with perturbed throws (``rbadv.scene.perturb``)"""
    robust_seed: int = 0
    """seed of the perturbed throws"""
    inversion_barrier: float | None = None
    """the inversion barrier's det F threshold in [0, 1) (None: the scene's)"""
    inversion_barrier_stiffness: float | None = None
    """its modulus [Pa] (None: the scene's; 0: each tet's own)"""
    factor_reuse_cg: int | None = None
    """override of ``SimOptions.factor_reuse_cg`` (0: factorise every Newton iteration)"""
    objective: str | None = None
    """one of ``OBJECTIVE_OVERRIDES`` instead of the scene's ``[objective] kind``"""
    accuracy: str = "default"
    """the step and Newton tolerances' preset (``rbadv.scene.accuracy``: draft, default, fine)"""
    step_control: str = "auto"
    """the adjoint's step sizes (``differentiable_rollout``): "differentiate" follows the step
    controller (the adaptive forward's gradient), "frozen" holds the schedule; "auto":
    differentiate unless the construct stage has handles or kinematic obstacles"""

    def __post_init__(self):
        from rbadv.attack.objective import OBJECTIVE_OVERRIDES
        from rbadv.moments.matrix import MOMENT_MODES

        if self.size not in ("full", "small"):
            _bad("size", self.size, "full, small")
        if self.moment_mode not in MOMENT_MODES:
            _bad("moment_mode", self.moment_mode, ", ".join(MOMENT_MODES))
        if not (_number(self.penalty_coefficient) and self.penalty_coefficient >= 0):
            _bad("penalty_coefficient", self.penalty_coefficient, "a finite number >= 0")
        if self.max_steps is not None and not (isinstance(self.max_steps, int) and not isinstance(self.max_steps, bool)
                                               and self.max_steps >= 1):
            _bad("max_steps", self.max_steps, "an integer >= 1 or None")
        if self.horizon is not None and not (_number(self.horizon) and self.horizon >= 0):
            _bad("horizon", self.horizon, "a finite number >= 0 [s], or unset: the demo beyond the construct")
        w = self.orientation_weight
        if w is not None and not (_number(w) and w >= 0):
            _bad("orientation_weight", w, "a finite number >= 0 (or unset: the scene's)")
        if self.newton_tol is not None and not (_number(self.newton_tol) and self.newton_tol > 0):
            _bad("newton_tol", self.newton_tol, "a number > 0 [m/s] (or unset: the scene's)")
        if not (isinstance(self.robust, int) and not isinstance(self.robust, bool) and 0 <= self.robust <= 1000):
            _bad("robust", self.robust, "an integer in [0, 1000] (0: no perturbed starts)")
        if not (isinstance(self.robust_seed, int) and not isinstance(self.robust_seed, bool)):
            _bad("robust_seed", self.robust_seed, "an integer")
        j = self.inversion_barrier
        if j is not None and not (_number(j) and 0 <= j < 1):
            _bad("inversion_barrier", j, "a det F threshold in [0, 1) (0: off; unset: the scene's)")
        k = self.inversion_barrier_stiffness
        if k is not None and not (isinstance(k, (int, float)) and not isinstance(k, bool) and 0 <= k < math.inf):
            _bad("inversion_barrier_stiffness", k, "a modulus in [0, inf) Pa (0: each tet's own; unset: the scene's)")
        f = self.factor_reuse_cg
        if f is not None and not (isinstance(f, int) and not isinstance(f, bool) and f >= 0):
            _bad("factor_reuse_cg", f, "an integer >= 0 (0: factorise every Newton iteration)")
        if self.objective is not None and self.objective not in OBJECTIVE_OVERRIDES:
            _bad("objective", self.objective, ", ".join(OBJECTIVE_OVERRIDES) + " (or unset: the scene's)")
        from rbadv.scene.accuracy import PRESETS

        if self.accuracy not in PRESETS:
            _bad("accuracy", self.accuracy, ", ".join(PRESETS))
        if self.step_control not in STEP_CONTROLS:
            _bad("step_control", self.step_control, ", ".join(STEP_CONTROLS))


STEP_CONTROLS = ("auto", "differentiate", "frozen")
"""``ProblemConfig.step_control``'s values"""


INIT_FIELD_KINDS = ("structured", "file")
"""the material specs an attack can start from (``rbadv.field.spec``)"""


@dataclass
class AttackConfig:
    """What an attack run is (``config.json`` of its folder)."""

    scene: str
    """scene name or path"""
    size: str = "full"
    """"full" or "small" (the scene's reduced meshes)"""
    iterations: int = 20
    """Adam updates in total (a resumed run continues up to this count)"""
    lr: float = 0.05
    """Adam step size in normalised units (the box is [-1, 1])"""
    lr_final: float | None = None
    """the step size at the last iteration, reached on a cosine from ``lr`` (:func:`step_size`);
    None: constant ``lr``"""
    beta1: float = 0.7
    beta2: float = 0.95
    eps: float = 1e-8
    """Adam's epsilon relative to the first gradient's root mean square"""
    seed: int = 0
    """seed of the initial field's noise"""
    init_noise: float = 0.5
    """initial field: the reference's normalised field plus uniform noise of this amplitude, clipped"""
    checkpoint_every: int = 5
    max_steps: int | None = None
    """simulate at most this many construct steps (None: the whole stage)"""
    moment_mode: str = "project"
    objective: str | None = None
    """the objective kind instead of the scene's (``rbadv.attack.objective.OBJECTIVE_OVERRIDES``; None: the scene's)"""
    orientation_weight: float | None = None
    """weight of the divergence's non-centre-of-mass part (``AttackProblem``; 0: direction of travel only;
    None: the scene's ``[objective] orientation_weight``, else 1)"""
    init_field: str | None = None
    """start from this material field (.npz, ``MaterialField.save``) or structured field
    (``rattle[:ALPHA[:SKIN]]``, ``porous[:E]``: ``rbadv.field.structured``) instead of the noisy reference"""
    robust: int = 0
    """K > 0: maximise the mean objective over K perturbed construct starts (``rbadv.evaluation.robust``,
    seeded by ``seed``; one adjoint each), and evaluate the result over K perturbed demo throws
    seeded by ``seed + 1`` (held out: other perturbations than the starts')"""
    inversion_barrier: float | None = None
    """construct and evaluation with the inversion barrier below this det F (None: the scene's;
    ``SimOptions.inversion_barrier``)"""
    inversion_barrier_stiffness: float | None = None
    """the barrier's modulus [Pa] (None: the scene's; 0: each tet's own)"""
    fields: list | None = None
    """the fields the attack varies, a subset of the scene's (its bounds' columns: E, nu, rho,
    alpha where optimised, viscosity where the bounds give it a range); the others stay at the
    reference's value (e.g. ["viscosity"]: damping alone). None: all of them"""
    accuracy: str = "default"
    """the step and Newton tolerances' preset (``rbadv.scene.accuracy``) of the construct and the evaluation"""
    step_control: str = "auto"
    """the adjoint's step sizes (``ProblemConfig.step_control``); a resumed run made before the
    option keeps "frozen", as it ran"""
    palette: str | None = None
    """attack over this palette (a shipped name or a TOML file, ``rbadv.fabrication.palette``): the
    initial continuous field (``init_field``, else the noisy reference) is rounded onto it once and
    the action is then the infill of its infilled tets (``rbadv.attack.palette_problem``); None: the
    continuous attack"""
    scene_sha256: str | None = None
    """digest of the scene file and the mesh files it names (:func:`scene_digest`), recorded when
    the run starts; a resumed run refuses a changed scene (None: a run made before it was recorded)"""
    scene_changes: list = field(default_factory=list)
    """resumes that accepted a changed scene (``allow_changed_scene``): {at_iteration, old, new}"""

    def problem_config(self) -> ProblemConfig:
        """The problem this run attacks (robust starts seeded by ``seed``); ValueError for a bad option."""
        return ProblemConfig(self.scene, size=self.size, moment_mode=self.moment_mode, max_steps=self.max_steps,
                             orientation_weight=self.orientation_weight, robust=self.robust, robust_seed=self.seed,
                             inversion_barrier=self.inversion_barrier,
                             inversion_barrier_stiffness=self.inversion_barrier_stiffness, objective=self.objective,
                             accuracy=self.accuracy, step_control=self.step_control)

    def validate(self) -> None:
        bad = _bad
        self.problem_config()  # the problem's options (size, moments, objective, barrier, robust, ...)
        if not (isinstance(self.iterations, int) and self.iterations >= 0):
            bad("iterations", self.iterations, "an integer >= 0")
        for name in ("lr", "eps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                bad(name, v, "a finite number > 0")
        f = self.lr_final
        if f is not None and not (isinstance(f, (int, float)) and math.isfinite(f) and f > 0):
            bad("lr_final", f, "a finite number > 0 (or unset: constant lr)")
        for name in ("beta1", "beta2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 <= v < 1):
                bad(name, v, "[0, 1)")
        if not (isinstance(self.init_noise, (int, float)) and 0 <= self.init_noise <= 2):
            bad("init_noise", self.init_noise, "[0, 2]")
        if not (isinstance(self.checkpoint_every, int) and self.checkpoint_every >= 1):
            bad("checkpoint_every", self.checkpoint_every, "an integer >= 1")
        if self.fields is not None:
            from rbadv.field.material_field import ALL_FIELDS

            if (not isinstance(self.fields, (list, tuple)) or not self.fields
                    or any(f not in ALL_FIELDS for f in self.fields) or len(set(self.fields)) != len(self.fields)):
                bad("fields", self.fields, "a non-empty list of distinct names from " + ", ".join(ALL_FIELDS))
        if self.init_field is not None:
            from rbadv.field.spec import parse_material_spec

            parse_material_spec(self.init_field, kinds=INIT_FIELD_KINDS, option="init_field")
        if self.palette is not None:
            from rbadv.fabrication.palette import load_palette

            if not isinstance(self.palette, str):
                bad("palette", self.palette, "a shipped palette's name or a palette TOML file")
            load_palette(self.palette)
            if self.fields is not None:
                bad("fields", self.fields, "unset with a palette (its action is the infill)")
            if self.moment_mode != "project":
                bad("moment_mode", self.moment_mode, "project with a palette (its objects keep the moments exactly)")
