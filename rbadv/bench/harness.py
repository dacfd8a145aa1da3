"""What the benchmark scripts do around their measurements: write the result's JSON and its PNG.

A script's result goes to ``--json PATH`` through :func:`rbadv.recording.atomic.write_json` (written
under a temporary name and renamed: a cut run leaves the old file or the new one, never half of
one; NaN refused), and its plot to the PNG beside it (``PATH`` with the suffix ``.png``).
"""
from __future__ import annotations

from collections.abc import Callable
from pathlib import Path


def write_json_and_png(path: str | Path, result: dict, plot: Callable[[dict, Path], None], *,
                       indent: int | None = 1) -> tuple[Path, Path]:
    """Write ``result`` as JSON to ``path`` atomically (its folder created), then ``plot(result,
    png)`` for the PNG beside it; returns (json path, png path). The JSON is written first, so a plot
    that fails leaves the figures on disk."""
    from rbadv.recording.atomic import write_json

    path = Path(path)
    write_json(path, result, indent=indent)
    png = path.with_suffix(".png")
    plot(result, png)
    return path, png
