"""Layering of the package: no import cycles, and imports only in the allowed direction.

The import graph is read from the source with ``ast`` (every ``import`` in a file, at the top or
inside a function: a lazy import closes a cycle as surely as an eager one), over the modules of
``warpmag``, ``warpmag.kernels`` (kernels/) and ``warpmag.render`` (render/). The rules:

* no cycles among the modules;
* device code (``warpmag.kernels``) imports no host code: nothing of ``warpmag`` outside
  ``warpmag.kernels``;
* the renderer (``warpmag.render``) imports no CLI;
* the I/O package (``warpmag.io`` and its modules) imports no renderer;
* no production module imports the references (``warpmag.reference``,
  ``warpmag.kernels.reference``): only they, the benchmarks front (``warpmag.bench*``) and the CLI
  may.

And each module imports alone, in a fresh interpreter (an import that only works after another
module was imported first is a hidden cycle or a missing import).
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"warpmag": ROOT / "warpmag", "warpmag.kernels": ROOT / "kernels", "warpmag.render": ROOT / "render"}
IO_PACKAGE = "warpmag.io"
REFERENCE_MODULES = ("warpmag.reference", "warpmag.kernels.reference")
# modules outside the production path, allowed to import the references
NON_PRODUCTION = (*REFERENCE_MODULES, "warpmag.bench", "warpmag.cli")
# third-party packages a module may need that the test environment may lack
OPTIONAL = ("pxr", "gsd", "ovito", "mpi4py", "imageio_ffmpeg")
# cycles known and not yet removed (each with why it is harmless for now): none
KNOWN_CYCLES: list[list[str]] = []


def _modules() -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the three packages."""
    out = {}
    for pkg, folder in PACKAGES.items():
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            if any(p.startswith(".") or p == "__pycache__" for p in rel.parts):
                continue
            out[".".join([pkg, *parts])] = path
    return out


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """The package modules that module ``name`` (file ``path``) imports anywhere in its source."""
    is_pkg = path.name == "__init__.py"
    base = name if is_pkg else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = base.split(".")
                anchor = anchor[: len(anchor) - (node.level - 1)]
                mod = ".".join(anchor + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # `from X import y` imports the submodule X.y when there is one, else X
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod for a in node.names]
        else:
            continue
        for t in targets:
            # the longest known prefix: `import warpmag.kernels.fields` -> that module
            parts = t.split(".")
            for k in range(len(parts), 0, -1):
                cand = ".".join(parts[:k])
                if cand in known:
                    # a module's own packages are imported before it anyway (`from . import
                    # __version__` is not a cycle)
                    if cand != name and not name.startswith(cand + "."):
                        found.add(cand)
                    break
    return found


def import_graph() -> dict[str, set[str]]:
    mods = _modules()
    known = set(mods)
    return {name: _imports(name, path, known) for name, path in mods.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_graph_reader_sees_a_cycle():
    """The cycle check finds a planted two-module cycle and a longer one, and passes a chain."""
    assert cycles({"a": {"b"}, "b": {"a"}, "c": set()}) == [["a", "b"]]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_import_graph_reads_relative_and_lazy_imports():
    """The graph holds the imports this project is known to have, relative, absolute and lazy."""
    g = import_graph()
    assert "warpmag.fields" in g["warpmag.scene"]  # `from .fields import SOURCE_CLASSES`
    assert "warpmag.kernels.fields" in g["warpmag.fields"]  # `from warpmag.kernels import fields`
    assert "warpmag.render.frames" in g["warpmag.figures"]  # lazy, inside a function
    assert "warpmag.kernels.math" in g["warpmag.kernels.fields"]  # `from .math import ...`
    assert "warpmag.io.writer" in g["warpmag.io.h5md"]  # the I/O package's modules are seen


def test_no_import_cycles():
    """No module imports itself through others (the four cycles of issue 18 are gone): the
    cycles are exactly the known ones."""
    assert cycles(import_graph()) == KNOWN_CYCLES


# what the stages (warpmag/stages/) must never import: the layers above the solver
STAGES_NEVER = ("warpmag.cli", "warpmag.simulation", "warpmag.distributed", "warpmag.io", "warpmag.render", "warpmag.viewer", "warpmag.figures", "warpmag.bench")


def test_layering_rules():
    """Kernels import no host code, the stages nothing above the solver (CLI, run, I/O,
    pictures), the renderer no CLI, the I/O modules no renderer, production modules no
    reference."""
    g = import_graph()
    bad = []
    for mod, deps in g.items():
        for d in deps:
            if mod.startswith("warpmag.kernels") and not d.startswith("warpmag.kernels"):
                bad.append(f"{mod} -> {d} (device code importing host code)")
            if mod.startswith("warpmag.stages") and d.startswith(STAGES_NEVER):
                bad.append(f"{mod} -> {d} (a stage importing what runs it)")
            if mod.startswith("warpmag.render") and d.startswith("warpmag.cli"):
                bad.append(f"{mod} -> {d} (renderer importing the CLI)")
            if (mod == IO_PACKAGE or mod.startswith(IO_PACKAGE + ".")) and d.startswith("warpmag.render"):
                bad.append(f"{mod} -> {d} (I/O importing the renderer)")
            if _is_reference(d) and not mod.startswith(NON_PRODUCTION):
                bad.append(f"{mod} -> {d} (production importing a reference)")
    assert bad == []


def _is_reference(name: str) -> bool:
    return any(name == r or name.startswith(r + ".") for r in REFERENCE_MODULES)


def test_the_references_are_seen_and_kept_apart():
    """The graph sees the reference modules and their users, and none of them is production."""
    g = import_graph()
    assert "warpmag.kernels.reference" in g["warpmag.reference.dipole_sums"]
    assert {"warpmag.reference.far_field_fft", "warpmag.reference.magnets", "warpmag.reference.samples"} <= set(g)
    assert [m for m in g if _is_reference(m) and not m.startswith(NON_PRODUCTION)] == []


def test_the_production_path_loads_no_reference_and_no_host_fft():
    """Importing the simulation and the dipole stages loads no reference module and none of the
    scipy the references use (``scipy.fft``, ``scipy.optimize``). Production does use
    ``scipy.spatial`` (``cKDTree`` in ``strew`` and ``metrics``), so scipy itself is loaded."""
    code = (
        "import sys, warpmag.simulation, warpmag.dipole, warpmag.lattice_fft, warpmag.stages.magnetics, warpmag.metrics\n"
        "bad = sorted(m for m in sys.modules if m.startswith(('warpmag.reference', 'warpmag.kernels.reference',"
        " 'scipy.fft', 'scipy.optimize')))\n"
        "assert bad == [], bad\n"
    )
    env = dict(os.environ, WARPMAG_QUIET="1")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert r.returncode == 0, r.stderr


def _import_alone(name: str) -> tuple[str, int, str]:
    env = dict(os.environ, WARPMAG_QUIET="1")
    r = subprocess.run([sys.executable, "-c", f"import {name}"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    return name, r.returncode, r.stderr


def test_each_module_imports_alone_in_a_fresh_interpreter():
    """``python -c "import X"`` succeeds for every module of the three packages."""
    names = [n for n in _modules() if not n.endswith("__main__")]
    assert len(names) > 40
    with ThreadPoolExecutor(max_workers=max(os.cpu_count() or 1, 1)) as pool:
        results = list(pool.map(_import_alone, names))
    failed, skipped = [], []
    for name, code, err in results:
        if code == 0:
            continue
        missing = [m for m in OPTIONAL if f"No module named '{m}" in err]
        (skipped if missing else failed).append(f"{name}: {err.strip().splitlines()[-1] if err.strip() else code}")
    assert failed == []
    if skipped:
        pytest.skip(f"optional packages missing for: {skipped}")


def test_import_graph_picture(tmp_path):
    """tools/import_graph.py draws every module (docs/import-graph.svg is its output) and
    refuses a graph with a cycle."""
    sys.path.insert(0, str(ROOT))
    from tools import import_graph as ig

    out = tmp_path / "g.svg"
    assert ig.main(["--out", str(out)]) == 0
    text = out.read_text()
    missing = [n for n in import_graph() if not n.endswith("__main__") and f">{n.replace('warpmag.', '')}<" not in text]
    assert missing == []
    assert ig.levels({"a": {"b"}, "b": set()}) == {"a": 1, "b": 0}
    with pytest.raises(SystemExit, match="cycle"):
        ig.levels({"a": {"b"}, "b": {"a"}})
