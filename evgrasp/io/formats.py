"""The event-file formats: the one table that every command's reader, writer, extension list and
help text comes from.

``info``, ``predict`` and ``stream`` open a file with the reader of the format its magic line
names (:func:`evgrasp.io.open_recording`); ``convert`` writes the format its extension names
(:func:`evgrasp.io.write_recording`, :data:`WRITE_EXTENSIONS`); ``encode DIR`` takes every file
with one of :data:`READ_EXTENSIONS` (so it encodes everything ``convert`` can write). A new
format is one :class:`EventFormat` in :data:`REGISTRY`. Readers and writers are imported only
when used, so this module (and every help text made from it) stays light.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from evgrasp.utils import join_or

if TYPE_CHECKING:
    from evgrasp.io.base import Recording


@dataclass(frozen=True)
class EventFormat:
    """One event-file format.

    ``name`` is what :func:`~evgrasp.io.detect_format` returns and ``Recording.format`` holds;
    ``extensions`` are the names it is written as and taken from a directory by, the usual one
    first; ``magic`` is how a file of it starts; ``reader`` (a :class:`Recording` class) and
    ``writer`` (``write(path, chunks, sensor_size, camera[, module])``) are ``"module:name"``
    references, None where the format cannot be read or written; ``writer_names_module``: the
    writer takes the writing program's name (AEDAT 4.0's ``originalModuleName``).
    """

    name: str
    title: str
    extensions: tuple[str, ...]
    magic: bytes
    reader: str | None
    writer: str | None
    description: str = ""
    writer_names_module: bool = False

    @property
    def readable(self) -> bool:
        return self.reader is not None

    @property
    def writable(self) -> bool:
        return self.writer is not None

    @property
    def extension(self) -> str:
        """The usual extension (the one named in messages)."""
        return self.extensions[0]

    def reader_class(self) -> type[Recording]:
        """The :class:`Recording` subclass that reads this format (imported now)."""
        if self.reader is None:
            raise ValueError(f"{self.name} files cannot be read")
        return _load(self.reader)

    def writer_function(self) -> Callable[..., int]:
        """The function that writes this format (imported now)."""
        if self.writer is None:
            raise ValueError(f"{self.name} files cannot be written")
        return _load(self.writer)


def _load(reference: str):
    module, _, name = reference.partition(":")
    return getattr(importlib.import_module(module), name)


#: every format evgrasp knows, in the order help texts list them
REGISTRY: tuple[EventFormat, ...] = (
    EventFormat("aedat2", "AEDAT 2.0", (".aedat", ".aedat2"), b"#!AER-DAT2.0",
                "evgrasp.io.aedat2:Aedat2Recording", "evgrasp.io.aedat2:write_aedat2"),
    EventFormat("aedat3", "AEDAT 3.1", (".aedat3",), b"#!AER-DAT3.1",
                "evgrasp.io.aedat3:Aedat3Recording", "evgrasp.io.aedat3:write_aedat3"),
    EventFormat("aedat4", "AEDAT 4.0", (".aedat4",), b"#!AER-DAT4.0",
                "evgrasp.io.aedat4:Aedat4Recording", "evgrasp.io.aedat4:write_aedat4",
                writer_names_module=True),
    EventFormat("npy", ".npy", (".npy",), b"\x93NUMPY",
                "evgrasp.io.npy:NpyRecording", "evgrasp.io.npy:write_npy",
                description="structured array (with a .npy.json sidecar)"),
)
BY_NAME: dict[str, EventFormat] = {f.name: f for f in REGISTRY}
#: names of every format, in registry order
FORMAT_NAMES: tuple[str, ...] = tuple(BY_NAME)
#: extensions of the recordings taken from a directory (every readable format's)
READ_EXTENSIONS: tuple[str, ...] = tuple(e for f in REGISTRY if f.readable for e in f.extensions)
#: output extension -> name of the format written there
WRITE_EXTENSIONS: dict[str, str] = {e: f.name for f in REGISTRY if f.writable
                                    for e in f.extensions}


def get_format(name: str) -> EventFormat:
    """The registered format called ``name`` (``"aedat2"``, ...)."""
    return BY_NAME[name]


def readable_titles() -> str:
    """The readable formats for a help text: ``"AEDAT 2.0/3.1/4.0 or .npy"`` (titles that share
    their first word are written once, versions joined by ``/``)."""
    groups: list[list[str]] = []
    for f in REGISTRY:
        if not f.readable:
            continue
        family, _, version = f.title.rpartition(" ")
        if family and groups and groups[-1][0] == family:
            groups[-1].append(version)
        else:
            groups.append([family, version] if family else ["", f.title])
    return join_or(f"{family} {'/'.join(versions)}" if family else versions[0]
                   for family, *versions in groups)


def output_choices() -> str:
    """The output extensions for a message: ``".aedat for AEDAT 2.0, .aedat3, .aedat4 or .npy"``
    (each writable format's usual extension, explained where it does not spell the format)."""
    return join_or(f.extension if f.name in f.extension else f"{f.extension} for {f.title}"
                   for f in REGISTRY if f.writable)


def output_descriptions() -> str:
    """What each output extension writes: ``".aedat/.aedat2 = AEDAT 2.0, ..."``."""
    return ", ".join(f"{'/'.join(f.extensions)} = {f.description or f.title}"
                     for f in REGISTRY if f.writable)
