"""One line for a user's mistake (issue 18, item 4): ``rbadv: <file>: <key>: <what> (allowed: ...)``,
exit code 2, no traceback (``--debug`` shows it); a bug keeps its traceback."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from rbadv.cli.main import input_error_line, main
from tinyscene import write_tiny_scene

REPO = Path(__file__).resolve().parents[2]


def _cli(*args, cwd):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "rbadv.cli", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=300)


def _one_line(r) -> str:
    lines = [x for x in r.stderr.strip().splitlines() if not x.startswith("pybullet build time")]
    assert r.returncode == 2, r.stderr
    assert len(lines) == 1 and lines[0].startswith("rbadv: ") and "Traceback" not in r.stderr, r.stderr
    return lines[0]


def test_scene_with_a_missing_key_says_missing(tmp_path, capfd):
    """``rbadv simulate`` on a scene whose outcome lacks its body: one line naming the file and
    ``outcome.body: missing`` (not a traceback ending in 'None is not a string': docs/reliability.md
    §3); with --debug the SceneError itself, traceback and all."""
    from rbadv.scene.schema import SceneError

    scene = Path(write_tiny_scene(tmp_path))
    scene.write_text(scene.read_text().replace('rule = "direction"\nbody = "ball"', 'rule = "direction"'))
    assert main(["simulate", str(scene), "--out", str(tmp_path / "out")]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert err == [f"rbadv: {scene}: outcome.body: missing (allowed: a string)"]
    assert not (tmp_path / "out").exists()  # the claimed folder was given back
    try:
        main(["simulate", str(scene), "--debug"])
    except SceneError as exc:
        assert "outcome.body: missing" in str(exc) and exc.__traceback__ is not None
    else:
        raise AssertionError("--debug did not raise")


def test_the_console_command_prints_one_line(tmp_path):
    """The same through a real process (``python -m rbadv.cli``): stderr is the one line, exit 2."""
    r = _cli("attack", str(tmp_path / "none.toml"), cwd=tmp_path)
    assert _one_line(r) == f"rbadv: {tmp_path / 'none.toml'}: no such scene file"


def test_wrong_material_file_types_are_one_line(tmp_path, capfd):
    """``rbadv evaluate --material`` with a .npy array, a text file or a missing file: one line
    naming the file and what is allowed (the .npy raised an uncaught TypeError before)."""
    np.save(tmp_path / "field.npy", np.zeros(5))
    (tmp_path / "notes.npz").write_text("not an archive")
    for name, what in (("field.npy", "a single array"), ("notes.npz", "not a NumPy .npz archive"),
                       ("missing.npz", "is neither a material name nor an existing file")):
        rc = main(["evaluate", "ball", "--size", "small", "--skip-fem", "--no-calibration", "--no-logs",
                   "--material", str(tmp_path / name), "--out", str(tmp_path / f"ev-{name}")])
        err = [x for x in capfd.readouterr().err.strip().splitlines() if x.startswith("rbadv")]
        assert rc == 2 and len(err) == 1 and what in err[0], err
        assert not (tmp_path / f"ev-{name}").exists()


def test_bad_option_values_and_folders_are_one_line(tmp_path, capfd):
    """A bad --duration, a bad --inversion-barrier and an --out that is a file: one line each, exit code 2."""
    (tmp_path / "taken").write_text("x")
    for args, what in ((["--duration", "-1"], "--duration: -1.0 s (allowed:"),
                       (["--inversion-barrier", "1.5"], "--inversion-barrier: 1.5 (allowed: a det F threshold in [0, 1)"),
                       (["--inversion-barrier-stiffness", "-1"], "--inversion-barrier-stiffness: -1.0 (allowed:"),
                       (["--out", str(tmp_path / "taken")], "is a file, not a folder")):
        rc = main(["evaluate", "ball", "--size", "small", "--skip-fem", *args])
        err = capfd.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and what in err[0], err


def test_bugs_keep_their_traceback():
    """Only input errors become one line: a ValueError raised inside numpy (a bug of ours upstream),
    a TypeError or a KeyError is not caught; a ValueError raised by rbadv's own checks is."""
    def raised(f):
        try:
            f()
        except Exception as exc:  # noqa: BLE001
            return exc
        raise AssertionError("did not raise")

    assert input_error_line(raised(lambda: np.zeros(3).reshape(2))) is None
    assert input_error_line(raised(lambda: {}["x"])) is None
    assert input_error_line(raised(lambda: len(None))) is None
    from rbadv.runtime.errors import SimulationError, check_finite

    line, code = input_error_line(raised(lambda: check_finite("material.E", [np.nan])))
    assert code == 2 and line == "material.E: contains NaN or Inf (allowed: finite values)"
    assert input_error_line(SimulationError("step 3: Newton did not converge"))[1] == 1
