"""AEDAT 3.1 (cAER / libcaer): little-endian packets, polarity packets decoded by a Numba
kernel.

Each packet is a 28-byte header (int16 type, int16 source, int32 eventSize, eventTSOffset,
eventTSOverflow, eventCapacity, eventNumber, eventValid) and ``eventCapacity * eventSize``
bytes. Polarity events (type 1, 8 bytes): uint32 data (bit 0 valid, 1 polarity, 2-16 y,
17-31 x) + int32 timestamp; full time = ``(eventTSOverflow << 31) | timestamp`` (docs/formats.md).
Packets of several polarity events are decoded together, so per-packet Python work is small.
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
from evgrasp.io._kernels import decode_polarity_aedat3
from evgrasp.io.base import Rebatcher, Recording, event_columns, parse_size_line, sensor_from_name

MAGIC = b"#!AER-DAT3.1"
END_HEADER = b"#!END-HEADER"
_PACKET = struct.Struct("<hhiiiiii")
POLARITY = 1
#: events per packet that our writer uses
PACKET_EVENTS = 1 << 16


def read_header(path: Path, f) -> tuple[list[str], int]:
    """Header lines (without ``#``) up to ``#!END-HEADER``, and the offset of the first packet."""
    lines = []
    while True:
        start = f.tell()
        line = f.readline(1 << 20)
        if not line.startswith(b"#"):
            raise FormatError(path, "AEDAT 3.1 header ends without a '#!END-HEADER' line", start)
        if line.rstrip(b"\r\n") == END_HEADER:
            return lines, f.tell()
        lines.append(line[1:].rstrip(b"\r\n").decode("utf-8", "replace"))


class Aedat3Recording(Recording):
    """A cAER AEDAT 3.1 file; size from our ``#evgrasp-sensor-size`` line or the source name."""

    format = "aedat3"

    def __init__(self, path: str | os.PathLike):
        path = Path(path)
        with open(path, "rb") as f:
            lines, self.data_start = read_header(path, f)
        fields: dict[str, str] = {}
        sources: list[str] = []
        for line in lines:
            key, sep, value = line.partition(":")
            if sep:
                fields[key.strip().lower()] = value.strip()
                if re.fullmatch(r"Source \d+", key.strip()):
                    sources.append(value.strip())
        if fields.get("format", "RAW").upper() != "RAW":
            raise FormatError(path, f"AEDAT 3.1 format {fields['format']!r} is not supported "
                                    "(only RAW)")
        camera = fields.get("evgrasp-camera") or (sources[0] if sources else "")
        size = None
        if "evgrasp-sensor-size" in fields:
            size = parse_size_line(path, fields["evgrasp-sensor-size"])
        else:
            size = next((s for s in map(sensor_from_name, sources) if s), None)
        if size is None:
            raise FormatError(path, f"cannot tell the sensor size from the sources {sources} "
                                    "(known: DAVIS346, DAVIS240)")
        self.file_size = path.stat().st_size
        super().__init__(path, size, camera)

    def _packets(self, f) -> Iterator[tuple[int, int, int, int, int]]:
        """(offset, type, source, overflow, events present) of each packet; polarity payloads
        are left for the caller to read, everything else is skipped here."""
        pos = self.data_start
        f.seek(pos)
        while pos < self.file_size:
            head = f.read(_PACKET.size)
            if len(head) < _PACKET.size:
                self._warn_dropped(pos, len(head), "file ends inside a packet header")
                return
            etype, source, esize, ts_offset, overflow, capacity, number, _valid = \
                _PACKET.unpack(head)
            if esize <= 0 or capacity < 0 or not 0 <= number <= capacity or overflow < 0:
                raise FormatError(self.path, f"corrupt packet header (type {etype}, size {esize}, "
                                             f"capacity {capacity}, number {number})", pos)
            body = pos + _PACKET.size
            if etype == POLARITY and (esize != 8 or ts_offset != 4):
                raise FormatError(self.path, f"polarity packet with {esize}-byte events and "
                                             f"timestamp offset {ts_offset} (want 8 and 4)", pos)
            end = body + capacity * esize
            whole = number if end <= self.file_size else min(number, (self.file_size - body) // esize)
            if etype == POLARITY:
                yield pos, etype, source, overflow, whole
                f.seek(end)
            else:
                self.stats["skipped_non_polarity"] += whole
                f.seek(end)
            if end > self.file_size:
                kept_end = body + whole * esize if etype == POLARITY else pos
                self._warn_dropped(kept_end, self.file_size - kept_end, "file ends inside a packet")
                return
            pos = end

    def _chunks(self, max_events: int) -> Iterator[Events]:
        batcher = Rebatcher(max_events)
        pending: list[tuple[np.ndarray, int, int]] = []  # (raw pairs, overflow, file offset)
        n_pending = 0
        source = None
        with open(self.path, "rb") as f, open(self.path, "rb") as payload:
            for pos, _etype, src, overflow, whole in self._packets(f):
                if source is None:
                    source = src
                if src != source:
                    self.stats["skipped_other_source"] = \
                        self.stats.get("skipped_other_source", 0) + whole
                    continue
                payload.seek(pos + _PACKET.size)
                raw = np.fromfile(payload, dtype="<u4", count=2 * whole)
                pending.append((raw, overflow, pos + _PACKET.size))
                n_pending += whole
                if n_pending >= max_events:
                    yield from self._decode(pending, batcher)
                    pending, n_pending = [], 0
            yield from self._decode(pending, batcher)
        for block in batcher.flush():  # already checked in _decode
            yield Events(*block, self.sensor_size, self.camera)

    def _decode(self, pending: list[tuple[np.ndarray, int, int]],
                batcher: Rebatcher) -> Iterator[Events]:
        if not pending:
            return
        words = np.concatenate([r for r, _, _ in pending]) if len(pending) > 1 else pending[0][0]
        counts = np.array([len(r) // 2 for r, _, _ in pending], dtype=np.int64)
        overflows = np.array([o for _, o, _ in pending], dtype=np.int64)
        n = len(words) // 2
        t, x, y, p = event_columns(n)
        src = np.empty(n, np.int64)
        k, n_invalid = decode_polarity_aedat3(words, counts, overflows, t, x, y, p, src)
        self.stats["skipped_invalid"] += int(n_invalid)
        starts = np.array([o for _, _, o in pending], dtype=np.int64)
        ends = np.cumsum(counts)

        def offset_of(i: int) -> int:
            e = int(src[i])
            packet = int(np.searchsorted(ends, e, side="right"))
            return int(starts[packet]) + 8 * (e - int(ends[packet] - counts[packet]))

        t, x, y, p = t[:k], x[:k], y[:k], p[:k]
        self._events(t, x, y, p, offset_of)  # checks coordinates and time over the whole block
        for block in batcher.add(t, x, y, p):
            yield Events(*block, self.sensor_size, self.camera)


def write_aedat3(path: Path, chunks: Iterable[Events], sensor_size: tuple[int, int],
                 camera: str) -> int:
    """Write cAER AEDAT 3.1: polarity packets of up to :data:`PACKET_EVENTS` events."""
    width, height = sensor_size
    if width > 0x8000 or height > 0x8000:
        raise EvgraspError(f"{path}: sensor {width}x{height} too large for AEDAT 3.1")
    name = " ".join((camera or "evgrasp").split())
    header = ["#!AER-DAT3.1", "#Format: RAW", f"#Source 1: {name}",
              f"#evgrasp-sensor-size: {width}x{height}", f"#evgrasp-camera: {name}",
              END_HEADER.decode()]
    total = 0
    with open(path, "wb") as f:
        f.write(("\r\n".join(header) + "\r\n").encode("utf-8"))
        for chunk in chunks:
            if not len(chunk):
                continue
            if int(chunk.t.min()) < 0:
                raise EvgraspError(f"{path}: AEDAT 3.1 cannot store negative timestamps")
            raw = np.empty(2 * len(chunk), dtype="<u4")
            raw[0::2] = ((chunk.x.astype(np.uint32) << 17) | (chunk.y.astype(np.uint32) << 2)
                         | ((chunk.p != 0).astype(np.uint32) << 1) | 1)
            raw[1::2] = (chunk.t & 0x7FFFFFFF).astype(np.uint32)
            overflow = chunk.t >> 31
            # a packet has one overflow value: cut where it changes and every PACKET_EVENTS
            cuts = np.flatnonzero(np.diff(overflow)) + 1
            edges = np.unique(np.concatenate([[0], cuts, np.arange(0, len(chunk), PACKET_EVENTS),
                                              [len(chunk)]]))
            for a, b in zip(edges[:-1].tolist(), edges[1:].tolist(), strict=True):
                n = b - a
                f.write(_PACKET.pack(POLARITY, 1, 8, 4, int(overflow[a]), n, n, n))
                f.write(raw[2 * a:2 * b].tobytes())
            total += len(chunk)
    return total
