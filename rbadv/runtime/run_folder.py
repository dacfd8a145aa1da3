"""Run folders: where ``attack``, ``evaluate`` and ``simulate`` write, without losing a user's data.

A command writes into one folder per run. It never writes into a folder that holds another run:

- no ``--out``: a new folder ``logs/<kind>-<...>-<YYYYmmdd-HHMMSS>`` is created with ``os.mkdir``
  (atomic), and when that name is taken (two runs started in the same second) ``-2``, ``-3``, ...
  is appended until a name is free (:func:`unique_folder`);
- ``--out DIR``: DIR must be new or empty. A DIR that holds an earlier rbadv run (its marker
  :data:`MARKER`, or one of :data:`RUN_FILES` for runs made before the marker existed) is refused
  unless ``--force``, which renames it to a unique sibling ``DIR.old-<time>[-N]`` first (nothing is
  deleted); a DIR that holds anything else is refused even with ``--force``;
- ``attack --resume DIR`` continues the run in DIR (checked by ``rbadv.attack.run``).

The claimed folder gets :data:`MARKER` (created with ``O_EXCL``, so two processes cannot claim
one folder) and is locked (``fcntl.flock``) for the life of the process: a second process given
the same folder is refused while the first runs.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import sys
import time
from pathlib import Path

MARKER = ".rbadv-run.json"
WRAPPER_FILES = ("trial.json",)
"""files a wrapper of a run (``rbadv sweep``'s trial record) puts into its folder before the run
claims it: a folder holding only these counts as empty"""
"""the file that marks a folder as an rbadv run: command, start time, process, arguments"""
RUN_FILES = ("config.json", "checkpoint.npz", "history.json", "summary.json", "evaluation.json",
             "trajectories.npz", "report.json", "trajectory.npz", "best_field.npz")
"""files that mark a folder as holding an earlier rbadv run (also any ``*.rrd`` / ``*.mcap``)"""

_LOCKS: dict[str, int] = {}
_CLAIMED: dict[str, bool] = {}
"""folders claimed by this process -> whether the claim created them"""


class RunFolderError(ValueError):
    """An output folder cannot be used (it holds another run, or other files): a user's choice
    to revisit, reported on one line by the command line."""


def timestamp() -> str:
    """Local time to the second, as used in default folder names: ``YYYYmmdd-HHMMSS``."""
    return time.strftime("%Y%m%d-%H%M%S")


def run_files(folder: str | os.PathLike) -> list[str]:
    """Names in ``folder`` that mark an rbadv run (sorted; empty if none or no folder)."""
    p = Path(folder)
    if not p.is_dir():
        return []
    names = {q.name for q in p.iterdir()}
    marks = [n for n in names if n == MARKER or n in RUN_FILES or n.endswith((".rrd", ".mcap"))]
    return sorted(marks)


def read_marker(folder: str | os.PathLike) -> dict | None:
    """The folder's :data:`MARKER` contents, or None."""
    try:
        return json.loads((Path(folder) / MARKER).read_text())
    except (OSError, ValueError):
        return None


def _sibling(folder: Path, stamp: str) -> Path:
    base = folder.with_name(f"{folder.name}.old-{stamp}")
    k = 1
    cand = base
    while cand.exists():
        k += 1
        cand = base.with_name(f"{base.name}-{k}")
    return cand


def move_aside(folder: str | os.PathLike) -> Path:
    """Rename ``folder`` (an earlier run) to a new sibling name ``NAME.old-<time>[-N]``; returns it."""
    src = Path(folder)
    for _ in range(100):
        dst = _sibling(src, timestamp())
        try:
            os.rename(src, dst)  # fails (ENOTEMPTY) rather than replace a sibling that just appeared
            return dst
        except OSError as exc:
            if dst.exists():
                continue
            raise RunFolderError(f"--force: cannot move {src} aside to {dst}: {exc.strerror}") from None
    raise RunFolderError(f"--force: no free name beside {src}")  # pragma: no cover


def _mark(folder: Path, command: str) -> None:
    """Create the marker exclusively (FileExistsError if another process claimed the folder)."""
    info = dict(command=command, created=_dt.datetime.now().isoformat(timespec="seconds"), pid=os.getpid(),
                argv=list(sys.argv))
    fd = os.open(folder / MARKER, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    with os.fdopen(fd, "w") as fh:
        fh.write(json.dumps(info, indent=1))
        fh.flush()
        os.fsync(fh.fileno())


def lock(folder: str | os.PathLike, *, what: str = "--out") -> None:
    """Hold an exclusive lock on ``folder``'s marker for the rest of the process (RunFolderError
    if another process holds it: it is writing there now)."""
    import fcntl

    p = Path(folder).resolve()
    key = str(p)
    if key in _LOCKS:
        return
    marker = p / MARKER
    if not marker.exists():  # an earlier run without a marker (resumed): mark it now
        try:
            _mark(p, "resumed")
        except FileExistsError:
            pass
    fd = os.open(marker, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise RunFolderError(f"{what}: {folder}: another rbadv process is writing into this folder now"
                             " (allowed: a folder no other run is using)") from None
    _LOCKS[key] = fd


def release(folder: str | os.PathLike) -> None:
    """Drop the lock taken by :func:`lock` (tests; a process's locks end with it anyway)."""
    fd = _LOCKS.pop(str(Path(folder).resolve()), None)
    if fd is not None:
        os.close(fd)


def abandon_unused() -> list[Path]:
    """Undo this process's claims on folders it never wrote into (only the marker in them): the
    marker goes, and the folder too when the claim made it. Called when a command stops on an
    error before writing anything, so that the same ``--out`` can be used again. Returns them."""
    undone = []
    for key, created in list(_CLAIMED.items()):
        p = Path(key)
        try:
            names = [q.name for q in p.iterdir()]
        except OSError:
            _CLAIMED.pop(key, None)
            continue
        if names == [MARKER]:
            release(p)
            (p / MARKER).unlink(missing_ok=True)
            if created:
                try:
                    p.rmdir()
                except OSError:
                    pass
            undone.append(p)
        _CLAIMED.pop(key, None)
    return undone


def unique_folder(base: str | os.PathLike, *, command: str = "rbadv") -> Path:
    """Create and claim a new folder ``base``, or ``base-2``, ``base-3``, ... when taken."""
    base = Path(base)
    base.parent.mkdir(parents=True, exist_ok=True)
    for k in range(1, 10_000):
        cand = base if k == 1 else base.with_name(f"{base.name}-{k}")
        try:
            os.mkdir(cand)
        except FileExistsError:
            continue
        _mark(cand, command)
        lock(cand)
        _CLAIMED[str(cand.resolve())] = True
        return cand
    raise RunFolderError(f"{base}: no free folder name")  # pragma: no cover


def claim(out: str | os.PathLike | None, default: str | os.PathLike, *, command: str, force: bool = False,
          option: str = "--out", log=None) -> Path:
    """The folder a new run writes into (created, marked and locked; see the module docstring).

    out: the user's ``--out`` (None: :func:`unique_folder` of ``default``); force: move an earlier
    run in ``out`` aside first. RunFolderError (one line: the folder, what is in it, what is
    allowed) if ``out`` cannot be used. ``log(msg)`` hears about a folder moved aside."""
    if out is None:
        return unique_folder(default, command=command)
    p = Path(out)
    allowed = "allowed: a new or empty folder, or --force to move an earlier run aside"
    if p.exists() and not p.is_dir():
        raise RunFolderError(f"{option}: {p}: is a file, not a folder ({allowed})")
    if p.is_dir() and any(q.name not in WRAPPER_FILES for q in p.iterdir()):
        marks = run_files(p)
        if not marks:
            first = sorted(q.name for q in p.iterdir())[:3]
            raise RunFolderError(f"{option}: {p}: holds files that are not an rbadv run ({', '.join(first)}, ...)"
                                 " (allowed: a new or empty folder; --force moves only earlier rbadv runs aside)")
        if not force:
            m = read_marker(p) or {}
            what = f"an earlier '{m['command']}' run" if m.get("command") else "an earlier run"
            raise RunFolderError(f"{option}: {p}: holds {what} ({', '.join(marks[:4])}) ({allowed}"
                                 + ("; --resume continues it)" if command == "attack" else ")"))
        if (p / MARKER).exists():  # refuse while another process writes there
            lock(p, what=option)
            release(p)
        moved = move_aside(p)
        if log is not None:
            log(f"{option}: moved the earlier run in {p} aside to {moved}")
    created = not p.exists()
    p.mkdir(parents=True, exist_ok=True)
    try:
        _mark(p, command)
    except FileExistsError:
        raise RunFolderError(f"{option}: {p}: another rbadv process has just claimed this folder"
                             " (allowed: a folder no other run is using)") from None
    lock(p, what=option)
    _CLAIMED[str(p.resolve())] = created
    return p
