"""AEDAT 4.0 (DV): our own streaming reader and writer.

Reading: the IOHeader and its infoNode give the event stream (the first of type ``EVTS``), the
sensor size and the camera; the packets are walked in file order from the end of the header
to the data table (or EOF), packets of other streams (frames, IMU, triggers) are skipped
unread. Consecutive event packets are taken in groups of about ``GROUP_BYTES`` compressed
bytes; one thread of a small pool reads, decompresses (``lz4``, or ``zstandard`` where
installed) and parses a group's packets and copies their 16-byte Event structs into the group's
columns with one Numba ``nogil`` kernel that checks them in the same pass, at most two groups
per thread ahead of the consumer. The consumer checks the step from one group into the next and
hands the groups out in file order as chunks of at most ``max_events`` (views, no copy).
Handing over a group instead of each packet cut the threads' GIL and wake-up traffic: 20-30 %
faster on 2 cores.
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
#: compressed bytes of event packets decoded in one go by one thread (at least one packet);
#: at most two groups per thread are in flight ahead of the consumer
GROUP_BYTES = 2 << 20
#: a larger packet is damage (DV's hold at most a few MB): refused before it is read
MAX_PACKET_BYTES = 256 << 20
#: a packet that decompresses to more than this is refused (LZ4 expands up to 255x)
MAX_UNPACKED_BYTES = 1 << 30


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
        self._last_t = None
        with open(self.path, "rb") as f:
            fd = f.fileno()
            unpack = _Unpacker(self, fd, decompress)
            pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None
            pending: deque[tuple[Future | None, tuple]] = deque()
            group: list[tuple[int, int]] = []
            group_bytes = 0
            walk_error = None

            def submit() -> None:
                nonlocal group, group_bytes
                if group:
                    pending.append((pool.submit(unpack.group, group) if pool
                                    else _done(unpack.group, group), ("group",)))
                    group, group_bytes = [], 0

            try:
                try:
                    for item in self._walk(fd):
                        if item[0] == "packet":
                            group.append(item[1:])
                            group_bytes += item[2]
                            if group_bytes >= GROUP_BYTES:
                                submit()
                        else:
                            submit()
                            pending.append((None, item))
                        while len(pending) > 2 * self.threads:
                            yield from self._handle(*pending.popleft(), max_events)
                    submit()
                except FormatError as exc:  # a damaged packet header ahead of the consumer:
                    submit()                # the packets before it come first, and their errors
                    walk_error = exc
                while pending:
                    yield from self._handle(*pending.popleft(), max_events)
                if walk_error is not None:
                    raise walk_error
            finally:
                if pool:
                    pool.shutdown(wait=True, cancel_futures=True)

    def _handle(self, future: Future | None, item: tuple, max_events: int) -> Iterator[Events]:
        """Consume one group of packets (or a walk item) in file order."""
        if future is None:
            kind, offset, n_bytes, what = item
            if kind == "dropped":
                self._warn_dropped(offset, n_bytes, what)
            else:
                warnings.warn(f"{self.path} (byte {offset}): {what}", RecoveryWarning,
                              stacklevel=3)
            return
        g: _Group = future.result()
        t, n = g.columns[0], len(g.columns[0])
        if n and self._last_t is not None:  # the step into the group's first event
            back = self._last_t - int(t[0])
            if back > MAX_BACKWARDS_US:
                raise _too_far_back(self.path, back, 0, g.first_offset)
            if back > 0:
                g.n_back += 1
                g.worst = max(g.worst, back)
        self._count_backwards(g.n_back, g.worst)
        if n:
            self._last_t = int(t[-1])
        for at in range(0, n, max_events):
            yield Events(*(c[at:at + max_events] for c in g.columns), self.sensor_size,
                         self.camera)
        if g.error is not None:
            raise g.error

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


class _Group:
    """The decoded events of consecutive packets, with their checks' counters and the first
    error among them (raised after the events before it are handed out)."""

    def __init__(self, columns: list[np.ndarray], first_offset: int, n_back: int, worst: int,
                 error: FormatError | None):
        self.columns, self.first_offset = columns, first_offset
        self.n_back, self.worst, self.error = n_back, worst, error


class _Unpacker:
    """Reads, decompresses, parses and decodes a group of event packets in one call, so the
    threads hand over a few MB of events at a time rather than one packet."""

    def __init__(self, rec: Aedat4Recording, fd: int, decompress: Callable[[bytes], bytes]):
        self.rec, self.fd, self.decompress = rec, fd, decompress

    def packet(self, offset: int, size: int) -> tuple[bytes, int, int]:
        """One packet's events: ``(flatbuffer, first Event struct, count)``."""
        rec = self.rec
        body = os.pread(self.fd, size, offset + 8)
        if len(body) < size:
            raise FormatError(rec.path, "file shrank while it was read", offset)
        try:
            data = self.decompress(body)
        except Exception as exc:  # lz4/zstandard raise RuntimeError or their own types
            raise FormatError(rec.path, f"corrupt {rec.compression} event packet "
                                        f"({_one_line(exc)})", offset) from None
        start, n = event_packet(rec.path, data, offset)
        return data, start, n

    def group(self, packets: list[tuple[int, int]]) -> _Group:
        rec = self.rec
        width, height = rec.sensor_size
        parts, error = [], None
        for offset, size in packets:
            try:
                parts.append((*self.packet(offset, size), offset))
            except FormatError as exc:
                error = exc
                break
        columns = event_columns(sum(n for _, _, n, _ in parts))
        filled, steps_back, largest = 0, 0, 0
        last, has_last = 0, False
        for data, start, n, offset in parts:
            bad, n_back, worst, worst_i, last_n = decode_events_aedat4(
                event_words(data, start, n), width, height, last, has_last, *columns, filled)
            if bad >= 0:
                event = np.frombuffer(data, fmt.EVENT_STRUCT, 1, start + 16 * bad)[0]
                error = FormatError(rec.path, f"event at ({event['x']}, {event['y']}) is outside "
                                              f"the {width}x{height} sensor (event {bad} of the "
                                              "packet)", offset)
                break
            if worst > MAX_BACKWARDS_US:
                error = _too_far_back(rec.path, int(worst), int(worst_i), offset)
                break
            steps_back += int(n_back)
            largest = max(largest, int(worst))
            if n:
                last, has_last = int(last_n), True
            filled += n
        return _Group([c[:filled] for c in columns], packets[0][0], steps_back, largest, error)


def _too_far_back(path, back: int, index: int, offset: int) -> FormatError:
    return FormatError(path, f"timestamp goes back by {back} us (more than {MAX_BACKWARDS_US} "
                             f"us allowed; event {index} of the packet)", offset)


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
