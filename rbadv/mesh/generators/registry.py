"""``generate(name, **params)``: every mesh generator by name, cached on disk.

A result is stored as ``<cache_dir>/<name>-<key>.npz`` (arrays ``vertices`` (N, 3)
float64 [m], ``tets`` (T, 4) int64), the key a SHA-256 of the name, the parameters with
defaults filled in (a surface file also by its content's hash) and GENERATOR_VERSION.
Bump GENERATOR_VERSION whenever every generator's output changes, or a generator's entry in
GENERATOR_REVISIONS when only its own does.
"""
from __future__ import annotations

import hashlib
import inspect
import json
from pathlib import Path

import numpy as np

from rbadv.mesh.tetmesh import TetMesh, validate_mesh
from rbadv.mesh.generators.bat import bat
from rbadv.mesh.generators.box import box
from rbadv.mesh.generators.bunny import bunny
from rbadv.mesh.generators.from_file import from_surface_file
from rbadv.mesh.generators.sphere import baseball, sphere
from rbadv.mesh.generators.star import star

GENERATOR_VERSION = "meshgen-1"
GENERATOR_REVISIONS = {"bat": 2, "file": 2}
"""per-generator revisions (absent: 1); bat 2: unstaggered rings, facets centred on +-y; file 2:
vertices welded regardless of texture/normals, self-intersections checked, ``repair``"""
GENERATORS = {
    "sphere": sphere,
    "box": box,
    "star": star,
    "bunny": bunny,
    "bat": bat,
    "baseball": baseball,
    "file": from_surface_file,
}
DEFAULT_CACHE_DIR = Path(__file__).resolve().parents[3] / ".cache" / "meshes"
"""<repo>/.cache/meshes (git-ignored)"""


def _plain(value):
    """JSON-ready form of a parameter value (arrays and tuples as lists, numpy scalars as
    Python numbers, paths as strings)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def _bind(name: str, params: dict) -> dict:
    if name not in GENERATORS:
        raise ValueError(f"name: unknown mesh {name!r} (allowed: {', '.join(GENERATORS)})")
    sig = inspect.signature(GENERATORS[name])
    allowed = [p for p in sig.parameters if p != "bound"]
    for key in params:
        if key not in allowed:
            raise ValueError(f"{key}: not a parameter of mesh {name!r} (allowed: {', '.join(allowed)})")
    try:
        bound = sig.bind(**params)
    except TypeError as exc:
        missing = [p for p in allowed if sig.parameters[p].default is inspect.Parameter.empty and p not in params]
        raise ValueError(
            f"{', '.join(missing) or 'params'}: required by mesh {name!r} (allowed parameters: {', '.join(allowed)})"
        ) from None
    bound.apply_defaults()
    return {k: v for k, v in bound.arguments.items() if k in allowed}


def cache_key(name: str, params: dict) -> str:
    """Hex key (24 chars) for ``name`` and the full parameter set ``params``."""
    doc = {"name": name, "version": GENERATOR_VERSION, "params": {k: _plain(v) for k, v in params.items()}}
    if GENERATOR_REVISIONS.get(name, 1) != 1:
        doc["revision"] = GENERATOR_REVISIONS[name]
    if name == "file":
        doc["file_sha256"] = hashlib.sha256(Path(params["path"]).read_bytes()).hexdigest()
        doc["params"]["path"] = str(Path(params["path"]).resolve())
    text = json.dumps(doc, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def generate(name: str, *, cache_dir: str | Path | None = None, use_cache: bool = True, **params) -> TetMesh:
    """The mesh ``name`` (one of GENERATORS) built with ``params`` (the generator's keyword
    arguments; omitted ones take its defaults), from the cache when present.

    ``cache_dir``: folder of cached meshes (default DEFAULT_CACHE_DIR); ``use_cache``:
    False always regenerates and writes nothing. A cache hit returns arrays identical to
    the generated ones. Unknown names or parameters raise ValueError.
    """
    full = _bind(name, params)
    if name == "file" and not Path(full["path"]).is_file():
        raise ValueError(f"path: {str(full['path'])!r} is not a file (allowed: an existing surface file)")
    if not use_cache:
        return GENERATORS[name](**full)
    folder = Path(cache_dir) if cache_dir is not None else DEFAULT_CACHE_DIR
    path = folder / f"{name}-{cache_key(name, full)}.npz"
    if path.is_file():
        with np.load(path) as data:
            meta = json.loads(str(data["metadata_json"])) if "metadata_json" in data.files else {}
            mesh = TetMesh(data["vertices"], data["tets"], metadata=meta)
        validate_mesh(mesh, name=str(path))
        return mesh
    mesh = GENERATORS[name](**full)
    from rbadv.recording.atomic import savez

    # atomic: concurrent writers of the same key agree
    savez(path, vertices=mesh.vertices, tets=mesh.tets, metadata_json=np.array(json.dumps(mesh.metadata)))
    return mesh
