"""rbadv's own import graph, read from its source: what ``tests/test_package.py`` checks (no
cycles, no edge up ``rbadv.PIPELINE_LAYERS``) and ``scripts/package_map.py`` draws."""
from __future__ import annotations

from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parents[1]
"""the ``rbadv`` folder"""


def modules(root: Path = PACKAGE_DIR) -> dict[str, Path]:
    """Dotted module name -> its file, for every .py under ``root`` (a package's ``__init__`` is the package)."""
    out = {}
    for f in sorted(root.rglob("*.py")):
        rel = f.relative_to(root.parent).with_suffix("")
        out[".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)] = f
    return out


def module_graph(root: Path = PACKAGE_DIR) -> dict[str, set[str]]:
    """Module -> the package's modules it imports (lazy imports inside functions included);
    ValueError naming the file for a relative import (the package imports absolutely)."""
    import ast

    mods = modules(root)
    edges = {m: set() for m in mods}
    for m, f in mods.items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    raise ValueError(f"{f}: relative import (the package imports absolutely)")
                base = node.module or ""
                names = [base] + [f"{base}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            edges[m].update(n for n in names if n in mods and n != m)
    return edges


def package_of(module: str) -> str:
    """The stage package a module belongs to (``rbadv.sim.forward.newton`` -> ``sim``)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "(rbadv)"
