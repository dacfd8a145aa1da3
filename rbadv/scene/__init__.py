"""Declarative scenes (scenes/*.toml): the schema and its validation (``schema``), stages built
into simulator models (``build``), outcome rules (``outcome``) and perturbed copies (``perturb``)."""
from __future__ import annotations

from pathlib import Path

from rbadv.scene.schema import SIZES, Scene, SceneError, check_size, parse_scene, read_toml

SCENES_DIR = Path(__file__).resolve().parents[2] / "scenes"
PAPER_SCENES = ("ball", "star", "bunny", "cubes", "bat")

__all__ = ["PAPER_SCENES", "SCENES_DIR", "SIZES", "Scene", "SceneError", "build_stage", "check_size", "load_scene",
           "parse_scene", "read_toml", "scene_path", "template_mesh"]


def scene_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.exists():
            raise SceneError(f"{p}: no such scene file")
        return p
    q = SCENES_DIR / f"{name_or_path}.toml"
    if not q.exists():
        known = sorted(x.stem for x in SCENES_DIR.glob("*.toml"))
        raise SceneError(f"scene: {name_or_path!r} is not a scene file or one of {', '.join(known)}")
    return q


def load_scene(name_or_path: str | Path | Scene) -> Scene:
    """Read and validate a scene by name (``scenes/<name>.toml``) or path (a Scene is returned as is)."""
    if isinstance(name_or_path, Scene):
        return name_or_path
    p = scene_path(name_or_path)
    return parse_scene(read_toml(p), str(p))


def __getattr__(name):  # lazy: building stages imports the simulator
    if name in ("build_stage", "template_mesh", "StageModel"):
        from rbadv.scene import build

        return getattr(build, name)
    raise AttributeError(name)
