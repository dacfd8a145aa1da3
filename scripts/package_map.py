"""The package's map: lines per package and the package-level import graph (read from the source).

    python scripts/package_map.py --json logs/package_map.json      # and logs/package_map.png

Each package's lines count its .py files (blank and comment lines included); an edge A -> B means
a module of A imports a module of B (lazy imports inside functions included). The PNG draws the
packages in the pipeline's layers, top to bottom, with the edges between them.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
from rbadv import PIPELINE_LAYERS as LAYERS  # noqa: E402  the pipeline's layers, top to bottom
from rbadv.bench.package_graph import module_graph, modules, package_of  # noqa: E402


def survey(root: Path) -> dict:
    mods = modules(root)
    lines: dict[str, int] = {}
    for name, f in mods.items():
        lines[package_of(name)] = lines.get(package_of(name), 0) + len(f.read_text().splitlines())
    edges: dict[str, set] = {}
    for m, deps in module_graph(root).items():
        for d in deps:
            if package_of(d) != package_of(m):
                edges.setdefault(package_of(m), set()).add(package_of(d))
    return dict(lines=lines, modules=len(mods), edges={k: sorted(v) for k, v in sorted(edges.items())})


def upward_edges(edges: dict) -> list[tuple[str, str]]:
    """Edges from a lower layer to a higher one (or within a layer between packages)."""
    layer = {p: i for i, row in enumerate(LAYERS) for p in row}
    return [(a, b) for a, bs in edges.items() for b in bs
            if a in layer and b in layer and layer[b] < layer[a]]


def plot(data: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pos = {}
    for i, row in enumerate(LAYERS):
        for j, p in enumerate(row):
            pos[p] = ((j + 1) / (len(row) + 1), 1 - i / (len(LAYERS) - 1))
    up = set(upward_edges(data["edges"]))
    fig, ax = plt.subplots(figsize=(8, 8))
    for a, bs in data["edges"].items():
        for b in bs:
            if a in pos and b in pos:
                (x0, y0), (x1, y1) = pos[a], pos[b]
                ax.annotate("", (x1, y1), (x0, y0), arrowprops=dict(arrowstyle="->", lw=0.8, alpha=0.6,
                                                                     color="tab:red" if (a, b) in up else "0.4",
                                                                     shrinkA=18, shrinkB=18))
    for p, (x, y) in pos.items():
        ax.text(x, y, f"{p}\n{data['lines'].get(p, 0)} lines", ha="center", va="center", fontsize=9,
                bbox=dict(boxstyle="round", fc="white", ec="0.3"))
    ax.set_xlim(0, 1)
    ax.set_ylim(-0.08, 1.08)
    ax.axis("off")
    ax.set_title(f"rbadv: packages by pipeline stage ({sum(data['lines'].values())} lines); "
                 f"red: an edge up the layers ({len(up)})", fontsize=10)
    from rbadv.recording.atomic import savefig

    savefig(fig, path)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default=str(REPO / "logs" / "package_map.json"))
    a = ap.parse_args(argv)
    data = survey(REPO / "rbadv")
    data["upward_edges"] = upward_edges(data["edges"])
    for p, n in sorted(data["lines"].items(), key=lambda kv: -kv[1]):
        print(f"{p:12s} {n:6d}  -> {', '.join(data['edges'].get(p, []))}")
    print(f"{data['modules']} modules; edges up the layers: {data['upward_edges'] or 'none'}")
    from rbadv.bench.harness import write_json_and_png

    write_json_and_png(a.json, data, plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
