"""The one harness of benchmarks/ and tools/: device timing, provenance, one JSON layout, one table.

Every script uses it the same way (MuJoCo Warp's benchmark ``common.py`` is the model)::

    from benchmarks import harness

    p = harness.parser(__doc__)                      # --device, --json PATH, --cuda-events
    p.add_argument("--n", type=int, default=1000)
    args = p.parse_args(argv)
    device = harness.setup(args)                     # wp.init (log level WARNING); the device's alias ("cpu", "cuda:0")
    sec = harness.time_call(fn, device, repeat=5, warmup=1, stat="median")
    with harness.timer(device) as t:                 # or bracket any block: t.seconds
        sim.step(100)
    harness.print_table(rows, [harness.Column("N", "n", "d"), harness.Column("ms", "time_ms", ".3f")])
    harness.write_json(args.json, rows, harness.provenance(device, args, precision="float32"))

Timing is host wall clock bracketed by ``wp.synchronize_device`` (so it holds on the CPU, where
launches are synchronous, and on CUDA, where they are not); ``--cuda-events`` times the same
brackets with CUDA events on the device's stream instead (CUDA devices only; the host's launch
overhead is then left out). The JSON file of every script is
``{"meta": provenance, "rows": [one dict per measured case], ...sections}``.

A script run as a file (``python benchmarks/bench_fields.py``, ``python tools/pile_overlaps.py``)
appends the repository root to ``sys.path`` (the two lines above its first project import), so
that ``from benchmarks import harness`` and ``from tools.analysis import ...`` resolve from any
working directory; ``python -m benchmarks.bench_fields`` from the root needs nothing. This module
is the benchmarks' and tools' own: the warpmag package never imports it.
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]  # the repository: where the commit is read

_EVENTS = {"on": False}  # --cuda-events, set by setup()


# ------------------------------------------------------------------ command line


def add_arguments(p: argparse.ArgumentParser, device: str | None | bool = "cpu", output_alias: bool = False, json_help: str | None = None):
    """The options every script shares: ``--device`` and ``--cuda-events`` (not with
    ``device=False``: a host-only tool), ``--json PATH`` (``--output`` as an alias where a script
    had that name)."""
    if device is not False:
        default = "the first GPU, else the CPU" if device is None else device
        p.add_argument("--device", default=device, help=f"Warp device (default: {default})")
        p.add_argument("--cuda-events", action="store_true", help="time with CUDA events on the device's stream (CUDA devices; default: host clock bracketed by device synchronization)")
    names = ["--json", "--output"] if output_alias else ["--json"]
    p.add_argument(*names, dest="json", metavar="PATH", default=None, help=json_help or "write the rows and their provenance to this JSON file")
    return p


def parser(doc: str | None, device: str | None | bool = "cpu", output_alias: bool = False, **kwargs) -> argparse.ArgumentParser:
    """An ArgumentParser described by the first line of ``doc``, with :func:`add_arguments`."""
    p = argparse.ArgumentParser(description=(doc or "").strip().split("\n")[0], **kwargs)
    return add_arguments(p, device=device, output_alias=output_alias)


def setup(args=None, device: str | None = None) -> str:
    """Initialise Warp quietly (log level WARNING) and return the alias of the device asked for (``args.device`` or
    ``device``; ``None``: the first GPU when there is one, else the CPU)."""
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no greeting, no module-load lines
    wp.init()
    name = getattr(args, "device", device) if args is not None else device
    _EVENTS["on"] = bool(getattr(args, "cuda_events", False))
    return wp.get_device(name).alias


def parse_overrides(items: list[str]) -> dict:
    """``KEY=VALUE`` strings (``-o`` options) -> a scene overrides dict; numbers become floats."""
    out = {}
    for kv in items:
        k, v = kv.split("=", 1)
        try:
            out[k] = float(v)
        except ValueError:
            out[k] = v
    return out


# ------------------------------------------------------------------ timing


class timer:
    """Context manager: the seconds of a block, bracketed by ``wp.synchronize_device`` (or, with
    ``cuda_events`` on a CUDA device, by CUDA events on the device's stream). ``.seconds`` after
    the block."""

    def __init__(self, device=None, cuda_events: bool | None = None):
        import warp as wp

        self.device = wp.get_device(device)
        use = _EVENTS["on"] if cuda_events is None else cuda_events
        self.events = bool(use) and self.device.is_cuda
        self.seconds = float("nan")

    def __enter__(self):
        import warp as wp

        wp.synchronize_device(self.device)
        if self.events:
            self._e0 = self.device.stream.record_event(wp.Event(self.device, enable_timing=True))
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        import warp as wp

        if self.events:
            e1 = self.device.stream.record_event(wp.Event(self.device, enable_timing=True))
            self.seconds = 1e-3 * wp.get_event_elapsed_time(self._e0, e1)
        else:
            wp.synchronize_device(self.device)
            self.seconds = time.perf_counter() - self._t0
        return False


def time_call(fn: Callable[[], Any], device=None, repeat: int = 1, warmup: int = 0, stat: str = "mean", cuda_events: bool | None = None) -> float:
    """Seconds per call of ``fn()`` after ``warmup`` untimed calls.

    ``stat="mean"``: one bracket around ``repeat`` back-to-back calls (launches overlap as they do
    in a run), divided by ``repeat``. ``"median"`` / ``"min"``: each call bracketed alone, the
    median or the best of ``repeat``. ``cuda_events``: as :class:`timer` (default: ``--cuda-events``).
    """
    for _ in range(warmup):
        fn()
    if stat == "mean":
        with timer(device, cuda_events) as t:
            for _ in range(repeat):
                fn()
        return t.seconds / repeat
    times = []
    for _ in range(repeat):
        with timer(device, cuda_events) as t:
            fn()
        times.append(t.seconds)
    if stat == "median":
        import numpy as np

        return float(np.median(times))
    if stat == "min":
        return float(min(times))
    raise ValueError(f"stat must be mean, median or min, got {stat!r}")


# ------------------------------------------------------------------ errors


def rel_rms(a, b) -> float:
    """Relative RMS difference |a - b| / |b| over all entries (float64)."""
    import numpy as np

    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.sqrt(np.sum((a - b) ** 2) / np.sum(b**2)))


# ------------------------------------------------------------------ provenance


def _git(*args: str) -> str | None:
    try:
        r = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() if r.returncode == 0 else None


def git_commit(short: bool = False) -> str | None:
    """HEAD of the repository this file lives in (None outside a git checkout)."""
    return _git("rev-parse", "--short", "HEAD") if short else _git("rev-parse", "HEAD")


def git_dirty(*paths: str, untracked: bool = False) -> bool | None:
    """Whether tracked files (below ``paths``, default all) differ from HEAD, or with ``untracked``
    also whether files git does not track lie there; None without git."""
    out = _git("status", "--porcelain", f"--untracked-files={'normal' if untracked else 'no'}", "--", *paths)
    return None if out is None else bool(out)


def provenance(device=None, args=None, **extra) -> dict:
    """Where a figure came from: commit, device, Warp, Python, date, command line, arguments."""
    import numpy as np
    import warp as wp

    meta: dict[str, Any] = {"commit": git_commit(), "dirty": git_dirty()}
    if device is not None:
        d = wp.get_device(device)
        meta.update(device=d.name, alias=d.alias)
        if d.is_cuda:
            try:  # extras: never let them cost the figures
                meta["sm_arch"] = int(d.arch)
                meta["cuda_driver"] = ".".join(map(str, wp.get_cuda_driver_version() or ())) or None
                meta["cuda_toolkit"] = ".".join(map(str, wp.get_cuda_toolkit_version() or ())) or None
            except Exception:  # noqa: BLE001
                pass
    meta.update(
        warp=wp.config.version,
        python=platform.python_version(),
        numpy=np.__version__,
        host=platform.node(),
        platform=platform.platform(),
        date=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        command=" ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
    )
    if args is not None:
        meta["args"] = {k: v for k, v in vars(args).items() if not callable(v)}
    if _EVENTS["on"]:
        meta["timing"] = "CUDA events"
    meta.update(extra)
    return meta


def _jsonable(v):
    """numpy scalars and arrays, paths and sets as plain JSON values."""
    if hasattr(v, "tolist"):
        return v.tolist()
    if isinstance(v, (Path, set, tuple)):
        return str(v) if isinstance(v, Path) else list(v)
    raise TypeError(f"not JSON serialisable: {type(v).__name__}")


def write_json(path, rows: list, meta: dict, indent: int = 1, **sections) -> dict | None:
    """Write ``{"meta": meta, "rows": rows, **sections}`` to ``path`` (nothing when ``path`` is None)."""
    if not path:
        return None
    data = {"meta": meta, "rows": rows, **sections}
    Path(path).write_text(json.dumps(data, indent=indent, default=_jsonable) + "\n")
    return data


# ------------------------------------------------------------------ the printed table


@dataclass
class Column:
    """One column of :func:`print_table`: a title, a row key (or a function of the row), a format
    spec (``".3f"``, ``"d"``, ``""``; or a function of the value) and the least width. A missing
    value (None or no such key) prints as ``missing``. Numeric formats and functions align right,
    text left (``align`` "left" / "right" says otherwise)."""

    title: str
    key: str | Callable[[dict], Any]
    fmt: str | Callable[[Any], str] = ""
    width: int = 0
    missing: str = ""
    align: str = "auto"

    def cell(self, row: dict) -> str:
        v = self.key(row) if callable(self.key) else row.get(self.key)
        if v is None:
            return self.missing
        if callable(self.fmt):
            return self.fmt(v)
        return format(v, self.fmt)

    @property
    def right(self) -> bool:
        if self.align != "auto":
            return self.align == "right"
        return callable(self.fmt) or (bool(self.fmt) and self.fmt[-1] in "bdefgnx%")


class Table:
    """A table printed row by row (for long runs: each row as soon as it is measured), with the
    columns' own widths; :func:`print_table` sizes them to the rows instead."""

    def __init__(self, columns: list[Column], widths: list[int] | None = None, file=None):
        self.columns = columns
        self.widths = widths or [max(len(c.title), c.width) for c in columns]
        self.file = file
        self._started = False

    def _line(self, cells) -> str:
        return "  ".join(s.rjust(w) if c.right else s.ljust(w) for s, w, c in zip(cells, self.widths, self.columns)).rstrip()

    def header(self) -> str:
        return "\n".join([self._line([c.title for c in self.columns]), self._line(["-" * w for w in self.widths])])

    def line(self, row: dict) -> str:
        return self._line([c.cell(row) for c in self.columns])

    def row(self, row: dict):
        """Print one row (the header first), flushed."""
        if not self._started:
            print(self.header(), file=self.file)
            self._started = True
        print(self.line(row), file=self.file, flush=True)


def format_table(rows: list[dict], columns: list[Column]) -> str:
    """The rows as an aligned text table: a header, a rule, one line per row."""
    widths = [max([len(c.title), c.width] + [len(c.cell(r)) for r in rows]) for c in columns]
    t = Table(columns, widths)
    return "\n".join([t.header(), *map(t.line, rows)])


def print_table(rows: list[dict], columns: list[Column], title: str | None = None, file=None):
    """Print :func:`format_table` (under ``title``), flushed."""
    if title:
        print(title, file=file)
    print(format_table(rows, columns), file=file, flush=True)
