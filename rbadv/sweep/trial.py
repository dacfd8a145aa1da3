"""One sweep point as a Ray Tune trial (:func:`attack_trial`, in a Ray worker): ``rbadv attack``'s
code on the point's options, its run folder travelling as Tune checkpoints; and the folder's
small atomic JSON files."""
from __future__ import annotations

import json
import os
import shutil
import socket
import sys
import tempfile
import time
from pathlib import Path

from rbadv.sweep.spec import TRIAL_INFO, attack_namespace


# ---------------------------------------------------------------------------------------- files
def write_atomic(path: Path, data: bytes | str) -> None:
    """Write ``path`` through a partial file renamed into place (rbadv.recording.atomic)."""
    from rbadv.recording.atomic import commit, prepare

    final, part = prepare(path)
    with open(part, "wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)
    commit(part, final)


def _write_json(path: Path, data) -> None:
    from rbadv.runtime.jsonable import jsonable

    write_atomic(path, json.dumps(jsonable(data), indent=1))


def _read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None


# ------------------------------------------------------------------------------------ the trial
def _trial_name(trial) -> str:
    """Tune trial name and directory: the point's name (picklable: Tune keeps it for restore)."""
    return trial.config["point"]["name"]


def _final_metrics(summary: dict, info: dict) -> dict:
    b = summary.get("best") or {}
    ev = summary.get("evaluation")
    m = dict(final=True, initial_objective=summary.get("initial_objective"), best_objective=b.get("objective"),
             final_objective=(summary.get("final") or {}).get("objective"),
             best_max_moment_residual=b.get("max_moment_residual"), flipped_fraction=flipped_fraction(ev),
             wall_s=info.get("wall_s"), attempts=len(info.get("attempts", [])))
    return {k: v for k, v in m.items() if v is not None}


def flipped_fraction(ev) -> float | None:
    """Fraction of the adversarial FEM outcomes that differ from the rigid prediction: the
    evaluation's own ``flipped_fraction`` when it gives one (robust evaluation), else 0 or 1 for
    its one ``fem_adversarial`` run against the reference consensus (fem_stiff, mujoco and
    pybullet on the reference moments; mujoco_reference when they disagree). None without one."""
    if not isinstance(ev, dict) or "error" in ev:
        return None
    if ev.get("flipped_fraction") is not None:
        return float(ev["flipped_fraction"])
    out = ev.get("outcomes") or {}
    adv = out.get("fem_adversarial")
    trio = [out.get(n) for n in ((ev.get("outcomes_agree") or {}).get("runs") or ())]
    ref = trio[0] if trio and len(set(trio)) == 1 else out.get("mujoco_reference")
    if adv in (None, "failed", "skipped") or ref in (None, "failed", "skipped"):
        return None
    return float(adv != ref)


def attack_trial(config: dict) -> None:
    """One sweep point in a Ray worker: ``rbadv attack``'s code on the point's options.

    Thread policy first (the CPUs Ray assigned: 1 by default). The run folder (``trial.json``
    added: attempts, host, times) lives in a temporary folder of the worker that only Tune
    checkpoints leave (the trial directory would be uploaded a second time by Tune's driver sync);
    a checkpoint Tune hands back (a retry or a resumed sweep) is unpacked there and the attack
    resumes from it."""
    from ray import tune

    from rbadv.runtime.threads import apply_thread_policy, ray_task_cpus

    pol = apply_thread_policy(ray_task_cpus() or 1)
    point = config["point"]
    work = Path(tempfile.mkdtemp(prefix=f"rbadv-trial-{point['name'][:40]}-"))
    try:
        _attack_trial(point, work / "run", pol.threads)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _attack_trial(point: dict, run: Path, threads: int) -> None:
    from ray import tune

    from rbadv.attack.run import CHECKPOINT, SUMMARY, run_attack
    from rbadv.attack.options import config_from_args

    params = point["params"]
    ck = tune.get_checkpoint()
    resume = False
    if ck is not None:
        ck.to_directory(str(run))
        info = _read_json(run / TRIAL_INFO) or {}
        if (run / SUMMARY).is_file() and info.get("finished"):  # complete, only its end went unrecorded
            tune.report(_final_metrics(_read_json(run / SUMMARY), info))
            return
        resume = (run / CHECKPOINT).is_file()
    run.mkdir(parents=True, exist_ok=True)
    info = _read_json(run / TRIAL_INFO) or dict(name=point["name"], index=point["index"], params=params, attempts=[])
    t0 = time.time()
    info["attempts"].append(dict(started=t0, host=socket.gethostname(), pid=os.getpid(), threads=threads,
                                 resumed=resume))
    _write_json(run / TRIAL_INFO, info)

    if resume:
        cfg, out = config_from_args(attack_namespace({}, resume=run))
    else:
        cfg, out = config_from_args(attack_namespace(params, out=run))
    def on_iteration(rec: dict) -> None:
        m = dict(final=False, iteration=rec["iteration"], objective=rec["objective"], reward=rec["reward"],
                 best_reward=rec["best_reward"], max_moment_residual=rec["max_moment_residual"],
                 iteration_wall_s=rec["wall_s"])
        ckpt = tune.Checkpoint.from_directory(str(run)) if rec["checkpoint_saved"] else None
        tune.report({k: v for k, v in m.items() if v is not None and v == v}, checkpoint=ckpt)

    summary = run_attack(cfg, out, resume=resume, progress=False, evaluate=not params.get("no_evaluate", False),
                         log=lambda msg: print(msg, file=sys.stderr), on_iteration=on_iteration)
    t1 = time.time()
    import ipctk
    import torch

    from rbadv.runtime.threads import library_threads

    info["attempts"][-1].update(ended=t1, torch_threads=torch.get_num_threads(), ipctk_threads=ipctk.get_num_threads(),
                                libraries={path: n for _, n, path in library_threads()})
    info.update(finished=t1, wall_s=t1 - t0)
    _write_json(run / TRIAL_INFO, info)
    tune.report(_final_metrics(summary, info), checkpoint=tune.Checkpoint.from_directory(str(run)))
