"""AEDAT 4.0 writer: the container built with NumPy and the ``lz4`` package.

dv-processing's Python API takes events one ``push_back`` at a time (about 3 M events/s), so
:func:`write_aedat4` lays out the IOHeader, the LZ4 event packets and the FileDataTable itself
(:mod:`evgrasp.io._aedat4_format`); dv-processing and the ``aedat`` package read the result
event for event (tests/test_io_aedat4_writer.py).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable
from pathlib import Path

import lz4.frame
import numpy as np

from evgrasp.errors import EvgraspError
from evgrasp.events import Events
from evgrasp.io import _aedat4_format as fmt
from evgrasp.utils import atomic_output

#: events per packet we write: 512 KiB of Event structs before compression
PACKET_EVENTS = 1 << 15


def write_aedat4(path: Path, chunks: Iterable[Events], sensor_size: tuple[int, int],
                 camera: str, module: str = "evgrasp") -> int:
    """Write an AEDAT 4.0 file (one LZ4 event stream, with a data table); the event count.

    Our own vectorised encoder (:mod:`evgrasp.io._aedat4_format`): the events are copied into
    packets of at most :data:`PACKET_EVENTS` 16-byte structs, each packet is one LZ4 frame, and
    the FileDataTable at the end lets DV and dv-processing seek by time. ``module`` names the
    writing program (DV's ``originalModuleName``). The file appears at ``path`` only when
    complete.
    """
    info = fmt.info_xml(sensor_size, camera or "evgrasp", module or "evgrasp")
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
