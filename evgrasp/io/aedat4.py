"""AEDAT 4.0 (DV): our own streaming reader and writer.

Reading: the IOHeader and its infoNode give the event stream (the first of type ``EVTS``), the
sensor size and the camera; the packets are walked in file order from the end of the header
to the data table (or EOF), packets of other streams (frames, IMU, triggers) are skipped
unread. Event packets are decompressed (``lz4``, or ``zstandard`` where installed) and parsed
on a small thread pool, at most a few MB ahead of the consumer; one Numba ``nogil`` kernel
copies the 16-byte Event structs into the chunk's columns and checks them in the same pass.
Without ``zstandard``, ZSTD files are read through iniVation's dv-processing instead.
Writing: :mod:`evgrasp.io.aedat4_writer` (re-exported here).
"""

from __future__ import annotations

import os
import re
import struct
import warnings
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor

import lz4.frame
import numpy as np

from evgrasp.errors import FormatError
from evgrasp.events import Events
from evgrasp.io import _aedat4_format as fmt
from evgrasp.io._aedat4_read import event_packet, event_words, read_header
from evgrasp.io._kernels import copy_fields, decode_events_aedat4
from evgrasp.io.aedat4_writer import PACKET_EVENTS, write_aedat4  # noqa: F401 (public here too)
from evgrasp.io.base import MAX_BACKWARDS_US, Recording, RecoveryWarning, event_columns
from evgrasp.utils import usable_cores

MAGIC = b"#!AER-DAT4.0"
#: compressed bytes read ahead of the consumer, at most (at least one packet is always read)
READ_AHEAD_BYTES = 4 << 20
#: a larger packet is damage (DV's hold at most a few MB): refused before it is read
MAX_PACKET_BYTES = 256 << 20
#: a packet that decompresses to more than this is refused (LZ4 expands up to 255x)
MAX_UNPACKED_BYTES = 1 << 30
#: a chunk's first allocation; it doubles up to ``max_events`` when that is larger
_FIRST_CAPACITY = 1 << 20


def _decompressor(compression: int) -> Callable[[bytes], bytes] | None:
    """The function that turns a packet body into its flatbuffer; None: not available here."""
    if compression == 0:
        return bytes
    if compression in (1, 2):
        return _lz4_frame
    try:
        import zstandard
    except ImportError:
        return None
    return lambda body: zstandard.ZstdDecompressor().decompressobj().decompress(body)


def _lz4_frame(body: bytes) -> bytes:
    """One LZ4 frame decompressed. ``lz4.frame.decompress`` guesses twice the input size and
    reallocates when DV's frames (no content size) turn out larger; giving ``max_length``
    up front is about 20 % faster. The loop covers frames that expand more than that."""
    context = lz4.frame.create_decompression_context()
    parts, view, room, total = [], memoryview(body), 4 * len(body) + (64 << 10), 0
    while True:
        out, used, eof = lz4.frame.decompress_chunk(context, view, max_length=room)
        parts.append(out)
        view = view[used:]
        total += len(out)
        if eof:
            return parts[0] if len(parts) == 1 else b"".join(parts)
        if not out and not used:
            raise ValueError("LZ4 frame ends early")
        if total > MAX_UNPACKED_BYTES:
            raise ValueError(f"LZ4 frame expands to more than {MAX_UNPACKED_BYTES} bytes")
        room *= 2


class Aedat4Recording(Recording):
    """An AEDAT 4.0 file; size and camera name come from its event stream's description.

    ``threads`` decompress and parse packets in parallel (default: the usable cores; 1 reads
    on the calling thread). ``stats["skipped_other_streams"]`` counts the packets skipped.
    """

    format = "aedat4"

    def __init__(self, path: str | os.PathLike, threads: int | None = None):
        self.header = read_header(path)
        super().__init__(path, self.header.sensor_size, self.header.camera)
        self.compression = self.header.compression_name
        self.threads = max(1, int(threads)) if threads else usable_cores()

    def _chunks(self, max_events: int) -> Iterator[Events]:
        self.stats["skipped_other_streams"] = 0
        decompress = _decompressor(self.header.compression)
        if decompress is None:
            yield from _dv_processing_chunks(self, max_events)
            return
        sink = _ChunkSink(self, max_events)
        with open(self.path, "rb") as f:
            fd = f.fileno()

            def job(offset: int, size: int) -> tuple[bytes, int, int, int]:
                body = os.pread(fd, size, offset + 8)
                if len(body) < size:
                    raise FormatError(self.path, "file shrank while it was read", offset)
                try:
                    data = decompress(body)
                except Exception as exc:  # lz4/zstandard raise RuntimeError or their own types
                    raise FormatError(self.path, f"corrupt {self.compression} event packet "
                                                 f"({_one_line(exc)})", offset) from None
                start, n = event_packet(self.path, data, offset)
                return data, start, n, offset

            pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
            pending: deque[tuple[Future | None, tuple]] = deque()
            ahead = 0
            walk_error = None
            try:
                try:
                    for item in self._walk(fd):
                        future = None
                        if item[0] == "packet":
                            future = (pool.submit(job, *item[1:]) if pool
                                      else _done(job, *item[1:]))
                            ahead += item[2]
                        pending.append((future, item))
                        while pending and (len(pending) > 2 * self.threads
                                           or ahead > READ_AHEAD_BYTES):
                            ahead -= yield from self._handle(*pending.popleft(), sink)
                except FormatError as exc:  # a damaged packet header ahead of the consumer:
                    walk_error = exc        # the packets before it come first, and their errors
                while pending:
                    yield from self._handle(*pending.popleft(), sink)
                if walk_error is not None:
                    raise walk_error
            finally:
                if pool:
                    pool.shutdown(wait=True, cancel_futures=True)
        yield from sink.flush()

    def _handle(self, future: Future | None, item: tuple, sink: _ChunkSink):
        """Consume one walk item in file order; returns the compressed bytes it held."""
        if future is None:
            kind, offset, n_bytes, what = item
            if kind == "dropped":
                self._warn_dropped(offset, n_bytes, what)
            else:
                warnings.warn(f"{self.path} (byte {offset}): {what}", RecoveryWarning,
                              stacklevel=3)
            return 0
        yield from sink.add(*future.result())
        return item[2]

    def _walk(self, fd: int) -> Iterator[tuple]:
        """("packet", offset, size) per event packet in file order, then a ("dropped" |
        "missing", offset, bytes, what) item where the file is cut short."""
        h = self.header
        end, table, pos = h.file_size, h.data_table_position, h.data_start
        if 0 <= table < h.data_start:
            raise FormatError(self.path, f"data table position {table} lies inside the header",
                              len(fmt.MAGIC_LINE))
        stop = table if 0 <= table <= end else end
        while pos < stop:
            if pos + 8 > stop:
                if stop < end:
                    raise FormatError(self.path, f"packet header runs into the data table at "
                                                 f"byte {table}", pos)
                yield "dropped", pos, end - pos, "file ends inside a packet header"
                return
            stream, size = struct.unpack("<ii", os.pread(fd, 8, pos))
            if stream < 0 or not 0 <= size <= MAX_PACKET_BYTES:
                raise FormatError(self.path, f"corrupt packet header (stream {stream}, size "
                                             f"{size})", pos)
            if pos + 8 + size > stop:
                if stop < end:
                    raise FormatError(self.path, f"packet of {size} bytes runs past the data "
                                                 f"table at byte {table}", pos)
                yield "dropped", pos, end - pos, f"file ends inside a packet of {size} bytes"
                return
            if stream == h.stream_id:
                yield "packet", pos, size
            else:
                self.stats["skipped_other_streams"] += 1
            pos += 8 + size
        if table >= end:  # (and not -1) the data table is gone
            yield ("missing", end, 0, f"file ends before its data table (at byte {table}); "
                                      "the recording was cut short, kept all its whole packets")


def _done(job: Callable, *args) -> Future:
    """Run ``job`` now, as a finished Future (the one-thread path)."""
    future: Future = Future()
    try:
        future.set_result(job(*args))
    except FormatError as exc:
        future.set_exception(exc)
    return future


class _ChunkSink:
    """Fill chunk columns packet by packet (converted and checked by one kernel pass) and
    hand out chunks of exactly ``max_events`` (the last one shorter)."""

    def __init__(self, rec: Aedat4Recording, max_events: int):
        self.rec, self.max_events = rec, max_events
        self.capacity = min(max_events, _FIRST_CAPACITY)
        self.columns = event_columns(self.capacity)
        self.filled = 0
        self.last_t, self.has_last = 0, False


    def add(self, data: bytes, start: int, n: int, offset: int) -> Iterator[Events]:
        rec = self.rec
        width, height = rec.sensor_size
        words = event_words(data, start, n)
        done = 0
        while done < n:
            if self.filled == self.capacity:  # only below max_events: grow
                self.capacity = min(self.max_events, 2 * self.capacity)
                grown = event_columns(self.capacity)
                for new, old in zip(grown, self.columns, strict=True):
                    new[:self.filled] = old[:self.filled]
                self.columns = grown
            take = min(n - done, self.capacity - self.filled)
            bad, n_back, worst, worst_i, last = decode_events_aedat4(
                words[2 * done:2 * (done + take)], width, height, self.last_t, self.has_last,
                *self.columns, self.filled)
            if bad >= 0:
                event = np.frombuffer(data, fmt.EVENT_STRUCT, 1, start + 16 * (done + bad))[0]
                raise FormatError(rec.path, f"event at ({event['x']}, {event['y']}) is outside "
                                            f"the {width}x{height} sensor (event {done + bad} "
                                            "of the packet)", offset)
            if worst > MAX_BACKWARDS_US:
                raise FormatError(rec.path, f"timestamp goes back by {worst} us (more than "
                                            f"{MAX_BACKWARDS_US} us allowed; event "
                                            f"{done + worst_i} of the packet)", offset)
            if n_back:
                rec.stats["backwards_steps"] += int(n_back)
                rec.stats["max_backwards_us"] = max(rec.stats["max_backwards_us"], int(worst))
            self.last_t, self.has_last = int(last), True
            self.filled += take
            done += take
            if self.filled == self.max_events:
                yield Events(*self.columns, rec.sensor_size, rec.camera)
                self.columns, self.filled = event_columns(self.capacity), 0

    def flush(self) -> Iterator[Events]:
        if self.filled:
            keep = [c[:self.filled] for c in self.columns]
            if 2 * self.filled <= self.capacity:  # do not pin a mostly empty allocation
                keep = [c.copy() for c in keep]
            yield Events(*keep, self.rec.sensor_size, self.rec.camera)
            self.filled = 0


def _dv_processing_chunks(rec: Aedat4Recording, max_events: int) -> Iterator[Events]:
    """The events through dv-processing's MonoCameraRecording (ZSTD without ``zstandard``).

    dv-processing needs the file's data table and cannot be interrupted if a corrupt packet
    makes LZ4/ZSTD loop; our own path has neither limit.
    """
    import dv_processing

    try:
        reader = dv_processing.io.MonoCameraRecording(str(rec.path))
    except (RuntimeError, ValueError, OSError) as exc:
        raise FormatError(rec.path, f"not a readable AEDAT 4.0 file: {_one_line(exc)}") from None
    rec._last_t = None
    out = event_columns(max_events)
    filled = 0
    while True:
        try:
            batch = reader.getNextEventBatch()
        except (RuntimeError, ValueError, OSError, IndexError) as exc:
            raise FormatError(rec.path, f"corrupt AEDAT 4.0 packet after {rec.stats['events']}"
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
                yield rec._events(*out)
                out, filled = event_columns(max_events), 0
    if filled:
        yield rec._events(*(f[:filled] for f in out))


def _one_line(exc: BaseException) -> str:
    # drop dv-processing's "/project/include/...hpp(313): void f() " source location prefix
    text = re.sub(r"^/\S+\(\d+\): .*?\(\) ", "", " ".join(str(exc).split()))
    text = text.split(" Stacktrace:")[0].replace("Error info: ", "")
    return text[:200] or type(exc).__name__
