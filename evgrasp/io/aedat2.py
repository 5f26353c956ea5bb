"""AEDAT 2.0 (jAER) with the DAVIS address layout, decoded by a Numba kernel over big blocks.

Layout (docs/formats.md): big-endian uint32 address + 32-bit timestamp (jAER writes an int32;
read as uint32 and unwrapped across wraps). Address bit 31 set = APS/IMU sample, bit 10 set =
external input event (both skipped and counted); bits 30-22 raw y, 21-12 raw x, 11 polarity.
jAER's origin is bottom-left with x mirrored, so top-left coordinates are ``x = W-1-raw_x``,
``y = H-1-raw_y``.
"""

from __future__ import annotations

import itertools
import os
import re
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from evgrasp.errors import EvgraspError, FormatError
from evgrasp.events import Events
from evgrasp.io._kernels import decode_davis_aedat2
from evgrasp.io.base import Recording, event_columns, parse_size_line, sensor_from_name

MAGIC = b"#!AER-DAT2.0"
_RAW = np.dtype([("a", ">u4"), ("t", ">u4")])
_MAX_HEADER_LINE = 1 << 20
#: jAER chip class our writer names for a sensor size
_CHIPS = {(346, 260): "eu.seebetter.ini.chips.davis.Davis346B",
          (240, 180): "eu.seebetter.ini.chips.davis.DAVIS240C"}
_TEXT = re.compile(rb"[^\x00-\x08\x0a-\x0c\x0e-\x1f]*")


def read_header(path: Path, f) -> tuple[list[str], int]:
    """The ``#`` lines (decoded, without ``#`` and line end) and the offset of the first event.

    A header line must be text up to its newline: an event whose first byte happens to be ``#``
    (raw y 140-143) is followed by binary bytes and ends the header.
    """
    lines = []
    while True:
        start = f.tell()
        line = f.readline(_MAX_HEADER_LINE)
        if not line.startswith(b"#") or _TEXT.fullmatch(line.rstrip(b"\r\n")) is None:
            f.seek(start)
            return lines, start
        if not line.endswith(b"\n") and len(line) == _MAX_HEADER_LINE:
            raise FormatError(path, "header line longer than 1 MiB", start)
        lines.append(line[1:].rstrip(b"\r\n").decode("utf-8", "replace"))
        if not line.endswith(b"\n"):
            return lines, f.tell()


def _header_value(lines: list[str], key: str) -> str | None:
    key = key.lower()
    for line in lines:
        name, sep, value = line.partition(":")
        if sep and name.strip().lower() == key:
            return value.strip()
    return None


class Aedat2Recording(Recording):
    """A jAER AEDAT 2.0 file of a DAVIS346 or DAVIS240 (chip named in the ``AEChip`` line)."""

    format = "aedat2"

    def __init__(self, path: str | os.PathLike):
        path = Path(path)
        with open(path, "rb") as f:
            lines, self.data_start = read_header(path, f)
        chip = _header_value(lines, "AEChip")
        size_line = _header_value(lines, "evgrasp-sensor-size")
        if size_line:
            size = parse_size_line(path, size_line)
        elif chip is None:
            raise FormatError(path, "AEDAT 2.0 header has no '# AEChip:' line, so the sensor "
                                    "and its address layout are unknown")
        else:
            size = sensor_from_name(chip)
            if size not in _CHIPS:
                raise FormatError(path, f"unsupported AEChip {chip!r} (only DAVIS346 and "
                                        "DAVIS240 address layouts are known)")
        if not (0 < size[0] <= 1024 and 0 < size[1] <= 512):
            raise FormatError(path, f"sensor {size[0]}x{size[1]} does not fit the DAVIS layout")
        camera = _header_value(lines, "evgrasp-camera") or (chip or "").rsplit(".", 1)[-1]
        offset = _header_value(lines, "evgrasp-t-offset-us") or "0"
        try:
            self.t_offset_us = int(offset)
        except ValueError:
            raise FormatError(path, f"bad evgrasp-t-offset-us header line {offset!r}") from None
        self.header_lines = lines
        super().__init__(path, size, camera)

    def _chunks(self, max_events: int) -> Iterator[Events]:
        width, height = self.sensor_size
        buf = bytearray(max_events * _RAW.itemsize)
        raw = np.frombuffer(buf, dtype=np.uint8)
        prev_raw, has_prev, wrap_us = 0, False, self.t_offset_us
        pos = self.data_start
        with open(self.path, "rb") as f:
            f.seek(pos)
            while True:
                got = f.readinto(buf)
                n = got // _RAW.itemsize
                if n:
                    t, x, y, p = event_columns(n)
                    src = np.empty(n, np.int64)
                    k, n_aps, n_ext, wraps, prev_raw, wrap_us = decode_davis_aedat2(
                        raw, n, width, height, prev_raw, has_prev, wrap_us, t, x, y, p, src)
                    has_prev = has_prev or k > 0
                    self.stats["skipped_non_polarity"] += n_aps
                    self.stats["skipped_external"] += n_ext
                    self.stats["timestamp_wraps"] += wraps

                    def offset_of(i: int, block: int = pos, src: np.ndarray = src) -> int:
                        return block + int(src[i]) * _RAW.itemsize

                    if k:
                        yield self._events(t[:k], x[:k], y[:k], p[:k], offset_of)
                    pos += n * _RAW.itemsize
                if got < len(buf):
                    if got % _RAW.itemsize:
                        self._warn_dropped(pos, got % _RAW.itemsize, "file ends inside an event")
                    break


def write_aedat2(path: Path, chunks: Iterable[Events], sensor_size: tuple[int, int],
                 camera: str) -> int:
    """Write jAER AEDAT 2.0 with the DAVIS layout (timestamps relative to the first event).

    The first event's absolute time goes into a ``# evgrasp-t-offset-us:`` header line (jAER
    ignores it) so that a round trip keeps absolute timestamps; a gap of 2^31 us (35.8 min) or
    more between two events cannot be stored and is refused.
    """
    width, height = sensor_size
    if not (0 < width <= 1024 and 0 < height <= 512):
        raise EvgraspError(f"{path}: a {width}x{height} sensor does not fit AEDAT 2.0's DAVIS "
                           "address layout (at most 1024x512)")
    chunks = iter(chunks)
    first = next((c for c in chunks if len(c)), None)
    t0 = int(first.t[0]) if first is not None else 0
    name = " ".join((camera or "").split())
    lines = ["#!AER-DAT2.0", "# This is a raw AE data file created by evgrasp",
             "# Data format is int32 address, int32 timestamp (8 bytes total), repeated for "
             "each event", "# Timestamps tick is 1 us"]
    if (width, height) in _CHIPS:
        lines.append(f"# AEChip: {_CHIPS[(width, height)]}")
    lines += [f"# evgrasp-sensor-size: {width}x{height}", f"# evgrasp-camera: {name}",
              f"# evgrasp-t-offset-us: {t0}", "#End Of ASCII Header"]
    total, last_t = 0, t0
    with open(path, "wb") as f:
        f.write(("\r\n".join(lines) + "\r\n").encode("utf-8"))
        for chunk in itertools.chain([first] if first is not None else [], chunks):
            if not len(chunk):
                continue
            steps = np.diff(chunk.t, prepend=last_t)
            if np.abs(steps).max() >= 1 << 31:
                raise EvgraspError(f"{path}: a time step of 2^31 us or more cannot be stored in "
                                   "AEDAT 2.0's 32-bit timestamps")
            last_t = int(chunk.t[-1])
            raw = np.empty(len(chunk), dtype=_RAW)
            raw["a"] = ((((height - 1) - chunk.y.astype(np.uint32)) << 22)
                        | (((width - 1) - chunk.x.astype(np.uint32)) << 12)
                        | ((chunk.p != 0).astype(np.uint32) << 11))
            raw["t"] = (chunk.t - t0) & 0xFFFFFFFF
            f.write(raw.tobytes())
            total += len(chunk)
    return total
