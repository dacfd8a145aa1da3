"""``rbadv attack``'s options: the parser's arguments and the AttackConfig they make (a new run's,
or a resumed run's with --iterations). The command (``rbadv.cli.attack``) and a sweep's trials
(``rbadv.sweep``, whose spec keys are these options) share them."""
from __future__ import annotations

import json
from pathlib import Path

from rbadv.attack.config import STEP_CONTROLS
from rbadv.scene import SIZES
from rbadv.scene.accuracy import HELP as ACCURACY_HELP, PRESETS


PALETTE_ACCURACY = "fine"
"""the accuracy preset of ``--palette`` when ``--accuracy`` is not given"""


def add_arguments(p):
    p.add_argument("scene", nargs="?", default=None,
                   help="scene name (scenes/NAME.toml) or path (optional with --resume: the run's own)")
    p.add_argument("--size", choices=SIZES, default=None, help="mesh size (default full)")
    p.add_argument("--iterations", type=int, default=None, help="Adam updates in total (default 20)")
    p.add_argument("--lr", type=float, default=None, help="Adam step in normalised units (default 0.05)")
    p.add_argument("--lr-final", type=float, default=None, metavar="LR",
                   help="decay the step from --lr to this by the last iteration, on a cosine (default: constant)")
    p.add_argument("--seed", type=int, default=None, help="seed of the initial field's noise (default 0)")
    p.add_argument("--init-noise", type=float, default=None,
                   help="amplitude of the initial noise around the reference field, normalised (default 0.5)")
    p.add_argument("--checkpoint-every", type=int, default=None, help="iterations between checkpoints (default 5)")
    p.add_argument("--max-steps", type=int, default=None,
                   help="simulate at most this many construct steps (default: the whole stage)")
    p.add_argument("--objective", default=None, metavar="KIND",
                   help="objective instead of the scene's [objective] kind: divergence | direction (1 - cos of"
                        " the angle between the final centre-of-mass velocities; default: the scene's)")
    p.add_argument("--orientation-weight", type=float, default=None,
                   help="weight of the divergence's orientation part (default: the scene's [objective]"
                        " orientation_weight, else 1; 0: centre-of-mass path only)")
    p.add_argument("--init-field", default=None, help="start from this material field .npz or a structured field rattle[:ALPHA[:SKIN]] | porous[:E]"
                   " (default: noisy reference)")
    p.add_argument("--resume", type=Path, default=None,
                   help="continue the run in this folder (from its checkpoint, or from the start if it has none)")
    p.add_argument("--allow-changed-scene", action="store_true",
                   help="with --resume: continue although the scene file (or a mesh it names) changed")
    p.add_argument("--out", type=Path, default=None,
                   help="run folder, new or empty (default logs/attack-<scene>-<size>-<time>, made unique)")
    p.add_argument("--force", action="store_true", help="--out holds an earlier run: move it aside (DIR.old-<time>)")
    p.add_argument("--robust", type=int, default=None, metavar="K",
                   help="maximise the mean objective over K perturbed construct starts, and evaluate over K"
                        " perturbed demo throws, held out (seed + 1) (default 0: the nominal start only)")
    p.add_argument("--inversion-barrier", type=float, default=None, metavar="JHAT",
                   help="construct and evaluation with the inversion barrier below det F = JHAT in [0, 1)"
                        " (default: the scene's integrator.inversion_barrier; 0: off)")
    p.add_argument("--inversion-barrier-stiffness", type=float, default=None, metavar="PA",
                   help="the barrier's modulus [Pa] (default: the scene's; 0: each tet's own alpha^3 mu)")
    p.add_argument("--fields", default=None, metavar="NAMES",
                   help="comma-separated fields the attack varies (default: all the scene's: E, nu, rho, alpha where"
                        " optimised, viscosity where [bounds] viscosity is given); the others keep the reference's")
    p.add_argument("--palette", default=None, metavar="NAME",
                   help="attack over a palette of real materials (a shipped one: pla_steel, pla_tpu_steel; or a"
                        " palette TOML file): the initial field is rounded onto it and the infill is optimised;"
                        " --accuracy then defaults to fine")
    p.add_argument("--accuracy", default=None, choices=tuple(PRESETS),
                   help=ACCURACY_HELP + ", for the construct and the evaluation")
    p.add_argument("--step-control", default=None, choices=STEP_CONTROLS,
                   help="the gradient's step sizes: differentiate the step controller (the adaptive forward's"
                        " slope), or hold the schedule the forward chose (frozen); default auto: differentiate"
                        " unless the construct has handles or kinematic obstacles (docs/design.md §5)")
    p.add_argument("--no-evaluate", action="store_true", help="skip the evaluation at the end")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


_OPTIONS = {"size": "size", "iterations": "iterations", "lr": "lr", "lr_final": "lr_final", "seed": "seed",
            "init_noise": "init_noise",
            "checkpoint_every": "checkpoint_every", "max_steps": "max_steps",
            "orientation_weight": "orientation_weight", "objective": "objective", "init_field": "init_field",
            "robust": "robust", "fields": "fields", "accuracy": "accuracy", "palette": "palette", "step_control": "step_control",
            "inversion_barrier": "inversion_barrier", "inversion_barrier_stiffness": "inversion_barrier_stiffness"}


def config_from_args(args):
    """The run's AttackConfig and folder: the defaults (new run; folder None: a new one under
    logs/) or the resumed run's config, with the options given on the command line applied (a
    resumed run takes only --iterations). ValueError names a bad option."""
    from rbadv.attack.run import CONFIG
    from rbadv.attack.config import AttackConfig

    given = {k: getattr(args, a) for a, k in _OPTIONS.items() if getattr(args, a, None) is not None}
    if "fields" in given:
        given["fields"] = [f.strip() for f in given["fields"].split(",") if f.strip()]
    if args.resume is not None:
        if args.out is not None or args.force:
            raise ValueError("--resume: continues the run in its own folder (allowed: no --out or --force with it)")
        path = args.resume / CONFIG
        if not path.is_file():
            raise ValueError(f"--resume: {args.resume}: has no {CONFIG} (allowed: an attack run folder)")
        try:
            data = json.loads(path.read_text())
            data.setdefault("step_control", "frozen")  # a run made before the option: as it ran
            cfg = AttackConfig(**data)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"{path}: not an attack config ({exc})") from None
        if args.scene is not None and args.scene != cfg.scene:
            raise ValueError(f"scene: {args.scene!r} differs from the resumed run's {cfg.scene!r}")
        other = sorted(set(given) - {"iterations"})
        if other:
            raise ValueError(f"--resume: only --iterations may change in a resumed run (got {', '.join(other)})")
        if "iterations" in given:
            cfg.iterations = given["iterations"]
        return cfg, args.resume
    if args.allow_changed_scene:
        raise ValueError("--allow-changed-scene: only with --resume")
    if args.scene is None:
        raise ValueError("scene: required (a scene name such as ball, star, bunny, cubes, bat, or a path)")
    from rbadv.scene import scene_path

    scene_path(args.scene)  # SceneError now for a missing scene, before a folder is claimed
    if "palette" in given and "accuracy" not in given:
        # a palette's soft infill is not converged at the scenes' tolerances, chosen for glass:
        # the star's construct objective scored 3.1 / 12.3 / 9.6 at tolerances x1, / 4, / 16 (docs/fabrication.md)
        given["accuracy"] = PALETTE_ACCURACY
    cfg = AttackConfig(scene=args.scene, **given)
    cfg.validate()
    return cfg, args.out
