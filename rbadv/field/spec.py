"""Material specs: the one parser of the strings that name a material on the command line and in
configs (``rbadv simulate/evaluate --material``, ``rbadv attack --init-field``).

    reference          the scene's uniform reference material
    stiff              the scene's stiff baseline (E x ``stiff_factor``)
    random:SEED        a seeded random field in the scene's bounds (SEED >= 0)
    rattle[:A[:SKIN]]  a structured field (``rbadv.field.structured``); porous[:E] likewise
    PATH               a ``.npz`` material field (``MaterialField.save``, an attack's best_field.npz)

An existing file of a structured field's name is the file. Each command says which kinds it
takes; a spec of another kind, or a malformed one, is a ValueError that names the option and
lists what is allowed.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

KINDS = ("reference", "stiff", "random", "structured", "file")
_USAGE = {"reference": "reference", "stiff": "stiff", "random": "random:SEED",
          "structured": "rattle[:ALPHA[:SKIN]], porous[:E]", "file": "a .npz material field (or an exported object's manifest.json)"}


@dataclass(frozen=True)
class MaterialSpec:
    """A parsed material spec."""

    text: str
    """the spec as given"""
    kind: str
    """one of ``KINDS``"""
    seed: int | None = None
    """the seed of ``random:SEED``"""
    path: Path | None = None
    """the file of a ``file`` spec (it exists)"""


def allowed_text(kinds) -> str:
    """What a command takes, for its error messages and help."""
    return ", ".join(_USAGE[k] for k in kinds)


def parse_material_spec(text, *, kinds=KINDS, option: str = "material") -> MaterialSpec:
    """``text`` -> MaterialSpec, or ValueError naming ``option`` and the ``kinds`` allowed."""
    from rbadv.field.structured import STRUCTURED, parse_spec

    allowed = f"(allowed: {allowed_text(kinds)})"
    if not isinstance(text, str) or not text:
        raise ValueError(f"{option}: expected a material spec, got {text!r} {allowed}")
    if text in ("reference", "stiff"):
        spec = MaterialSpec(text, text)
    elif text.startswith("random:"):
        seed_s = text.split(":", 1)[1]
        try:
            seed = int(seed_s)
        except ValueError:
            raise ValueError(f"{option}: random seed {seed_s!r} is not an integer (allowed: random:SEED, SEED >= 0)") from None
        if seed < 0:
            raise ValueError(f"{option}: random seed {seed} (allowed: integers >= 0)")
        spec = MaterialSpec(text, "random", seed=seed)
    elif text.split(":")[0] in STRUCTURED and not Path(text).exists():
        try:
            parse_spec(text)
        except ValueError as e:
            raise ValueError(f"{option}: {e}") from None
        spec = MaterialSpec(text, "structured")
    elif Path(text).is_file():
        spec = MaterialSpec(text, "file", path=Path(text))
    else:
        raise ValueError(f"{option}: {text!r} is neither a material name nor an existing file {allowed}")
    if spec.kind not in kinds:
        raise ValueError(f"{option}: {text!r} is not taken here {allowed}")
    return spec
