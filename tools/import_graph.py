"""Draw the package's import graph in layers (docs/import-graph.svg).

    python tools/import_graph.py [--out docs/import-graph.svg]

The graph is the one tests/test_layering.py checks (every import of every module of warpmag,
warpmag.kernels and warpmag.render, read with ``ast``). With no cycles it is a DAG: each module
is drawn in the column of its longest import chain (the kernels and leaf modules on the left,
the CLI on the right), coloured by its part of the package, with an arrow to every module it
imports. Fails with one message where the graph has a cycle.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

PARTS = [  # (prefix, colour, legend)
    ("warpmag.kernels", "#4c72b0", "kernels (device code)"),
    ("warpmag.render", "#dd8452", "render"),
    ("warpmag.viewer", "#937860", "viewer"),
    ("warpmag.distributed", "#8172b3", "distributed"),
    ("warpmag.io", "#55a868", "I/O"),
    ("warpmag.cli", "#c44e52", "CLI"),
    ("warpmag.stages", "#64b5cd", "stages"),
    ("warpmag", "#8c8c8c", "host core (scene, model, solver, simulation)"),
]


def part(name: str):
    for prefix, colour, label in PARTS:
        if name.startswith(prefix):
            return colour, label
    return "#8c8c8c", PARTS[-1][2]


def levels(graph: dict[str, set[str]]) -> dict[str, int]:
    """Longest import chain below each module (0: imports no package module)."""
    memo: dict[str, int] = {}
    active: set[str] = set()

    def depth(v):
        if v in memo:
            return memo[v]
        if v in active:
            raise SystemExit(f"import_graph: the graph has a cycle through {v}")
        active.add(v)
        d = 1 + max((depth(w) for w in graph.get(v, ())), default=-1)
        active.discard(v)
        memo[v] = d
        return d

    for v in graph:
        depth(v)
    return memo


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(ROOT / "docs" / "import-graph.svg"))
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    matplotlib.rcParams["svg.fonttype"] = "none"  # module names stay text (searchable) in the SVG
    import matplotlib.pyplot as plt
    from test_layering import import_graph

    graph = {k: v for k, v in import_graph().items() if not k.endswith("__main__")}
    lev = levels(graph)
    cols: dict[int, list[str]] = {}
    for name in sorted(graph, key=lambda n: (part(n)[1], n)):
        cols.setdefault(lev[name], []).append(name)
    height = max(len(v) for v in cols.values())
    xy = {}
    for c, names in cols.items():
        for r, name in enumerate(names):
            xy[name] = (c * 3.2, ((height - len(names)) / 2 + r) * 1.6)
    fig, ax = plt.subplots(figsize=(1.6 * (len(cols) + 1), 0.3 * height + 2))
    for name, deps in graph.items():
        for d in deps:
            (x0, y0), (x1, y1) = xy[name], xy[d]
            ax.annotate("", xy=(x1 + 1.4, y1), xytext=(x0 - 0.05, y0), arrowprops=dict(arrowstyle="->", lw=0.4, color="#999999", alpha=0.6))
    for name, (x, y) in xy.items():
        colour, _ = part(name)
        ax.text(x, y, name.replace("warpmag.", ""), fontsize=7, va="center", ha="left", bbox=dict(boxstyle="round,pad=0.2", fc=colour, ec="none", alpha=0.85), color="white")
    for prefix, colour, label in PARTS:
        ax.plot([], [], "s", color=colour, label=label)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=4, fontsize=8, frameon=False)
    ax.set_xlim(-0.5, 3.2 * len(cols) + 1.5)
    ax.set_ylim(-1.6, 1.6 * height + 1)
    ax.axis("off")
    ax.set_title(f"warpmag's imports: {len(graph)} modules, {sum(len(v) for v in graph.values())} imports, no cycles (arrows point to the imported module)", fontsize=10)
    out = Path(args.out)
    fig.savefig(out, bbox_inches="tight")
    print(f"wrote {out} ({len(graph)} modules in {len(cols)} layers)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
