"""Run output and trajectory files: one :class:`Writer` interface for every format.

* ``writer``: :class:`Frame`, :class:`Header`, the :class:`Writer` base and the registry
  ``FORMATS`` (format name -> writer class);
* ``h5md``: format ``h5md`` (.h5, .h5md), the run's trajectory; its readers (whole, one frame,
  frame by frame, the header); the checkpoints;
* ``usd``: format ``usd`` (.usdc, .usd, .usda) for Blender, Houdini, Omniverse and usdview;
* ``gsd``: format ``gsd`` (.gsd) for OVITO, HOOMD-blue and MDAnalysis;
* ``vtk``: format ``vtk`` (.pvd and its .vtu frames) for ParaView.

A run writes its frames through :class:`~warpmag.io.h5md.WriterH5MD`; :func:`export` reads a
trajectory back through the H5MD readers and feeds them to any registered writer. A new format
is one new file here holding one ``Writer`` subclass (``class WriterX(Writer, format="x",
suffix=".x")``): this package imports every module in it whose name does not start with an
underscore, so the class registers itself and ``warpmag export`` offers it. Importing the
package loads no optional library (USD, gsd): each writer imports its own when it opens a file.
"""

from __future__ import annotations

import importlib
import os
import pkgutil
from contextlib import closing
from pathlib import Path

from .h5md import frame_indices, iter_frames, read_header
from .writer import FORMATS, Frame, Header, UnknownFormat, Writer, format_of, writer_class

__all__ = ["export", "Frame", "Header", "Writer", "FORMATS", "UnknownFormat", "writer_class", "format_of"]

for _module in pkgutil.iter_modules(__path__):
    if not _module.name.startswith("_"):
        importlib.import_module(f"{__name__}.{_module.name}")


def export(h5_path, out_path, format: str | None = None, frames=None, progress: bool = False, **options) -> Path:
    """Convert an H5MD filings trajectory to another format, one frame at a time.

    Args:
        h5_path: H5MD file in warpmag's layout.
        out_path: Output file; its suffix picks the format unless ``format`` is given (then it
            must be one of that format's suffixes).
        format: A name in ``FORMATS`` (``usd``, ``gsd``, ``vtk``, ``h5md``, ...).
        frames: Frame indices to write (default all; negative count from the end); each keeps
            its index (USD's time code, VTK's file number).
        progress: Show a progress bar over the frames (tqdm, on stderr).
        options: The writer's own keyword options (``Writer.options()``: ``fps`` for USD).

    A format that writes one file (``Writer.whole_file``) is written under a temporary name
    beside ``out_path`` and renamed into place when complete, so an interrupted export leaves
    no half-written file.

    Returns:
        The output path.

    Raises:
        UnknownFormat: no writer for ``format`` or for ``out_path``'s suffix.
        ValueError: ``out_path`` is the trajectory itself.
    """
    out_path = Path(out_path)
    cls = writer_class(format, out_path)
    if out_path.exists() and os.path.samefile(h5_path, out_path):
        raise ValueError(f"'{out_path}': is the trajectory being exported")
    header = read_header(h5_path)
    indices = frame_indices(h5_path, frames)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    target = out_path.with_name(out_path.stem + ".partial" + out_path.suffix) if cls.whole_file else out_path
    try:
        with cls(target, header, **options) as writer, closing(iter_frames(h5_path, indices)) as it:
            if progress:
                from tqdm import tqdm

                it = tqdm(it, total=len(indices), desc=f"exporting {Path(h5_path).name}", unit="frame", dynamic_ncols=True, mininterval=0.5)
            for frame in it:
                writer.write_frame(frame)
        if target != out_path:
            os.replace(target, out_path)
    except BaseException:
        if target != out_path:
            target.unlink(missing_ok=True)
        raise
    return out_path
