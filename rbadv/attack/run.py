"""The attack: gradient ascent with Adam on the attack problem's reward.

The optimiser's variable is the normalised material field x (T, F) in [-1, 1]
(``rbadv.attack.problem``, the problem the Gymnasium env ``rbadv.gym.env`` wraps). Each iteration
evaluates x with the adjoint (reward and d reward / dx, moments made exact by the problem's
``project`` mode), replaces x by the simulated, moment-exact field's normalised form,
and takes one Adam ascent step (beta1 = 0.7, beta2 = 0.95 as in the paper); the updated x is
clipped to [-1, 1] (the optimiser's own variable, not user input). Adam's epsilon is relative:
``eps`` times the root mean square of the first gradient (rewards are O(1e-6) m^2, so an absolute
1e-8 would swamp the update). The last update is evaluated once more without gradients (the
"final" iterate); the best iterate is the highest reward seen.

A run folder (``rbadv.runtime.run_folder``: never one holding another run) holds ``config.json`` (with
``scene_sha256``, the digest of the scene file and the mesh files it names), ``checkpoint.npz``
(every ``checkpoint_every`` iterations and at the end: the field, Adam's state, the best iterate,
the halve-the-step retry state and the whole history, in one atomic write), ``history.json`` (a
readable copy of that history, written after the checkpoint) and, when the run ends
(``rbadv.attack.outputs``), ``best_field.npz``, ``final_field.npz``, ``objective.png``, ``material.png``,
``construct.rrd``/``construct.mcap`` (reference, best and final construct runs) and
``summary.json`` (with the evaluation's result when ``rbadv.evaluation`` is available). Every
file is written atomically (``rbadv.recording.atomic``).

``resume`` continues a run folder up to ``iterations`` updates in total, from any interruption:
from its checkpoint (bit for bit like an uninterrupted run, retries included), or, killed before
the first checkpoint, from iteration 0 again (it says so); a scene file changed since the run
began is refused unless ``allow_changed_scene``.
"""
from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from rbadv.attack.config import AttackConfig
from rbadv.attack.optimiser import Adam, step_size
from rbadv.runtime.errors import SimulationError
from rbadv.runtime.jsonable import jsonable

CHECKPOINT = "checkpoint.npz"
CONFIG = "config.json"
HISTORY = "history.json"
SUMMARY = "summary.json"
MAX_RETRIES = 3
"""consecutive failed simulations (each halves the step back towards the last good iterate) before giving up"""


def _record(k: int, ev, wall_s: float, kind: str) -> dict:
    r = dict(iteration=k, kind=kind, reward=ev.reward, objective=ev.objective, divergence=ev.divergence,
             target_cost=ev.target_cost, penalty=ev.penalty, max_moment_residual=ev.max_moment_residual,
             rotation_deg=ev.rotation_deg, direction_deg=ev.direction_deg, wall_s=wall_s,
             newton_iterations=ev.diagnostics.get("newton_iterations"),
             forward_s=ev.timings["forward_s"], backward_s=ev.timings["backward_s"])
    if ev.gradient is not None:
        r["gradient_rms"] = float(np.sqrt(np.mean(ev.gradient**2)))
    return r


PALETTE_MARGIN = 0.02
"""a palette attack starts this far (normalised) inside the infill's range"""


def initial_field(problem, cfg: AttackConfig) -> np.ndarray:
    """``cfg.init_field`` normalised, or the reference's normalised field plus seeded uniform noise
    of amplitude ``init_noise``, clipped; a palette problem's: the infill of its assignment."""
    from rbadv.attack.palette_problem import PaletteProblem

    if isinstance(problem, PaletteProblem):  # strictly inside: at the assignment itself, whose moments are
        # exact, the projection's multipliers are 0 and every tet on an infill bound sits exactly on it (a kink)
        return np.clip(problem.action_of(problem.assignment.infill), -1.0 + PALETTE_MARGIN, 1.0 - PALETTE_MARGIN)
    if cfg.init_field is not None:
        from rbadv.evaluation.material_input import spec_field

        return spec_field(problem.scene, cfg.init_field, cfg.size, option="init_field").to_normalised(problem.bounds)
    rng = np.random.default_rng(cfg.seed)
    x = problem.reference_field.to_normalised(problem.bounds)
    noise = rng.uniform(-1.0, 1.0, size=x.shape)
    if cfg.fields is not None:  # the fixed columns keep the reference's value
        noise = noise * free_columns(problem, cfg)[None, :]
    return np.clip(x + cfg.init_noise * noise, -1.0, 1.0)


def free_columns(problem, cfg: AttackConfig) -> np.ndarray:
    """(F,) 1.0 for the action's columns the attack varies (``cfg.fields``), 0.0 for the others;
    ValueError naming a field the scene does not make a column."""
    names = problem.action_fields
    if cfg.fields is None:
        return np.ones(len(names))
    missing = [f for f in cfg.fields if f not in names]
    if missing:
        raise ValueError(f"fields: {', '.join(missing)} not a field of {problem.scene.path} (allowed: {', '.join(names)};"
                         " the viscosity is one where the scene's [bounds] viscosity gives it a range)")
    return np.array([1.0 if n in cfg.fields else 0.0 for n in names])


def _write_json(path: Path, data) -> None:
    from rbadv.recording.atomic import write_json

    write_json(path, jsonable(data))


def scene_digest(scene_arg: str) -> str:
    """SHA-256 of the scene file's bytes and of every mesh file it names (``generator = "file"``
    bodies, ``mesh`` obstacles), so that a resumed run notices any change to what it simulates."""
    import hashlib

    from rbadv.scene import load_scene, scene_path

    path = scene_path(scene_arg)
    h = hashlib.sha256(path.read_bytes())
    scene = load_scene(path)
    files = []
    for t in scene.templates.values():
        for mesh in (t.mesh, t.small_mesh or {}):
            if mesh.get("generator", t.mesh.get("generator")) == "file" and "path" in mesh:
                files.append(mesh["path"])
    for st in (scene.construct, scene.demo):
        files += [o.params["path"] for o in st.obstacles if o.type == "mesh"]
    for f in files:
        q = Path(f) if Path(f).is_absolute() else path.parent / f
        h.update(f"|{f}|".encode())
        h.update(q.read_bytes() if q.is_file() else b"<missing>")
    return h.hexdigest()


def _save_checkpoint(out: Path, x, adam: Adam, k_next: int, best_x, best_reward: float, history: list,
                     retry: dict) -> None:
    """One atomic write of everything a resume needs (state, retry state, history), then the
    readable ``history.json`` copy: a kill between the two leaves the checkpoint whole."""
    from rbadv.recording.atomic import savez

    x_good, last_step = retry.get("x_good"), retry.get("last_step")
    savez(out / CHECKPOINT, x=x, next_iteration=np.array(k_next), best_x=best_x, best_reward=np.array(best_reward),
          history_json=np.array(json.dumps(jsonable(history))),
          has_retry_state=np.array(x_good is not None),
          x_good=np.zeros_like(x) if x_good is None else x_good,
          last_step=np.zeros_like(x) if last_step is None else last_step,
          failures=np.array(int(retry.get("failures", 0))), **adam.state())
    _write_json(out / HISTORY, history)


def _load_checkpoint(out: Path, shape) -> dict:
    z = np.load(out / CHECKPOINT)
    st = dict(x=np.array(z["x"]), k0=int(z["next_iteration"]), best_x=np.array(z["best_x"]),
              best_reward=float(z["best_reward"]), z=z)
    if st["x"].shape != shape:
        raise ValueError(f"{out / CHECKPOINT}: field shape {st['x'].shape} does not match the scene's {shape}")
    if "history_json" in z.files:
        st["history"] = json.loads(str(z["history_json"]))
    else:  # a checkpoint written before the history moved into it
        st["history"] = json.loads((out / HISTORY).read_text()) if (out / HISTORY).is_file() else []
    has = "has_retry_state" in z.files and bool(z["has_retry_state"])
    st["retry"] = dict(x_good=np.array(z["x_good"]) if has else None,
                       last_step=np.array(z["last_step"]) if has else None,
                       failures=int(z["failures"]) if "failures" in z.files else 0)
    return st


def make_problem(cfg: AttackConfig):
    """The ``AttackProblem`` that ``cfg`` attacks (``cfg.problem_config()``); with ``cfg.palette``,
    its ``PaletteProblem``: the initial continuous field rounded onto the palette."""
    from rbadv.attack.problem import AttackProblem

    problem = AttackProblem(cfg.problem_config())
    if cfg.palette is None:
        return problem
    from rbadv.attack.palette_problem import make_palette_problem
    from rbadv.fabrication.palette import load_palette

    start = problem.prepare(initial_field(problem, cfg)).field
    return make_palette_problem(problem, load_palette(cfg.palette), start)


def default_folder(cfg: AttackConfig) -> Path:
    """``logs/attack-<scene>-<size>-<time>`` (``rbadv.runtime.run_folder.claim`` adds ``-2``, ... if taken)."""
    from rbadv.runtime.run_folder import timestamp

    return Path("logs") / f"attack-{Path(cfg.scene).stem}-{cfg.size}-{timestamp()}"


def run_attack(cfg: AttackConfig, out: Path | None, *, resume: bool = False, force: bool = False,
               allow_changed_scene: bool = False, progress: bool = True, evaluate: bool = True, log=print,
               default_out: Path | None = None, on_iteration=None) -> dict:
    """Run (or with ``resume`` continue) an attack in folder ``out``; returns the summary dict.

    A new run claims ``out`` (None: a new folder ``default_out``, else :func:`default_folder`, made
    unique; ``rbadv.runtime.run_folder.claim``:
    RunFolderError if it holds another run, unless ``force`` moves that aside). ``resume``: ``out``
    must hold this run's ``config.json`` (``cfg`` read from it); see the module docstring.
    ``on_iteration(record)``, if given, is called after each gradient iteration with its history
    record plus ``best_reward`` and ``checkpoint_saved`` (whether ``out`` now holds a checkpoint of
    it): how ``rbadv sweep`` reports progress to Ray Tune."""
    from rbadv.runtime.run_folder import claim, lock

    cfg.validate()
    digest = scene_digest(cfg.scene)
    if resume:
        out = Path(out)
        if not (out / CONFIG).is_file():
            raise ValueError(f"--resume: {out}: has no {CONFIG} (allowed: an attack run folder)")
        lock(out, what="--resume")
        if cfg.scene_sha256 is not None and cfg.scene_sha256 != digest:
            if not allow_changed_scene:
                raise ValueError(f"{cfg.scene}: changed since the run in {out} began (scene sha256"
                                 f" {cfg.scene_sha256[:12]}... -> {digest[:12]}...) (allowed: the same scene;"
                                 " --allow-changed-scene continues with the changed one)")
            log(f"resume: the scene {cfg.scene} has changed since the run began; continuing with it as asked")
        if cfg.scene_sha256 != digest:
            cfg.scene_changes.append(dict(old=cfg.scene_sha256, new=digest))
    else:
        out = claim(out, default_out or default_folder(cfg), command="attack", force=force, log=log)
    if cfg.scene_sha256 != digest:
        cfg.scene_sha256 = digest
    problem = make_problem(cfg)
    T, F = problem.shape
    free = free_columns(problem, cfg)
    adam = Adam((T, F), cfg.lr, cfg.beta1, cfg.beta2)
    history: list = []
    retry = dict(x_good=None, last_step=None, failures=0)
    started_over = False
    if resume and (out / CHECKPOINT).is_file():
        st = _load_checkpoint(out, (T, F))
        x, k0, best_x, best_reward = st["x"], st["k0"], st["best_x"], st["best_reward"]
        adam.load(st["z"])
        history = [h for h in st["history"] if h["kind"] in ("gradient", "failed") and h["iteration"] < k0]
        retry = st["retry"]
    else:
        if resume:
            started_over = True
            log(f"resume: {out} has no {CHECKPOINT} yet (interrupted before the first one, every"
                f" {cfg.checkpoint_every} iterations): starting over from iteration 0 with its config")
        x, k0 = initial_field(problem, cfg), 0
        best_x, best_reward = x.copy(), -math.inf
    if cfg.scene_changes and cfg.scene_changes[-1].get("at_iteration") is None:
        cfg.scene_changes[-1]["at_iteration"] = k0
    _write_json(out / CONFIG, asdict(cfg))
    t_start = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.iterations, initial=min(k0, cfg.iterations), desc=f"attack {problem.scene.name}",
                   unit="it", file=sys.stderr)
    x_good, last_step, failures = retry["x_good"], retry["last_step"], retry["failures"]
    k = k0
    while k < cfg.iterations:
        t0 = time.perf_counter()
        try:
            ev = problem.evaluate(x, gradients=True)
        except SimulationError as e:
            failures += 1
            history.append(dict(iteration=k, kind="failed", error=str(e)))
            if x_good is None or failures > MAX_RETRIES:
                _write_json(out / HISTORY, history)  # the failed tries, beside the last checkpoint
                raise
            last_step = 0.5 * last_step
            x = np.clip(x_good + last_step, -1.0, 1.0)
            log(f"iteration {k}: simulation failed ({e}); retrying with half the step")
            continue
        failures = 0
        history.append(_record(k, ev, time.perf_counter() - t0, "gradient"))
        if ev.reward > best_reward:
            best_reward, best_x = ev.reward, ev.normalised.copy()
        x_good = ev.normalised
        adam.lr = history[-1]["lr"] = step_size(cfg, k)
        last_step = adam.step(ev.gradient * free[None, :], cfg.eps)
        x = np.clip(x_good + last_step, -1.0, 1.0)
        k += 1
        if bar is not None:
            bar.set_postfix(objective=f"{ev.objective:.4g}", best=f"{best_reward:.4g}",
                            residual=f"{ev.max_moment_residual:.1e}")
            bar.update(1)
        saved = k % cfg.checkpoint_every == 0 or k == cfg.iterations
        if saved:
            _save_checkpoint(out, x, adam, k, best_x, best_reward, history,
                             dict(x_good=x_good, last_step=last_step, failures=failures))
        if on_iteration is not None:
            on_iteration(dict(history[-1], best_reward=best_reward, checkpoint_saved=saved))
    if bar is not None:
        bar.close()
    if k0 >= cfg.iterations and not (out / CHECKPOINT).is_file():
        _save_checkpoint(out, x, adam, k, best_x, best_reward, history,
                         dict(x_good=x_good, last_step=last_step, failures=failures))
    opt_wall = time.perf_counter() - t_start
    # the final iterate (the last update), forward only
    t0 = time.perf_counter()
    ev_final = problem.evaluate(x)
    history.append(_record(cfg.iterations, ev_final, time.perf_counter() - t0, "final"))
    if ev_final.reward > best_reward:
        best_reward, best_x = ev_final.reward, ev_final.normalised.copy()
    ev_best = ev_final if np.array_equal(best_x, ev_final.normalised) else problem.evaluate(best_x)
    _write_json(out / HISTORY, history)
    from rbadv.attack.outputs import finish

    summary = finish(cfg, out, problem, ev_best, ev_final, history, opt_wall, evaluate=evaluate, log=log)
    summary["resumed"] = dict(from_iteration=k0, started_over=started_over) if resume else None
    _write_json(out / SUMMARY, summary)
    return summary
