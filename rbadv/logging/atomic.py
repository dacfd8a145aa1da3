"""Write a log under a temporary name and rename it once complete.

A writer streams into ``NAME.partial.EXT`` next to the final ``NAME.EXT`` (same folder, so
the rename is atomic on POSIX) and ``os.replace``-s it at the end. While a run is going,
the partial file is readable as far as the writer last flushed:

- ``.rrd``: rerun's file sink writes whole frames; a file cut after a ``flush()`` reads back
  through ``RrdReader(...).stream()`` (it warns that the footer is missing), but
  ``RrdReader`` refuses the whole file when it ends inside a frame (rerun-sdk 0.41.0).
- ``.mcap``: ``mcap.writer.Writer.flush()`` closes the open chunk; a file without its
  summary/footer fails ``make_reader`` (seeking reader) but ``mcap.stream_reader`` reads every
  complete record and then raises ``EndOfFile``; ``rbadv.logging.replay.read_mcap`` falls back
  to that and returns the complete prefix.

If the run raises, the writer closes the partial file cleanly where the format allows, leaves
it as ``NAME.partial.EXT`` (the prefix, for post-mortems) and never touches ``NAME.EXT``.
"""
from __future__ import annotations

import os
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
