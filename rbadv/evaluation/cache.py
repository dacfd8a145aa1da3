"""The calibration cache: one JSON file per scene and size, keyed by what the result depends on.

The key hashes the scene file's bytes, the size, :data:`CALIBRATION_VERSION` and the text of
rbadv's own sources that make the result (:data:`KEYED_SOURCES`): a change to the simulator, the
scenes, the rigid engines, the meshes or the evaluation recalibrates.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

PACKAGE_ROOT = Path(__file__).resolve().parents[1]
"""the ``rbadv`` package folder"""

CACHE_DIR = PACKAGE_ROOT.parent / ".cache" / "calibration"
"""default calibration cache folder (git-ignored)"""

CALIBRATION_VERSION = 5
"""bump when the calibration procedure changes: cached results of other versions are redone"""

KEYED_SOURCES = ("sim", "scene", "rigid", "mesh", "moments", "runtime/checks.py", "evaluation")
"""the sources (under rbadv/, folders read recursively) whose text keys the calibration cache"""


def cache_key(scene, size: str) -> str:
    """Hex SHA-256 of the scene file, the size, the version, the stages' tolerances (an accuracy
    preset changes them), the inversion barrier (when on) and the keyed sources."""
    h = hashlib.sha256()
    h.update(Path(scene.path).read_bytes())
    h.update(f"|{size}|v{CALIBRATION_VERSION}".encode())
    for name in ("construct", "demo"):  # the accuracy (``rbadv.scene.accuracy``) the stiff runs are made at
        st = scene.stage(name)
        h.update(f"|{name}:{st.step_tol!r},{st.newton_tol!r}".encode())
    h.update(f"|{scene.step_tol!r},{scene.newton_tol!r}".encode())
    if getattr(scene, "inversion_barrier", 0.0):  # an override of the file's value (``rbadv evaluate --inversion-barrier``)
        h.update(f"|inversion_barrier={scene.inversion_barrier!r},{scene.inversion_barrier_stiffness!r}".encode())
    for name in KEYED_SOURCES:
        p = PACKAGE_ROOT / name
        for f in sorted(p.rglob("*.py")) if p.is_dir() else [p]:
            if f.exists():
                h.update(f.relative_to(PACKAGE_ROOT).as_posix().encode())
                h.update(f.read_bytes())
    return h.hexdigest()


def cache_file(cache_dir, scene, size: str) -> Path | None:
    """``cache_dir/<scene>_<size>.json`` (None: no cache)."""
    return None if cache_dir is None else Path(cache_dir) / f"{scene.name}_{size}.json"


def read_cache(cache: Path | None, key: str) -> dict | None:
    """The cached calibration in ``cache`` if its key is ``key`` (marked ``cached``), else None."""
    if cache is None or not cache.exists():
        return None
    try:
        data = json.loads(cache.read_text())
    except (OSError, ValueError):
        return None
    if data.get("key") != key:
        return None
    data["cached"] = True
    return data


def write_cache(cache: Path | None, out: dict) -> None:
    """Mark ``out`` as freshly computed and write it to ``cache`` (atomically; None: nowhere)."""
    out["cached"] = False
    if cache is None:
        return
    from rbadv.recording.schema import to_jsonable
    from rbadv.recording.atomic import write_json

    write_json(cache, to_jsonable(out, "calibration"))
