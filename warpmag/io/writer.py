"""What a frame writer is: the :class:`Frame` every writer takes, the :class:`Header` it is
opened with, the :class:`Writer` base and the registry of formats.

A format is one subclass that names itself in its class line::

    class WriterVTK(Writer, format="vtk", suffix=".pvd"):
        description = "ParaView"

        def __init__(self, path, header): ...        # open the output
        def write_frame(self, frame): ...             # one Frame
        def close(self): ...                          # finish it

``__init_subclass__`` enters the class in :data:`FORMATS` under its name and suffixes, so the
command line (``warpmag export --format``) and :func:`warpmag.io.export` offer it with nothing
else to change. A writer is used as a context manager: leaving the ``with`` block closes it, or
on an error calls :meth:`Writer.abort` (which closes too, unless the writer says otherwise).
"""

from __future__ import annotations

import json
import os
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

__all__ = ["Frame", "Header", "Writer", "FORMATS", "UnknownFormat", "writer_class", "format_of", "scene_overrides"]


@dataclass(frozen=True)
class Frame:
    """One frame of a trajectory: the one thing every writer's ``write_frame`` takes.

    A run builds it from its :class:`warpmag.state.Snapshot` (:meth:`from_snapshot`); an export
    reads it back from a trajectory (``warpmag.io.h5md.read_frame`` / ``iter_frames``). Arrays are
    in particle-id order. What does not change over a run (the semi-axes, the scene) is in the
    :class:`Header` the writer was opened with, not here.
    """

    index: int
    """The frame's number in its trajectory (0, 1, ...): USD's time code, VTK's file number.
    A writer that appends (H5MD) writes frames in the order given and ignores it."""
    step: int
    time: float
    """Simulation time [s]."""
    positions: np.ndarray
    """Centres [m], (N, 3)."""
    orientations: np.ndarray
    """Quaternions (x, y, z, w), body to world, (N, 4)."""
    moments: np.ndarray
    """Magnetic moments [A m^2], (N, 3)."""

    @classmethod
    def from_snapshot(cls, snap, index: int) -> Frame:
        """The frame of a run's :class:`warpmag.state.Snapshot` (its arrays, not copies)."""
        return cls(index=int(index), step=int(snap.step), time=float(snap.time), positions=snap.positions, orientations=snap.orientations, moments=snap.moments)


def scene_overrides(run_info: Mapping) -> dict:
    """The run's ``-o`` overrides from its settings (``scene_overrides``, JSON text; {} if none)."""
    raw = run_info.get("scene_overrides", "{}")
    return json.loads(raw.decode("utf-8") if isinstance(raw, bytes) else str(raw))


@dataclass
class Header:
    """What a writer is opened with: what a run does not change.

    A run builds it from its model and scene; an export reads it from the trajectory
    (``warpmag.io.h5md.read_header``).
    """

    semi_axes: np.ndarray
    """Semi-axes (a, b, c) [m], (N, 3), in particle-id order."""
    scene_text: str | None = None
    """The scene's TOML source (``None``: the run's scene is not known)."""
    run_info: dict = field(default_factory=dict)
    """The run's settings (seed, particles, dt, device, scene_overrides, ...): H5MD's
    ``/parameters/run`` attributes."""
    source: str | os.PathLike | None = None
    """The trajectory the frames are read from, as given (``None`` while a run writes them)."""

    @property
    def particle_count(self) -> int:
        return len(self.semi_axes)

    def scene(self):
        """The validated :class:`warpmag.scene.Scene` of ``scene_text`` with the run's overrides,
        or ``None`` without a scene text (``SceneError`` naming ``source`` if it does not validate)."""
        if self.scene_text is None:
            return None
        from ..scene import parse_scene

        path = "<string>" if self.source is None else str(self.source)
        return parse_scene(self.scene_text, path=path, overrides=scene_overrides(self.run_info) or None)


FORMATS: dict[str, type[Writer]] = {}
"""Every registered writer by format name, in the order they were defined."""


class UnknownFormat(ValueError):
    """A format name or file suffix that no registered writer has (the message lists those that are)."""


class Writer(ABC):
    """A frame writer: opened on a path with the run's :class:`Header`, fed :class:`Frame`\\ s
    by ``write_frame``, finished by ``close``.

    Class attributes (``format`` and ``suffixes`` from the class line's keywords)::

        format        the name (``warpmag export --format NAME``)
        suffixes      the file suffixes it writes, lower case, the first the usual one;
                      ``warpmag export --out FILE`` picks the writer by FILE's suffix
        description   who reads it, for the command line's help
        whole_file    True: the output is the one file at ``path``, so ``export`` writes it under
                      a temporary name beside it and renames it into place when complete (an
                      interrupted export leaves nothing); False: the writer writes more than
                      that file and orders its writes itself (VTK's frames, then its .pvd)

    A subclass's constructor takes ``(path, header)`` and keyword options of its own
    (``WriterUSD``'s ``fps``); :meth:`options` names them.
    """

    format: ClassVar[str]
    suffixes: ClassVar[tuple[str, ...]]
    description: ClassVar[str] = ""
    whole_file: ClassVar[bool] = True

    def __init_subclass__(cls, format: str | None = None, suffix: str | tuple[str, ...] = (), **kwargs):
        super().__init_subclass__(**kwargs)
        if format is None:  # a base for other writers, not a format
            return
        suffixes = (suffix,) if isinstance(suffix, str) else tuple(suffix)
        if not suffixes or any(not s.startswith(".") or s != s.lower() for s in suffixes):
            raise ValueError(f"writer {cls.__name__}: suffix must be one or more lower-case '.ext', not {suffix!r}")
        for name, other in FORMATS.items():
            if _same_class(other, cls):
                continue
            clash = sorted(set(suffixes) & set(other.suffixes))
            if name == format or clash:
                what = f"format {format!r}" if name == format else f"suffix {', '.join(clash)}"
                raise ValueError(f"writer {cls.__module__}.{cls.__qualname__}: {what} is already {other.__module__}.{other.__qualname__}'s")
        cls.format = format
        cls.suffixes = suffixes
        FORMATS[format] = cls

    def __init__(self, path, header: Header):
        self.path = Path(path)
        self.header = header

    @property
    def particle_count(self) -> int:
        return self.header.particle_count

    @abstractmethod
    def write_frame(self, frame: Frame) -> None:
        """Write one frame."""

    @abstractmethod
    def close(self) -> None:
        """Finish the output and release it (a second call does nothing)."""

    def abort(self) -> None:
        """Release the output after an error (the ``with`` block raised): by default ``close``.
        A writer whose finished output would claim frames it lacks (VTK's .pvd) overrides it."""
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()

    @classmethod
    def options(cls) -> tuple[str, ...]:
        """The keyword options the constructor takes besides ``path`` and ``header``."""
        import inspect

        params = list(inspect.signature(cls.__init__).parameters.values())[3:]
        return tuple(p.name for p in params if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))


def _same_class(a: type, b: type) -> bool:
    """The same class defined again (a module reloaded), which replaces its registration."""
    return (a.__module__, a.__qualname__) == (b.__module__, b.__qualname__)


def format_of(path) -> str | None:
    """The format whose writer writes ``path``'s suffix (any case), or ``None``."""
    suffix = Path(path).suffix.lower()
    return next((name for name, cls in FORMATS.items() if suffix in cls.suffixes), None)


def writer_class(format: str | None = None, path=None) -> type[Writer]:
    """The writer of ``format``, or (``format`` None) of ``path``'s suffix; with both, ``path``
    must have one of the format's suffixes.

    Raises:
        UnknownFormat: no such format, a suffix no writer writes, or one the format does not.
    """
    if format is None:
        format = format_of(path) if path is not None else None
        if format is None:
            allowed = ", ".join(f"{s} ({name})" for name, cls in FORMATS.items() for s in cls.suffixes)
            raise UnknownFormat(f"'{path}': cannot tell the format from the extension '{Path(str(path)).suffix}'; allowed: {allowed}")
    cls = FORMATS.get(format)
    if cls is None:
        raise UnknownFormat(f"format {format!r}: unknown; the formats are {', '.join(FORMATS)}")
    if path is not None and Path(path).suffix.lower() not in cls.suffixes:
        raise UnknownFormat(f"'{path}': the extension must be {', '.join(cls.suffixes)} for format {format}")
    return cls
