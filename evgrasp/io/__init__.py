"""Event files: AEDAT 2.0 (jAER), 3.1 (cAER), 4.0 (DV) and ``.npy``, streamed in chunks.

>>> rec = open_recording("take1.aedat4")        # reader chosen by the magic line
>>> for chunk in rec.chunks(max_events=1_000_000):
...     ...                                     # evgrasp.events.Events, top-left origin
>>> write_recording("take1.aedat", rec.chunks(), rec.sensor_size, rec.camera)
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from evgrasp.errors import EvgraspError
from evgrasp.events import Events
from evgrasp.io.base import DEFAULT_CHUNK, Recording, RecoveryWarning
from evgrasp.io.detect import detect_format, format_for_output
from evgrasp.io.formats import get_format
from evgrasp.utils import atomic_output

__all__ = ["open_recording", "write_recording", "read_events", "detect_format",
           "Recording", "RecoveryWarning", "DEFAULT_CHUNK"]


def open_recording(path: str | os.PathLike) -> Recording:
    """Open an event file for streaming; the reader is the registered format's
    (:mod:`evgrasp.io.formats`) whose magic line starts the file."""
    return get_format(detect_format(path)).reader_class()(path)


def read_events(path: str | os.PathLike) -> Events:
    """The whole file as one :class:`Events` (for small files and tests)."""
    rec = open_recording(path)
    parts = list(rec.chunks(DEFAULT_CHUNK))
    return Events.concat(parts) if parts else Events.empty(rec.sensor_size, rec.camera)


def write_recording(path: str | os.PathLike, chunks: Iterable[Events] | Events,
                    sensor_size: tuple[int, int], camera: str = "", force: bool = True,
                    module: str = "evgrasp") -> int:
    """Write events to ``path`` in the format its extension names (the registry's
    :data:`~evgrasp.io.formats.WRITE_EXTENSIONS`); returns the event count.

    ``.aedat`` (or ``.aedat2``) = AEDAT 2.0, ``.aedat3`` = 3.1, ``.aedat4`` = 4.0 (time-sorted
    events), ``.npy`` = structured array plus a ``.npy.json`` sidecar with size and camera.
    ``module`` names the writing program where the format has a field for it (AEDAT 4.0's
    ``originalModuleName``). The file appears only when complete (temporary file renamed);
    ``force=False`` refuses an existing file.
    """
    path = Path(path)
    fmt = get_format(format_for_output(path))
    sensor_size = (int(sensor_size[0]), int(sensor_size[1]))
    if isinstance(chunks, Events):
        chunks = [chunks]
    checked = _checked(path, chunks, sensor_size)
    with atomic_output(path, force=force) as tmp:
        write = fmt.writer_function()
        try:
            total = (write(tmp, checked, sensor_size, camera, module) if fmt.writer_names_module
                     else write(tmp, checked, sensor_size, camera))
        except EvgraspError as exc:
            # a writer refusing the events names the file it writes: the temporary one
            if type(exc) is EvgraspError and str(tmp) in str(exc):
                raise EvgraspError(str(exc).replace(str(tmp), str(path))) from None
            raise
        if fmt.name == "npy":
            from evgrasp.io.npy import sidecar_path, write_sidecar

            with atomic_output(sidecar_path(path), force=True) as side:
                write_sidecar(side, sensor_size, camera)
    return total


def _checked(path: Path, chunks: Iterable[Events], sensor_size: tuple[int, int]):
    """Pass the chunks through, refusing events outside the sensor (a file must be readable)."""
    width, height = sensor_size
    for chunk in chunks:
        if len(chunk) and (int(chunk.x.min()) < 0 or int(chunk.x.max()) >= width
                           or int(chunk.y.min()) < 0 or int(chunk.y.max()) >= height):
            raise EvgraspError(f"{path}: events outside the {width}x{height} sensor; "
                               "not written")
        yield chunk
