"""The package as a whole: imports run one way (no cycles), ``import rbadv`` gives the public
names, and the README's library example runs as written."""
from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import rbadv
from rbadv.bench.package_graph import module_graph as _module_graph

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "rbadv"


def _cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), leaving out a package's
    ``__init__`` that re-exports its own children."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in edges:
        if v not in index:
            visit(v)
    return [c for c in out if not all(x == c[0] or x.startswith(c[0] + ".") for x in c)]


def test_no_import_cycles():
    """No two modules import each other, directly or around a ring (an edge added to make one
    would show here)."""
    edges = _module_graph()
    assert len(edges) > 100  # the whole package was read
    assert _cycles(edges) == []
    # the check can fail: a ring made on purpose is found
    ring = dict(edges, **{"rbadv.sim.state": edges["rbadv.sim.state"] | {"rbadv.sim.simulator"}})
    assert any("rbadv.sim.state" in c for c in _cycles(ring))


def test_packages_import_only_their_layer_or_below():
    """Each package imports only packages of its own layer of ``rbadv.PIPELINE_LAYERS`` or below
    (cli and gym at the top, recording and runtime at the bottom); an upward edge made on purpose
    is found."""
    layer = {p: i for i, row in enumerate(rbadv.PIPELINE_LAYERS) for p in row}
    pkg = lambda m: m.split(".")[1] if m.count(".") else "(top)"  # noqa: E731
    edges = _module_graph()
    assert set(layer) == {pkg(m) for m in edges} - {"(top)"}, "a package is missing from PIPELINE_LAYERS"

    def upward(graph):
        return sorted({(pkg(m), pkg(d)) for m, deps in graph.items() for d in deps
                       if pkg(m) in layer and pkg(d) in layer and layer[pkg(d)] < layer[pkg(m)]})

    assert upward(edges) == []
    bad = dict(edges, **{"rbadv.runtime.errors": edges["rbadv.runtime.errors"] | {"rbadv.sim.simulator"}})
    assert upward(bad) == [("runtime", "sim")]


def test_bench_sits_on_top():
    """rbadv.bench (the benchmarks' shared harness and reference models) may import any of rbadv, and
    nothing in rbadv imports it; it imports nothing from scripts/ and, at module level, only the
    standard library, numpy and rbadv (the simulator inside the functions that run it)."""
    graph = _module_graph()
    for m, deps in graph.items():
        if not m.startswith("rbadv.bench"):
            bad = sorted(d for d in deps if d == "rbadv.bench" or d.startswith("rbadv.bench."))
            assert not bad, f"{m} imports {bad}"
    bench = sorted(PACKAGE.glob("bench/*.py"))
    assert any(f.name == "explicit_peer.py" for f in bench)
    scripts = {f.stem for f in (REPO / "scripts").glob("*.py")}
    for f in bench:
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            names = ([node.module or ""] if isinstance(node, ast.ImportFrom)
                     else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            assert not {n.split(".")[0] for n in names} & scripts, f"{f}: imports a script ({names})"
        for node in tree.body:  # module level
            names = ([node.module or ""] if isinstance(node, ast.ImportFrom)
                     else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
            for n in names:
                assert n.split(".")[0] in ("__future__", "time", "collections", "pathlib", "numpy", "rbadv"), \
                    f"{f}: imports {n} at module level"


def test_public_names_resolve():
    """Every name in ``rbadv.__all__`` is importable from the top (and lazily: the heavy ones are not
    imported by ``import rbadv`` itself)."""
    code = ("import sys, rbadv; heavy = [m for m in ('rbadv.sim.simulator', 'rbadv.attack.problem') if m in sys.modules];"
            "print(heavy); [getattr(rbadv, n) for n in rbadv.__all__]; print('ok')")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["[]", "ok"], r.stdout
    assert {"load_scene", "build_stage", "differentiable_rollout", "AttackProblem", "MaterialField"} <= set(rbadv.__all__)


def test_readme_library_example_runs():
    """The README's library example, run as written: a torch loss on a rollout, backpropagated to
    Young's modulus, gives a finite non-zero gradient."""
    text = (REPO / "README.md").read_text()
    m = re.search(r"<!-- library example -->\s*```python\n(.*?)```", text, re.S)
    assert m, "README.md: no python block after <!-- library example -->"
    code = m.group(1)
    assert len(code.strip().splitlines()) <= 14
    r = subprocess.run([sys.executable, "-c", code + "\nassert torch.isfinite(E.grad).all() and E.grad.abs().max() > 0\n"],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "loss" in r.stdout
