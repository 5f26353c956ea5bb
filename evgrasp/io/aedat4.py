"""AEDAT 4.0 (DV) through iniVation's dv-processing: the event stream only.

dv-processing decompresses the packets (LZ4/ZSTD) and parses the flatbuffers in C++; we only
re-batch its event stores into :class:`~evgrasp.events.Events` chunks and check them. Its own
exceptions (corrupt or truncated packets) become :class:`~evgrasp.errors.FormatError`.
"""

from __future__ import annotations

import os
import re
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from evgrasp.errors import EvgraspError, FormatError
from evgrasp.events import Events
from evgrasp.io._kernels import copy_fields
from evgrasp.io.base import Recording

MAGIC = b"#!AER-DAT4.0"
#: the IOHeader length follows the magic line "#!AER-DAT4.0\r\n"
_HEADER_START = len(MAGIC) + 2


def _dv():
    import dv_processing

    return dv_processing


class Aedat4Recording(Recording):
    """An AEDAT 4.0 file; size and camera name come from its event stream's description."""

    format = "aedat4"

    def __init__(self, path: str | os.PathLike):
        reader = self._open(path)
        if not reader.isEventStreamAvailable():
            raise FormatError(path, "AEDAT 4.0 file has no event stream")
        size = reader.getEventResolution()
        if size is None:
            raise FormatError(path, "AEDAT 4.0 event stream does not give the sensor size")
        super().__init__(path, (size[0], size[1]), reader.getCameraName())

    @staticmethod
    def _open(path: str | os.PathLike):
        _check_io_header(path)
        try:
            return _dv().io.MonoCameraRecording(str(path))
        except (RuntimeError, ValueError, OSError) as exc:
            raise FormatError(path, f"not a readable AEDAT 4.0 file: {_one_line(exc)}") from None

    def _chunks(self, max_events: int) -> Iterator[Events]:
        reader = self._open(self.path)
        out = _new_block(max_events)
        filled = 0
        while True:
            try:
                batch = reader.getNextEventBatch()
            except (RuntimeError, ValueError, OSError, IndexError) as exc:
                raise FormatError(self.path, f"corrupt AEDAT 4.0 packet after {self.stats['events']}"
                                             f" events: {_one_line(exc)}") from None
            if batch is None:
                break
            if batch.isEmpty():
                continue
            a = batch.numpy()
            fields = (a["timestamp"], a["x"], a["y"], a["polarity"].view(np.uint8))
            done = 0
            while done < len(a):
                take = min(len(a) - done, max_events - filled)
                filled = copy_fields(*(f[done:done + take] for f in fields), *out, filled)
                done += take
                if filled == max_events:
                    yield self._events(*out)
                    out, filled = _new_block(max_events), 0
        if filled:
            yield self._events(*(f[:filled] for f in out))


def _new_block(n: int) -> tuple[np.ndarray, ...]:
    return np.empty(n, np.int64), np.empty(n, np.int16), np.empty(n, np.int16), np.empty(n, np.uint8)


def _check_io_header(path: str | os.PathLike) -> None:
    """Refuse a damaged IOHeader length ourselves: dv-processing would try to allocate and
    read it (gigabytes for a random value) before failing."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(_HEADER_START + 4)
    if len(head) < _HEADER_START + 4:
        raise FormatError(path, "AEDAT 4.0 file ends inside its header", len(head))
    length = struct.unpack_from("<I", head, _HEADER_START)[0]
    if _HEADER_START + 4 + length > size:
        raise FormatError(path, f"AEDAT 4.0 header of {length} bytes does not fit in the "
                                f"{size}-byte file (truncated or corrupt)", _HEADER_START)


def _one_line(exc: BaseException) -> str:
    # drop dv-processing's "/project/include/...hpp(313): void f() " source location prefix
    text = re.sub(r"^/\S+\(\d+\): .*?\(\) ", "", " ".join(str(exc).split()))
    text = text.split(" Stacktrace:")[0].replace("Error info: ", "")
    return text[:200] or type(exc).__name__


def write_aedat4(path: Path, chunks: Iterable[Events], sensor_size: tuple[int, int],
                 camera: str) -> int:
    """Write an AEDAT 4.0 file (LZ4, one event stream) with dv-processing's MonoCameraWriter."""
    dv = _dv()
    config = dv.io.MonoCameraWriter.EventOnlyConfig(camera or "evgrasp",
                                                    (int(sensor_size[0]), int(sensor_size[1])))
    # MonoCameraWriter aborts the whole process on a name not ending in .aedat4
    dv_path = path.with_name(path.name + ".aedat4")
    writer = dv.io.MonoCameraWriter(str(dv_path), config)
    total, last_t = 0, None
    try:
        try:
            for chunk in chunks:
                if not len(chunk):
                    continue
                if np.any(np.diff(chunk.t) < 0) or (last_t is not None
                                                    and int(chunk.t[0]) < last_t):
                    # DV keeps events in time order and refuses steps back in time
                    raise EvgraspError(f"{path}: AEDAT 4.0 needs non-decreasing timestamps; "
                                       "sort the events first")
                last_t = int(chunk.t[-1])
                store = dv.EventStore()
                push = store.push_back
                for event in zip(chunk.t.tolist(), chunk.x.tolist(), chunk.y.tolist(),
                                 (chunk.p != 0).tolist(), strict=True):
                    push(event)
                writer.writeEvents(store)
                total += len(chunk)
        finally:
            del writer  # the destructor flushes the writer thread and closes the file
        os.replace(dv_path, path)
    finally:
        if dv_path.exists():
            dv_path.unlink()
    return total
