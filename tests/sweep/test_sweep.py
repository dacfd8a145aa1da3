"""rbadv sweep (rbadv.sweep): grids of attacks as Ray Tune trials on a real local Ray.

One Ray runtime (2 CPUs) is shared by the module's tests. Trials attack the tiny test scene of
test_gym_env (80 tets, 5 construct steps, 2 iterations, no evaluation). Checked: a 4-trial sweep
writes the table (4 rows) and each trial's run folder, the same as ``run_attack`` writes, on one
thread per trial; a sweep interrupted (SIGINT, as Ctrl-C) after its first finished trial resumes
without re-running it, and a trial that fails is retried once, then recorded with its error while
the others finish (one test: each Tune run starts fresh worker processes, the dearest part);
spec errors are one line with exit code 2.
"""
from __future__ import annotations

import csv
import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from rbadv.cli.main import main as cli
from rbadv.sweep import SpecError, load_spec
from tinyscene import FILES

ray = pytest.importorskip("ray")


@pytest.fixture(scope="module")
def ray_local():
    from rbadv.sweep import init_ray

    started = init_ray(None)
    yield
    if started:
        ray.shutdown()


def _spec(folder: Path, scene: str, axes: str, name: str = "spec.toml") -> Path:
    p = folder / name
    p.write_text(f'[base]\nscene = "{scene}"\niterations = 2\nlr = 0.2\ncheckpoint_every = 1\n'
                 f'no_evaluate = true\n[axes]\n{axes}\n')
    return p


def _csv(out: Path) -> list[dict]:
    with open(out / "sweep.csv") as fh:
        return list(csv.DictReader(fh))


def test_four_trial_sweep_writes_the_table_and_run_folders(ray_local, tiny_scene, tmp_path):
    """4 trials (seeds 0-3) through ``rbadv sweep``: exit 0, 4 finished rows, every attack file
    in each run folder, objectives that rose, PNGs; trial 0's history equals a direct
    ``run_attack`` of the same options; the folder is not overwritten without --resume."""
    from rbadv.attack.run import run_attack
    from rbadv.attack.config import AttackConfig

    spec = _spec(tmp_path, tiny_scene, "seed = [0, 1, 2, 3]")
    out = tmp_path / "sweep"
    assert cli(["sweep", str(spec), "--out", str(out)]) == 0
    rows = _csv(out)
    assert [r["status"] for r in rows] == ["finished"] * 4
    assert [r["seed"] for r in rows] == ["0", "1", "2", "3"]
    data = json.loads((out / "sweep.json").read_text())
    assert data["total"] == 4 and data["finished"] == 4 and len(data["rows"]) == 4
    for r in data["rows"]:
        run = out / r["run"]
        for f in FILES:
            assert (run / f).is_file(), (r["name"], f)
        assert r["objective_best"] > r["objective_start"] and r["moment_residual_best"] < 1e-12
        assert r["wall_s"] > 0 and r["attempts"] == 1
        assert json.loads((run / "config.json").read_text())["seed"] == r["params"]["seed"]
        att = json.loads((run / "trial.json").read_text())["attempts"][-1]  # one thread per trial, everywhere
        assert att["threads"] == 1 and att["torch_threads"] == 1 and att["ipctk_threads"] == 1, att
        assert any("libopenblasp" in lib for lib in att["libraries"]) and set(att["libraries"].values()) == {1}, att
    for png in ("sweep_objective.png", "sweep_best_by_axis.png"):
        assert (out / png).stat().st_size > 1000
    direct = tmp_path / "direct"
    run_attack(AttackConfig(scene=tiny_scene, iterations=2, lr=0.2, checkpoint_every=1, seed=0), direct,
               progress=False, evaluate=False)
    h_direct = json.loads((direct / "history.json").read_text())
    h_trial = json.loads((out / data["rows"][0]["run"] / "history.json").read_text())
    assert [h["kind"] for h in h_trial] == [h["kind"] for h in h_direct]
    for a, b in zip(h_trial, h_direct):
        assert a["reward"] == pytest.approx(b["reward"], rel=1e-9)
    before = (out / "sweep.json").read_text()
    assert cli(["sweep", str(spec), "--out", str(out)]) == 2  # refuses an existing folder
    assert (out / "sweep.json").read_text() == before


def test_interrupted_sweep_resumes_and_a_failing_trial_is_recorded(ray_local, tiny_scene, tmp_path, capsys):
    """Three trials: two start from saved random fields, the third from a file that is not a
    readable .npz (the driver only checks that it exists, so it fails in its worker). SIGINT once
    the first trial is recorded: the sweep stops with rows pending (exit code 130). ``--resume``
    runs the rest without re-running the finished trial (its run folder, start time included, is
    untouched); the bad trial is retried once, then recorded as failed with its error line while
    the other finishes (exit code 1)."""
    from rbadv.attack.run import make_problem
    from rbadv.attack.config import AttackConfig
    from rbadv.field.material_field import MaterialField

    env = make_problem(AttackConfig(scene=tiny_scene))
    fields = []
    for i in (1, 2):
        fields.append(tmp_path / f"random{i}.npz")
        MaterialField.random(env.num_tets, env.bounds, seed=i).save(fields[-1], env.bounds)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz file")
    spec = _spec(tmp_path, tiny_scene, f'init_field = ["{fields[0]}", "{fields[1]}", "{bad}"]')
    out = tmp_path / "sweep"

    def interrupt_after_first():
        while not (out / "trials").is_dir() or not any((out / "trials").glob("*.json")):
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)  # as Ctrl-C: Tune saves its state and stops the trials

    watcher = threading.Thread(target=interrupt_after_first, daemon=True)
    watcher.start()
    assert cli(["sweep", str(spec), "--out", str(out)]) == 130
    watcher.join(timeout=30)
    first = json.loads((out / "sweep.json").read_text())["rows"]
    done = [r for r in first if r["status"] != "pending"]
    assert 1 <= len(done) < 3 and any(r["status"] == "pending" for r in first)
    kept = {r["name"]: (out / "trials" / f"{r['name']}.json").read_text() for r in done}
    runs = {r["name"]: (out / r["run"] / "trial.json").read_text() for r in done if r["status"] == "finished"}
    mtimes = {n: (out / "runs" / n / "summary.json").stat().st_mtime_ns for n in runs}
    first_err = capsys.readouterr().err

    assert cli(["sweep", "--resume", str(out)]) == 1
    err = capsys.readouterr().err
    rows = {r["init_field"]: r for r in json.loads((out / "sweep.json").read_text())["rows"]}
    assert [rows[str(f)]["status"] for f in fields] == ["finished", "finished"]
    for name, text in kept.items():  # not re-run
        assert (out / "trials" / f"{name}.json").read_text() == text
        assert f" {name}: " not in err
    for name, text in runs.items():
        assert (out / "runs" / name / "trial.json").read_text() == text
        assert (out / "runs" / name / "summary.json").stat().st_mtime_ns == mtimes[name]
    failed = rows[str(bad)]
    assert failed["status"] == "failed" and failed["error"] and "\n" not in failed["error"]
    both = first_err + err
    assert both.count(f"[sweep] {failed['name']}: failed (") == 1 and "retrying once" in both  # one retry
    assert both.count(f"{failed['name']}: FAILED: ") == 1  # then recorded, once
    assert len(_csv(out)) == 3


def test_a_trial_reported_finished_before_its_final_checkpoint_stays_pending(tmp_path):
    """Tune records a trial's final result before it registers the checkpoint reported with it;
    interrupted in between, the trial's checkpoint is an earlier one (no summary). Collected as
    finished, that folder would be a finished row without results: it stays pending instead, and
    the complete checkpoint is collected as finished."""
    from ray import tune

    from rbadv.sweep.driver import FINISHED, PENDING, collect_trial

    point = dict(name="000_x=1", index=0, params={}, varying={"x": 1})
    early = tmp_path / "early"
    early.mkdir()
    (early / "trial.json").write_text(json.dumps(dict(name=point["name"], attempts=[dict(started=1.0)])))
    out = tmp_path / "sweep"
    r = collect_trial(out, point, tune.Checkpoint.from_directory(str(early)), FINISHED, None)
    assert r["status"] == PENDING and r["run"] is None
    assert not (out / "trials" / f"{point['name']}.json").exists()
    assert not list((out / "runs").iterdir())  # no partial folder left behind

    (early / "summary.json").write_text(json.dumps(dict(initial_objective=1.0, best=dict(objective=2.0))))
    (early / "trial.json").write_text(json.dumps(dict(name=point["name"], attempts=[dict(started=1.0)],
                                                      finished=3.0, wall_s=2.0)))
    r = collect_trial(out, point, tune.Checkpoint.from_directory(str(early)), FINISHED, None)
    assert r["status"] == FINISHED and r["objective_best"] == 2.0 and r["run"] == f"runs/{point['name']}"


@pytest.mark.parametrize("body, key, allowed", [
    ('[base]\nscene = "star"\nlearning_rate = 0.1', "base.learning_rate", "iterations"),
    ('[base]\nscene = "star"\niterations = "two"', "base.iterations", "an integer"),
    ('[base]\nscene = "star"\n[axes]\nsize = ["small", "huge"]', "axes.size", "full, small"),
    ('[base]\nscene = "star"\nout = "x"', "base.out", "iterations"),
    ('[base]\nscene = "star"\n[axes]\nlr = [0.1, -1.0]', "axes.lr", "a finite number > 0"),
    ('[base]\nscene = "star"\n[axes]\nseed = 3', "axes.seed", "a non-empty list"),
    ('[base]\nscene = "nosuchscene"', "base.scene", ".toml path"),
    ('[base]\nsize = "small"', "scene", "in [base] or [axes]"),
    ('[grid]\nseed = [1]', "grid", "[base]"),
    ('[base]\nscene = "star"\n[random]\nsamples = 2\nlr = {normal = [0, 1]}', "random.lr", "loguniform"),
])
def test_spec_errors_are_one_line_with_exit_code_2(tmp_path, capsys, body, key, allowed):
    p = tmp_path / "bad.toml"
    p.write_text(body + "\n")
    with pytest.raises(SpecError) as e:
        load_spec(p)
    assert e.value.key == key and allowed in e.value.allowed
    assert cli(["sweep", str(p), "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"rbadv: {p}: {key}: ") and "(allowed: " in err and "\n" not in err
    assert not (tmp_path / "never").exists()


def test_random_samples_are_seeded_and_crossed_with_the_grid(tmp_path):
    p = tmp_path / "r.toml"
    p.write_text('[base]\nscene = "star"\nsize = "small"\n[axes]\nseed = [0, 1]\n'
                 '[random]\nsamples = 3\nrng_seed = 7\nlr = {loguniform = [0.01, 0.1]}\n'
                 'init_noise = {uniform = [0.1, 0.9]}\n')
    a, b = load_spec(p), load_spec(p)
    assert len(a.points) == 6 and [x["params"] for x in a.points] == [x["params"] for x in b.points]
    assert all(0.01 <= x["params"]["lr"] <= 0.1 and 0.1 <= x["params"]["init_noise"] <= 0.9 for x in a.points)
    assert len({x["params"]["lr"] for x in a.points}) == 3 and a.varying == ["seed", "lr", "init_noise"]
    assert len({x["name"] for x in a.points}) == 6


@pytest.mark.slow
def test_tradeoff_grid_gives_the_same_json_through_ray(tmp_path):
    """scripts/bench_tradeoff.py on a tiny grid (drop, bdf_order, 200 tets), sequentially and with
    --ray, both on one thread: the same tradeoff.json bit for bit but for wall times (minutes:
    marked slow)."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=str(root), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    base = [sys.executable, "scripts/bench_tradeoff.py", "--cases", "drop", "--knobs", "bdf_order", "--tets", "200"]
    for name, extra in (("seq", []), ("ray", ["--ray"])):
        subprocess.run(base + ["--out", str(tmp_path / name)] + extra, cwd=root, env=env, check=True,
                       capture_output=True)
    r = subprocess.run([sys.executable, "scripts/compare_tradeoff_json.py", str(tmp_path / "seq" / "tradeoff.json"),
                        str(tmp_path / "ray" / "tradeoff.json")], cwd=root, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-2000:]
