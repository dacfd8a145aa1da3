"""Write a log under a temporary name and rename it once complete.

A writer streams into ``NAME.partial.EXT`` next to the final ``NAME.EXT`` (same folder, so
the rename is atomic on POSIX) and ``os.replace``-s it at the end. While a run is going,
the partial file is readable as far as the writer last flushed:

- ``.rrd``: rerun's file sink writes whole frames; a file cut after a ``flush()`` reads back
  through ``RrdReader(...).stream()`` (it warns that the footer is missing), but
  ``RrdReader`` refuses the whole file when it ends inside a frame (rerun-sdk 0.41.0).
- ``.mcap``: ``mcap.writer.Writer.flush()`` closes the open chunk; a file without its
  summary/footer fails ``make_reader`` (seeking reader) but ``mcap.stream_reader`` reads every
  complete record and then raises ``EndOfFile``; ``rbadv.recording.replay.read_mcap`` falls back
  to that and returns the complete prefix.

If the run raises, the writer closes the partial file cleanly where the format allows, leaves
it as ``NAME.partial.EXT`` (the prefix, for post-mortems) and never touches ``NAME.EXT``.

Files written in one go (JSON, ``.npz``, PNG) go through :func:`atomic_open` and its wrappers
(:func:`write_json`, :func:`write_text`, :func:`savez`, :func:`savefig`): a hidden temporary file
in the same folder, flushed and fsync-ed, then ``os.replace``-d onto the final name and the
folder fsync-ed. A kill at any moment leaves either the old file or the new one, complete.
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path


def partial_path(path: str | os.PathLike) -> Path:
    """``logs/run/run.rrd`` -> ``logs/run/run.partial.rrd`` (same folder)."""
    p = Path(path)
    if not p.suffix:
        raise ValueError(f"path: {str(p)!r} has no extension (allowed: a file name like run.rrd / run.mcap)")
    return p.with_name(f"{p.stem}.partial{p.suffix}")


def prepare(path: str | os.PathLike) -> tuple[Path, Path]:
    """Create the folder, remove a stale partial file; returns (final, partial) paths."""
    final = Path(path)
    if final.is_dir():
        raise ValueError(f"path: {str(final)!r} is a folder (allowed: a file name)")
    final.parent.mkdir(parents=True, exist_ok=True)
    part = partial_path(final)
    part.unlink(missing_ok=True)
    return final, part


def fsync_file(path: Path) -> None:
    """Push a closed file's data to disk (so the rename cannot expose an empty file after a crash)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def commit(partial: Path, final: Path, *, fsync: bool = True) -> Path:
    """Rename a finished partial file onto its final name (atomic; replaces an older file)."""
    if fsync:
        fsync_file(partial)
    os.replace(partial, final)
    if fsync:
        try:
            dfd = os.open(final.parent, os.O_RDONLY)
        except OSError:  # pragma: no cover - platforms without directory fds
            return final
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    return final


# ------------------------------------------------------------------------------------------ whole files
def _fsync_dir(folder: Path) -> None:
    try:
        dfd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


_UMASK: list[int] = []


def _umask() -> int:
    if not _UMASK:
        old = os.umask(0o022)
        os.umask(old)
        _UMASK.append(old)
    return _UMASK[0]


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb", **kwargs):
    """Open a temporary file beside ``path`` for writing; on a clean exit it is flushed,
    fsync-ed and renamed onto ``path`` (atomic: a reader, or a crash, sees the old file or the
    whole new one, never half of it). On an exception the temporary file is removed and
    ``path`` is untouched. The folder is created if needed."""
    if not any(c in mode for c in "wax"):
        raise ValueError(f"mode: {mode!r} is not a write mode (allowed: 'w', 'wb', ...)")
    final = Path(path)
    if final.is_dir():
        raise ValueError(f"path: {str(final)!r} is a folder (allowed: a file name)")
    final.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=final.parent, prefix=f".{final.name}.", suffix=".tmp")
    ok = False
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp's 0600 would outlive the rename
        with os.fdopen(fd, mode.replace("x", "w").replace("a", "w"), **kwargs) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, final)
        ok = True
        _fsync_dir(final.parent)
    finally:
        if not ok and os.path.exists(tmp):
            os.unlink(tmp)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_open`); returns the path."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically; returns the path."""
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, data, *, indent: int | None = 1) -> Path:
    """Write ``data`` as JSON to ``path`` atomically (NaN refused: ``allow_nan=False``)."""
    return write_text(path, json.dumps(data, indent=indent, allow_nan=False))


def savez(path: str | os.PathLike, *, compressed: bool = False, **arrays) -> Path:
    """``numpy.savez`` (or ``savez_compressed``) to ``path`` atomically, under exactly that name."""
    import numpy as np

    with atomic_open(path, "wb") as fh:  # a file handle keeps numpy from appending '.npz'
        (np.savez_compressed if compressed else np.savez)(fh, **arrays)
    return Path(path)


def savefig(fig, path: str | os.PathLike, **kwargs) -> Path:
    """``fig.savefig`` to ``path`` atomically (format from the suffix unless given)."""
    p = Path(path)
    kwargs.setdefault("format", p.suffix.lstrip(".") or "png")
    with atomic_open(p, "wb") as fh:
        fig.savefig(fh, **kwargs)
    return p


def leftover_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Temporary files an interrupted :func:`atomic_open` may have left in ``folder``
    (``.NAME.XXXX.tmp``): never a finished output."""
    return sorted(Path(folder).glob(".*.tmp"))
