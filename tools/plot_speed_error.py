"""Speed against error of the dipole interactions: a plot from ``bench_far_field.py speed --json``.

Command:

    python benchmarks/bench_far_field.py speed --device cpu --n 20000 --cell 2 4 6 --block 1 2 \\
        --methods "near only" "fft, order 1" "fft, order 2" "fft, order 3" --json ff.json
    python tools/plot_speed_error.py ff.json --out docs/images/far_field_speed_error.png

Two panels, the relative RMS error of the particle fields B and of the forces F against the
float64 O(N^2) sum, over the time of one evaluation (near + far part); one marker per far-field
method (near field only, FFT of order 1, 2, 3), one colour per near block and cell size h, a
line through each method's points of one near block, and the 1e-3 goal. Several JSON files (e.g.
the same run on the GPU) go into one figure, each file's N and device in the legend's title.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

MARKERS = {"near only": "x", "fft, order 1": "o", "fft, order 2": "s", "fft, order 3": "D",
           "cells, order 1": "v", "cells, order 2": "^", "cells, order 3": "P"}  # fmt: skip


def plot(files, out, goal=1e-3):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from matplotlib.ticker import LogLocator, NullFormatter, ScalarFormatter

    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), constrained_layout=True)
    titles = []
    cmap = plt.get_cmap("viridis")
    for path in files:
        data = json.loads(Path(path).read_text())
        rows = data["rows"]
        meta = data.get("meta", {})
        ns = sorted({r["n"] for r in rows})
        titles.append(f"{Path(path).name}: N = {', '.join(f'{n:,d}' for n in ns)} on {meta.get('device', '?')}")
        configs = sorted({(r["near_block"], r["cell"]) for r in rows})
        colour = {c: cmap(k / max(len(configs) - 1, 1)) for k, c in enumerate(configs)}
        for ax, key, label in ((axes[0], "err_B", "field B"), (axes[1], "err_F", "force F")):
            for method in MARKERS:
                for block in sorted({r["near_block"] for r in rows}):
                    pts = sorted(((r["total_ms"], r[key], r["cell"]) for r in rows if r["method"] == method and r["near_block"] == block), key=lambda p: p[2])
                    if not pts:
                        continue
                    ax.plot([p[0] for p in pts], [p[1] for p in pts], color="0.75", lw=0.8, ls="-" if block == 1 else "--", zorder=1)
                    for t, e, h in pts:
                        ax.scatter(t, e, marker=MARKERS[method], color=colour[(block, h)], s=42, zorder=2)
            ax.axhline(goal, color="#b22", lw=1.0, ls=":")
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
            ax.xaxis.set_major_formatter(ScalarFormatter())
            ax.xaxis.set_minor_formatter(NullFormatter())
            ax.set_xlabel("ms per evaluation (near + far)")
            ax.set_ylabel(f"relative RMS error of {label}")
            ax.grid(True, which="both", alpha=0.25)
    # legends: methods by marker, (block, h) by colour
    from matplotlib.lines import Line2D

    used = {r["method"] for p in files for r in json.loads(Path(p).read_text())["rows"]}
    handles = [Line2D([], [], marker=MARKERS[m], ls="", color="0.3", label=m) for m in MARKERS if m in used]
    handles += [Line2D([], [], marker="o", ls="", color=colour[c], label=f"near block {c[0]}, h = {c[1]:g} pitches") for c in configs]
    handles += [Line2D([], [], color="#b22", ls=":", label=f"goal {goal:g}")]
    fig.legend(handles=handles, fontsize=8, loc="outside right center", title="\n".join(titles), title_fontsize=7)
    fig.suptitle("Dipole interactions: speed against error (lines join the cell sizes of one method; dashed: near block 2)", fontsize=10)
    fig.savefig(out, dpi=130)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("json", nargs="+", help="files written by bench_far_field.py speed --json")
    p.add_argument("--out", default="far_field_speed_error.png")
    p.add_argument("--goal", type=float, default=1e-3)
    args = p.parse_args(argv)
    plot(args.json, args.out, args.goal)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
