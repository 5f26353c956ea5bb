"""AEDAT 4.0 (DV): read through iniVation's dv-processing, written by our own encoder.

Reading: dv-processing decompresses the packets (LZ4/ZSTD) and parses the flatbuffers in C++;
we only re-batch its event stores into :class:`~evgrasp.events.Events` chunks and check them.
Its own exceptions (corrupt or truncated packets) become :class:`~evgrasp.errors.FormatError`.
Writing: dv-processing's Python API takes events one at a time, so :func:`write_aedat4` builds
the container itself with NumPy and the ``lz4`` package (see :mod:`._aedat4_format`).
"""

from __future__ import annotations

import os
import re
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path

import lz4.frame
import numpy as np

from evgrasp.errors import EvgraspError, FormatError
from evgrasp.events import Events
from evgrasp.io import _aedat4_format as fmt
from evgrasp.io._kernels import copy_fields
from evgrasp.io.base import Recording
from evgrasp.utils import atomic_output

MAGIC = b"#!AER-DAT4.0"
#: the IOHeader length follows the magic line "#!AER-DAT4.0\r\n"
_HEADER_START = len(MAGIC) + 2
#: events per packet we write: 512 KiB of Event structs before compression
PACKET_EVENTS = 1 << 15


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
    """Write an AEDAT 4.0 file (one LZ4 event stream, with a data table); the event count.

    Our own vectorised encoder (:mod:`evgrasp.io._aedat4_format`): the events are copied into
    packets of at most :data:`PACKET_EVENTS` 16-byte structs, each packet is one LZ4 frame, and
    the FileDataTable at the end lets DV and dv-processing seek by time. The file appears at
    ``path`` only when complete.
    """
    info = fmt.info_xml(sensor_size, camera or "evgrasp", "evgrasp")
    header = fmt.io_header(info, -1)
    packet = np.zeros(fmt.EVENT_PACKET_HEAD + fmt.EVENT_STRUCT.itemsize * PACKET_EVENTS,
                      np.uint8)
    records = packet[fmt.EVENT_PACKET_HEAD:].view(fmt.EVENT_STRUCT)
    view = memoryview(packet)
    entries: list[tuple[int, int, int, int, int, int]] = []
    total, filled, last_t = 0, 0, None
    with atomic_output(path, force=True) as tmp, open(tmp, "wb") as f:
        f.write(fmt.MAGIC_LINE + header)
        position = len(fmt.MAGIC_LINE) + len(header)

        def flush(n: int) -> None:
            nonlocal position
            packet[:fmt.EVENT_PACKET_HEAD] = np.frombuffer(fmt.event_packet_head(n), np.uint8)
            body = _compress(view[:fmt.EVENT_PACKET_HEAD + fmt.EVENT_STRUCT.itemsize * n])
            f.write(struct.pack("<ii", 0, len(body)))
            f.write(body)
            entries.append((0, len(body), position + 8, n, int(records["t"][0]),
                            int(records["t"][n - 1])))
            position += 8 + len(body)

        for chunk in chunks:
            n = len(chunk)
            if not n:
                continue
            t = chunk.t
            if (last_t is not None and int(t[0]) < last_t) or bool((t[1:] < t[:-1]).any()):
                # DV keeps events in time order and refuses steps back in time
                raise EvgraspError(f"{path}: AEDAT 4.0 needs non-decreasing timestamps; "
                                   "sort the events first")
            last_t = int(t[-1])
            done = 0
            while done < n:
                take = min(n - done, PACKET_EVENTS - filled)
                out = records[filled:filled + take]
                out["t"] = t[done:done + take]
                out["x"] = chunk.x[done:done + take]
                out["y"] = chunk.y[done:done + take]
                out["p"] = chunk.p[done:done + take] != 0
                filled += take
                done += take
                if filled == PACKET_EVENTS:
                    flush(filled)
                    filled = 0
            total += n
        if filled:
            flush(filled)
        f.write(_compress(fmt.data_table(entries)))
        f.seek(len(fmt.MAGIC_LINE))
        f.write(fmt.io_header(info, position))
    return total


def _compress(data) -> bytes:
    """One LZ4 frame as DV writes them: 64 KiB linked blocks, no checksums, no content size."""
    return lz4.frame.compress(data, compression_level=0, block_size=lz4.frame.BLOCKSIZE_MAX64KB,
                              block_linked=True, content_checksum=False, store_size=False)
