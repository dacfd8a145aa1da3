"""The sweep's driver: Ray and Tune around the trials (:func:`run_sweep`), each finished trial's
run folder copied to ``OUT/runs/<trial>/``, the tables (``sweep.json``, ``sweep.csv``) and
figures; :func:`run_calls` for scripts (plain calls as trials)."""
from __future__ import annotations

import csv
import fcntl
import io
import json
import logging
import os
import re
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from rbadv.sweep.spec import FAILED, FINISHED, PENDING, SPEC_COPY, STATE, TRIAL_INFO, TUNE_NAME, _label, Spec
from rbadv.sweep.trial import (
    _read_json,
    _trial_name,
    _write_json,
    attack_trial,
    flipped_fraction,
    write_atomic,
)


_ACTIVE: dict = {}
"""the sweep this driver runs now (Tune restores its callbacks from a pickle: they look here)"""


# ----------------------------------------------------------------------------------- the driver
def init_ray(address: str | None = None) -> bool:
    """Start Ray here (one CPU per core this process may use; never joining a cluster that runs
    here) or connect to ``address``; True if this call did it (the caller then shuts it down).

    No job-level ``runtime_env`` for the thread variables: it makes every worker a fresh process
    (seconds more per trial start: docs/sweeps.md); each trial applies the thread policy itself,
    before torch loads, and threadpoolctl limits the numpy OpenBLAS a worker has already loaded."""
    os.environ.setdefault("RAY_AIR_NEW_OUTPUT", "0")  # with verbose=0: no boxes and tables on stdout
    os.environ.setdefault("TUNE_WARN_EXCESSIVE_EXPERIMENT_CHECKPOINT_SYNC_THRESHOLD_S", "0")
    import ray

    if ray.is_initialized():
        return False
    from rbadv.runtime.threads import available_cores

    kw = dict(log_to_driver=False, logging_level=logging.WARNING)
    if address:
        ray.init(address=address, **kw)
    else:
        ray.init(address="local", num_cpus=available_cores(), include_dashboard=False, **kw)  # never a cluster found here
    return True


def _quiet_tune() -> None:
    for name in ("ray.tune", "ray.train", "ray.air"):
        logging.getLogger(name).setLevel(logging.ERROR)


def _make_progress_callback():
    from ray import tune

    class SweepProgress(tune.Callback):
        """A progress line per finished or failed trial; collects it into the sweep folder."""

        def on_trial_complete(self, iteration, trials, trial, **info):
            _on_trial_end(trial, FINISHED, None)

        def on_trial_error(self, iteration, trials, trial, **info):
            _on_trial_end(trial, FAILED, _error_line(trial.get_error()))

        def on_trial_recover(self, iteration, trials, trial, **info):
            print(f"[sweep] {_trial_name(trial)}: failed ({_error_line(trial.get_error())}); retrying once",
                  file=sys.stderr, flush=True)

    return SweepProgress()


def _error_line(err) -> str:
    if err is None:
        return "unknown error"
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    pick = [ln for ln in lines if re.match(r"^[A-Za-z_.]*(Error|Exception)\b", ln)]
    return (pick[-1] if pick else lines[-1] if lines else repr(err))[:300]


def _on_trial_end(trial, status: str, error: str | None) -> None:
    out = _ACTIVE.get("out")
    if out is None:
        return
    try:
        point = trial.config["point"]
        if _collected(Path(out), point["name"]):
            # collected before an interruption that came before Tune saved the trial as ended: a
            # resume may report it again (or re-run it from an earlier checkpoint); the sweep's
            # record and run folder stay as they are, and it is not news
            return
        rec = collect_trial(Path(out), point, trial.checkpoint, status, error)
        rows = write_tables(Path(out))
        done = sum(r["status"] != PENDING for r in rows)
        if status == FINISHED:
            what = (f"objective {_g(rec.get('objective_start'))} -> best {_g(rec.get('objective_best'))}, "
                    f"{_g(rec.get('wall_s'), '.1f')} s")
        else:
            what = f"FAILED: {error}"
        print(f"[sweep] {done}/{len(rows)} {point['name']}: {what}", file=sys.stderr, flush=True)
    except Exception as e:  # noqa: BLE001 - a bookkeeping failure must not stop the sweep
        print(f"[sweep] warning: could not record {_trial_name(trial)}: {e!r}", file=sys.stderr, flush=True)


def _g(v, fmt: str = ".4g") -> str:
    return "-" if v is None else format(v, fmt)


def collect_trial(out: Path, point: dict, checkpoint, status: str, error: str | None) -> dict:
    """Copy a trial's last checkpoint (its run folder) to ``out/runs/<name>`` (via a partial folder,
    renamed) and write ``out/trials/<name>.json``; returns the table row. A finished trial
    already collected is left as it is; one reported finished whose checkpoint is not yet its
    final run folder (no summary) stays pending, for a resume to continue."""
    name = point["name"]
    dest = out / "runs" / name
    rec_path = out / "trials" / f"{name}.json"
    if not _collected(out, name):
        if checkpoint is not None:
            part = out / "runs" / f".{name}.partial"
            if part.exists():
                shutil.rmtree(part)
            part.parent.mkdir(parents=True, exist_ok=True)
            checkpoint.to_directory(str(part))
            if status == FINISHED and not _complete(part):
                # Tune records a trial's last result before the checkpoint reported with it is
                # registered: stopped in between, the trial is still running in Tune's state and a
                # resume continues it from this (earlier) checkpoint. Leave it pending.
                shutil.rmtree(part)
                return row(out, point)
            if dest.exists():
                shutil.rmtree(dest)
            os.replace(part, dest)
        elif status == FINISHED:
            return row(out, point)
        _write_json(rec_path, dict(name=name, index=point["index"], status=status, error=error,
                                   checkpoint=getattr(checkpoint, "path", None), recorded=time.time()))
    return row(out, point)


def _collected(out: Path, name: str) -> bool:
    """Whether trial ``name`` is recorded as finished in ``out`` with its run folder's summary."""
    rec = _read_json(out / "trials" / f"{name}.json")
    return bool(rec and rec.get("status") == FINISHED and (out / "runs" / name / "summary.json").is_file())


def _complete(run: Path) -> bool:
    """Whether a copied run folder is a finished attack's: its summary and a finished trial record."""
    return (run / "summary.json").is_file() and bool((_read_json(run / TRIAL_INFO) or {}).get("finished"))


def row(out: Path, point: dict) -> dict:
    """One table row: parameters, status, objectives, evaluation outcomes, wall time."""
    name = point["name"]
    rec = _read_json(out / "trials" / f"{name}.json") or {}
    run = out / "runs" / name
    s = _read_json(run / "summary.json") if rec.get("status") == FINISHED else None
    info = _read_json(run / TRIAL_INFO) or {}
    r = dict(name=name, index=point["index"], status=rec.get("status", PENDING), **point["varying"])
    ev = (s or {}).get("evaluation")
    best = (s or {}).get("best") or {}
    r.update(objective_start=(s or {}).get("initial_objective"), objective_best=best.get("objective"),
             objective_final=((s or {}).get("final") or {}).get("objective"),
             moment_residual_best=best.get("max_moment_residual"), rotation_deg_best=best.get("rotation_deg"),
             direction_deg_best=best.get("direction_deg"), flipped_fraction=flipped_fraction(ev),
             outcomes=(ev or {}).get("outcomes") if isinstance(ev, dict) else None,
             evaluation_error=ev.get("error") if isinstance(ev, dict) else None,
             wall_s=info.get("wall_s") if s else None, attempts=len(info.get("attempts", [])) or None,
             started=(info.get("attempts") or [{}])[0].get("started"), finished=info.get("finished") if s else None,
             host=(info.get("attempts") or [{}])[-1].get("host"), error=rec.get("error"),
             run=f"runs/{name}" if run.is_dir() else None, params=point["params"])
    return r


def write_tables(out: Path) -> list[dict]:
    """``sweep.json`` and ``sweep.csv`` (one row per point, in the spec's order)."""
    state = _read_json(out / STATE)
    rows = [row(out, p) for p in state["points"]]
    counts = {k: sum(r["status"] == k for r in rows) for k in (FINISHED, FAILED, PENDING)}
    _write_json(out / "sweep.json", dict(spec=state["spec"], out=str(out), storage=state["storage"],
                                         experiment=state["experiment"], varying=state["varying"],
                                         base=state["base"], total=len(rows), **counts, rows=rows,
                                         written=time.time()))
    cols = ["name", "index", "status", *state["varying"], "objective_start", "objective_best", "objective_final",
            "moment_residual_best", "flipped_fraction", "outcome_fem_adversarial", "outcomes", "wall_s", "attempts",
            "host", "error", "run"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        c = dict(r)
        oc = r.get("outcomes") or {}
        c["outcome_fem_adversarial"] = oc.get("fem_adversarial")
        c["outcomes"] = "; ".join(f"{k}={v}" for k, v in oc.items()) if oc else None
        w.writerow({k: ("" if c.get(k) is None else c.get(k)) for k in cols})
    write_atomic(out / "sweep.csv", buf.getvalue())
    return rows


def plot(out: Path) -> list[Path]:
    """``sweep_objective.png`` (objective vs iteration, per trial) and ``sweep_best_by_axis.png``
    (best objective per value of each varying key)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    state = _read_json(out / STATE)
    rows = [row(out, p) for p in state["points"]]
    done = [r for r in rows if r["status"] == FINISHED]
    paths = []
    fig, ax = plt.subplots(figsize=(7, 4))
    for r in done:
        h = [x for x in (_read_json(out / r["run"] / "history.json") or []) if x.get("kind") in ("gradient", "final")]
        if h:
            ax.plot([x["iteration"] for x in h], [x["objective"] for x in h], "o-", ms=3, label=r["name"])
    ax.set_xlabel("iteration")
    ax.set_ylabel("objective")
    ax.set_title(f"{len(done)}/{len(rows)} trials: objective per iteration")
    if 0 < len(done) <= 12:
        ax.legend(fontsize=6)
    fig.tight_layout()
    paths.append(_savefig(fig, out / "sweep_objective.png"))
    plt.close(fig)
    keys = state["varying"] or ["index"]
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys) + 0.6, 3.6), squeeze=False)
    for a, k in zip(axes[0], keys):
        vals = list(dict.fromkeys(json.dumps(r.get(k)) for r in rows))  # the spec's order
        for i, vs in enumerate(vals):
            ys = [r["objective_best"] for r in done if json.dumps(r.get(k)) == vs and r["objective_best"] is not None]
            a.plot([i] * len(ys), ys, "o", color="C0", alpha=0.6)
            if ys:
                a.plot([i - 0.2, i + 0.2], [max(ys)] * 2, "-", color="C3")
        a.set_xticks(range(len(vals)), [_label(json.loads(v)) for v in vals], rotation=30, fontsize=7)
        a.set_xlabel(k)
        a.set_ylabel("best objective")
    fig.suptitle("best objective per axis value (red: the best)")
    fig.tight_layout()
    paths.append(_savefig(fig, out / "sweep_best_by_axis.png"))
    plt.close(fig)
    return paths


def _savefig(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    write_atomic(path, buf.getvalue())
    return path


def _lock(out: Path):
    fh = open(out / ".sweep.lock", "w")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise RuntimeError(f"{out}: another rbadv sweep is running on this folder") from None
    return fh


@dataclass
class SweepResult:
    out: Path
    rows: list
    interrupted: bool

    @property
    def failed(self) -> int:
        return sum(r["status"] == FAILED for r in self.rows)


def run_sweep(spec: Spec | None, out: str | os.PathLike, *, resume: bool = False, address: str | None = None,
              max_concurrent: int | None = None, storage: str | None = None, retry_failed: bool = False,
              log=lambda msg: print(msg, file=sys.stderr, flush=True)) -> SweepResult:
    """Run (or with ``resume`` continue) a sweep in folder ``out``; see the module docstring.

    New: ``out`` must not exist (a sweep folder is never overwritten). Resume: ``out`` holds the
    sweep (its ``spec.toml`` is the spec); finished trials stay as they are, unfinished ones
    continue from their last checkpoint, failed ones are retried only with ``retry_failed``."""
    out = Path(out).resolve()
    if resume:
        state = _read_json(out / STATE)
        if state is None:
            raise ValueError(f"--resume: {out} has no {STATE} (not a sweep folder)")
        if spec is not None and [p["params"] for p in spec.points] != [p["params"] for p in state["points"]]:
            raise ValueError(f"--resume: {spec.path} differs from the sweep's own {out / SPEC_COPY}"
                             " (a resumed sweep keeps its points)")
        spec = Spec(path=out / SPEC_COPY, text=(out / SPEC_COPY).read_text(), base=state["base"], axes={},
                    random={}, settings=state["settings"], points=state["points"])
    elif out.exists():
        raise ValueError(f"--out: {out} exists (a sweep folder is never overwritten; continue it with --resume)")
    cpus = int(spec.settings.get("cpus_per_trial", 1))
    try:
        started_ray = init_ray(address)
    except ConnectionError as e:
        raise RuntimeError(f"--address: {e}") from None
    lock = None
    try:
        if not resume:
            out.mkdir(parents=True)
            write_atomic(out / SPEC_COPY, spec.text)
            exp_storage = storage or str(out)
            name = TUNE_NAME if storage is None else out.name
            state = dict(spec=str(spec.path.resolve()), storage=exp_storage, name=name,
                         experiment=f"{exp_storage.rstrip('/')}/{name}", varying=spec.varying, base=spec.base,
                         settings=spec.settings, points=spec.points, created=time.time())
            _write_json(out / STATE, state)
        lock = _lock(out)
        _quiet_tune()
        import ray
        from ray import tune

        _ACTIVE["out"] = str(out)
        trainable = tune.with_resources(attack_trial, {"cpu": cpus})
        t0 = time.time()
        if resume and tune.Tuner.can_restore(state["experiment"]):
            log(f"[sweep] resuming {out} ({len(spec.points)} trials)")
            tuner = tune.Tuner.restore(state["experiment"], trainable, resume_unfinished=True,
                                       resume_errored=retry_failed)
        else:  # new, or stopped before Tune saved anything: nothing ran, start it afresh
            mc = max_concurrent or spec.settings.get("max_concurrent")
            log(f"[sweep] {len(spec.points)} trials, {cpus} CPU each, on {ray.cluster_resources().get('CPU', 0):g}"
                f" CPUs -> {out}")
            tuner = tune.Tuner(
                trainable, param_space={"point": tune.grid_search(spec.points)},
                tune_config=tune.TuneConfig(max_concurrent_trials=mc, reuse_actors=True,
                                            trial_name_creator=_trial_name, trial_dirname_creator=_trial_name),
                run_config=tune.RunConfig(name=state["name"], storage_path=state["storage"], verbose=0,
                                          failure_config=tune.FailureConfig(max_failures=1),
                                          checkpoint_config=tune.CheckpointConfig(num_to_keep=1),
                                          callbacks=[_make_progress_callback()]))
        grid = tuner.fit()
        by_name = {p["name"]: p for p in spec.points}
        for res in grid:  # what the callbacks did not see (e.g. a trial that ended while the driver was away)
            point = by_name.get(((res.config or {}).get("point") or {}).get("name"))
            if point is None:
                continue
            rec = _read_json(out / "trials" / f"{point['name']}.json") or {}
            if rec.get("status") == FINISHED:
                continue
            if res.error is not None:
                collect_trial(out, point, res.checkpoint, FAILED, _error_line(res.error))
            elif (res.metrics or {}).get("final"):
                collect_trial(out, point, res.checkpoint, FINISHED, None)
        rows = write_tables(out)
        plot(out)
        pending = sum(r["status"] == PENDING for r in rows)
        log(f"[sweep] {sum(r['status'] == FINISHED for r in rows)} finished, "
            f"{sum(r['status'] == FAILED for r in rows)} failed, {pending} not run, in {time.time() - t0:.1f} s;"
            f" {out / 'sweep.json'}")
        return SweepResult(out, rows, interrupted=pending > 0)
    finally:
        _ACTIVE.pop("out", None)
        if started_ray:
            import ray

            ray.shutdown()
        if lock is not None:
            lock.close()


# ------------------------------------------------------------------------ plain calls (scripts)
def _call_trial(config: dict, fn=None) -> None:
    """A trial that calls ``fn(**kwargs)`` and reports its JSON-able result (run_calls)."""
    from ray import tune

    from rbadv.runtime.threads import apply_thread_policy, ray_task_cpus

    apply_thread_policy(ray_task_cpus() or 1)
    res = fn(**config["point"]["kwargs"])
    tune.report({"result_json": json.dumps(res, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))})


def run_calls(fn, calls: list[dict], *, storage: str | os.PathLike, names: list[str] | None = None,
              address: str | None = None, cpus_per_trial: int = 1, max_concurrent: int | None = None,
              log=lambda msg: print(msg, file=sys.stderr, flush=True)) -> list:
    """``[fn(**kw) for kw in calls]`` with each call one Ray Tune trial (the path ``rbadv sweep``
    takes: same Ray start, thread policy and failure rule); results in input order, JSON
    round-tripped; a call that failed twice gives ``{"failed": <error line>}``. ``fn`` travels
    by value when it lives in ``__main__`` (a script), so workers need only rbadv."""
    started = init_ray(address)
    _quiet_tune()
    from ray import tune

    try:
        names = names or [f"{i:03d}" for i in range(len(calls))]
        points = [dict(index=i, name=f"{i:03d}_{re.sub(r'[^A-Za-z0-9._=-]', '-', n)[:60]}", kwargs=kw)
                  for i, (n, kw) in enumerate(zip(names, calls))]
        t0 = time.time()
        grid = tune.Tuner(
            tune.with_resources(tune.with_parameters(_call_trial, fn=fn), {"cpu": cpus_per_trial}),
            param_space={"point": tune.grid_search(points)},
            tune_config=tune.TuneConfig(max_concurrent_trials=max_concurrent, reuse_actors=True,
                                        trial_name_creator=_trial_name, trial_dirname_creator=_trial_name),
            run_config=tune.RunConfig(name=f"calls-{time.strftime('%Y%m%d-%H%M%S')}", storage_path=str(storage),
                                      verbose=0, failure_config=tune.FailureConfig(max_failures=1))).fit()
        results: list = [None] * len(calls)
        for res in grid:
            i = res.config["point"]["index"]
            if res.error is not None:
                results[i] = dict(failed=_error_line(res.error))
            else:
                results[i] = json.loads(res.metrics["result_json"])
        log(f"[ray] {len(calls)} calls in {time.time() - t0:.1f} s")
        return results
    finally:
        if started:
            import ray

            ray.shutdown()
