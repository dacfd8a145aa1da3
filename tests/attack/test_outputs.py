"""Nothing lost (issue 18, item 3): atomic writes, run folders that are never overwritten (unique
defaults, ``--force`` moves an earlier run aside), and ``attack --resume`` from any interruption
with the retry state and a check of the scene file. Real runs on the tiny scene of test_gym_env
and rigid-only evaluations; files written and read back."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from rbadv.attack.run import MAX_RETRIES, run_attack

from rbadv.attack.config import AttackConfig
from rbadv.cli.main import main as cli
from rbadv.recording.atomic import atomic_open, leftover_temporaries, write_json
from rbadv.field.material_field import MaterialField, load_material
from rbadv.runtime.run_folder import MARKER, RunFolderError, claim, release, unique_folder
from tinyscene import write_tiny_scene

REPO = Path(__file__).resolve().parents[2]


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path):
    """An exception while writing leaves the old file as it was and no temporary file; a finished
    write replaces it whole; MaterialField.save writes under exactly its name, read back equal."""
    path = tmp_path / "evaluation.json"
    write_json(path, {"run": 1})
    with pytest.raises(RuntimeError):
        with atomic_open(path, "w") as fh:
            fh.write('{"run": 2, "half')
            raise RuntimeError("killed while writing")
    assert json.loads(path.read_text()) == {"run": 1} and not leftover_temporaries(tmp_path)
    write_json(path, {"run": 2})
    assert json.loads(path.read_text()) == {"run": 2}
    field = MaterialField.uniform(4, 1e9, 0.3, 1000.0)
    field.save(tmp_path / "field.npz")
    field.rho = field.rho * 2
    field.save(tmp_path / "field.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["evaluation.json", "field.npz"]
    np.testing.assert_array_equal(load_material(tmp_path / "field.npz")[0].rho, 2000.0)


def test_default_folders_are_unique_and_folders_are_claimed_once(tmp_path):
    """Two runs started in the same second get distinct folders (``-2``); an --out that holds a
    run is refused, moved aside by force (content intact); a folder of other files is refused
    even with force."""
    base = tmp_path / "logs" / "attack-ball-small-20260101-120000"
    a, b = unique_folder(base), unique_folder(base)
    assert a == base and b == base.with_name(base.name + "-2") and (b / MARKER).is_file()
    (a / "summary.json").write_text('{"old": true}')
    release(a)
    with pytest.raises(RunFolderError, match=r"holds an earlier 'rbadv' run.*--force"):
        claim(a, base, command="evaluate")
    new = claim(a, base, command="evaluate", force=True)
    assert new == a and sorted(p.name for p in a.iterdir()) == [MARKER]
    aside = [p for p in a.parent.iterdir() if p.name.startswith(a.name + ".old-")]
    assert len(aside) == 1 and json.loads((aside[0] / "summary.json").read_text()) == {"old": True}
    other = tmp_path / "photos"
    other.mkdir()
    (other / "cat.jpg").write_bytes(b"\xff\xd8")
    with pytest.raises(RunFolderError, match="not an rbadv run"):
        claim(other, base, command="simulate", force=True)
    assert (other / "cat.jpg").read_bytes() == b"\xff\xd8"


def test_evaluate_refuses_an_earlier_run_and_force_moves_it_aside(tmp_path, capfd):
    """``rbadv evaluate --out DIR`` twice: the second is refused on one line (exit code 2) with the
    first run's files untouched; with --force the first run is moved to DIR.old-<time> and a new one
    written; the evaluation JSON records each run's energy check."""
    out = tmp_path / "ev"
    args = ["evaluate", "ball", "--size", "small", "--skip-fem", "--no-calibration", "--no-logs", "--duration",
            "0.05", "--out", str(out)]
    assert cli(args) == 0
    first = (out / "evaluation.json").read_bytes()
    capfd.readouterr()
    assert cli(args) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds an earlier 'evaluate' run" in err[0] and "--force" in err[0]
    assert (out / "evaluation.json").read_bytes() == first
    assert cli(args + ["--force"]) == 0
    aside = sorted(tmp_path.glob("ev.old-*"))
    assert len(aside) == 1 and (aside[0] / "evaluation.json").read_bytes() == first
    rep = json.loads((out / "evaluation.json").read_text())
    assert set(rep["runs"]["mujoco_reference"]) >= {"energy_gain", "energy_gain_run", "physical"}
    with np.load(out / "trajectories.npz") as z:
        assert z["mujoco_reference/energy_J"].shape == (rep["num_samples"],)
    assert not leftover_temporaries(out)


def _gradients(history):
    return [h for h in history if h["kind"] == "gradient"]


def test_checkpoint_holds_history_and_retry_state_and_resume_checks_the_scene(tmp_path, capfd):
    """The checkpoint alone holds everything a resume needs (history, Adam, the halve-the-step
    retry state), in one file; a resume refuses a scene file changed since the run began (one
    line) unless --allow-changed-scene; after such a resume into a scene whose simulations all
    fail, the restored retry state halves the step MAX_RETRIES times before giving up (a run
    without it would give up at the first failure), and the failures are in history.json."""
    scene_file = Path(write_tiny_scene(tmp_path))
    out = tmp_path / "run"
    run_attack(AttackConfig(scene=str(scene_file), iterations=2, lr=0.2, checkpoint_every=1), out, progress=False,
               evaluate=False)
    release(out)
    cfg = json.loads((out / "config.json").read_text())
    assert len(cfg["scene_sha256"]) == 64
    with np.load(out / "checkpoint.npz") as z:
        assert json.loads(str(z["history_json"])) == _gradients(json.loads((out / "history.json").read_text()))
        assert bool(z["has_retry_state"]) and int(z["failures"]) == 0
        np.testing.assert_array_equal(z["x"], np.clip(z["x_good"] + z["last_step"], -1, 1))
    scene_file.write_text(scene_file.read_text().replace("newton_tol = 1e-8", "newton_tol = 1e-8\nmax_newton_iterations = 1"))
    capfd.readouterr()
    assert cli(["attack", "--resume", str(out), "--iterations", "3", "--no-evaluate"]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "changed since the run" in err[0] and "--allow-changed-scene" in err[0], err
    release(out)
    rc = cli(["attack", "--resume", str(out), "--iterations", "3", "--no-evaluate", "--allow-changed-scene"])
    err = capfd.readouterr()
    assert rc == 1 and "rbadv: simulation failed" in err.err and err.out.count("retrying with half the step") == MAX_RETRIES
    hist = json.loads((out / "history.json").read_text())
    failed = [h for h in hist if h["kind"] == "failed"]
    assert len(failed) == MAX_RETRIES + 1 and {h["iteration"] for h in failed} == {2}
    assert json.loads((out / "config.json").read_text())["scene_changes"][0]["at_iteration"] == 2
    release(out)


def test_resume_after_a_kill_before_the_first_checkpoint_starts_over(tiny_scene, tmp_path, capfd):
    """An attack killed (SIGKILL) after its start but before its first checkpoint: --resume says it
    starts over and ends exactly like an uninterrupted run."""
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.Popen([sys.executable, "-m", "rbadv.cli", "attack", tiny_scene, "--iterations", "1", "--lr", "0.2",
                          "--checkpoint-every", "2", "--no-evaluate", "--out", str(out)], env=env,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while not (out / "config.json").exists() and time.time() - t0 < 120 and p.poll() is None:
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert (out / "config.json").is_file() and not (out / "checkpoint.npz").exists()
    capfd.readouterr()
    assert cli(["attack", "--resume", str(out), "--no-evaluate"]) == 0
    assert "starting over from iteration 0" in capfd.readouterr().out
    full = tmp_path / "full"
    run_attack(AttackConfig(scene=tiny_scene, iterations=1, lr=0.2, checkpoint_every=2), full, progress=False,
               evaluate=False)
    a = _gradients(json.loads((out / "history.json").read_text()))
    b = _gradients(json.loads((full / "history.json").read_text()))
    assert [h["reward"] for h in a] == [h["reward"] for h in b]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["resumed"] == {"from_iteration": 0, "started_over": True}
    release(out)
    release(full)
