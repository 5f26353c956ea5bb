"""What every reader shares: the recording interface, re-batching, checks and warnings."""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from evgrasp.errors import FormatError
from evgrasp.events import Events

#: default number of events per chunk
DEFAULT_CHUNK = 1_000_000

#: a step back in time larger than this (1 s) is a damaged file, not sensor jitter
MAX_BACKWARDS_US = 1_000_000
#: jAER/cAER chip or camera names (lower case) -> sensor size (width, height)
KNOWN_SENSORS: dict[str, tuple[int, int]] = {"davis346": (346, 260), "davis240": (240, 180)}


class RecoveryWarning(UserWarning):
    """A damaged part of a file was skipped and reading went on (the message says what)."""


def sensor_from_name(name: str) -> tuple[int, int] | None:
    """The sensor size a chip or camera name implies (case-insensitive), or None."""
    lower = name.lower()
    for key, size in KNOWN_SENSORS.items():
        if key in lower:
            return size
    return None


def parse_size_line(path: str | os.PathLike, value: str) -> tuple[int, int]:
    """The (width, height) of our ``evgrasp-sensor-size: WxH`` header line (AEDAT 2.0 and 3.1)."""
    match = re.fullmatch(r"(\d+)x(\d+)", value.strip())
    if not match:
        raise FormatError(path, f"bad evgrasp-sensor-size header line {value!r}")
    return int(match[1]), int(match[2])


def event_columns(n: int) -> list[np.ndarray]:
    """Empty ``t, x, y, p`` columns for ``n`` events, in the dtypes of :class:`Events`."""
    return [np.empty(n, np.int64), np.empty(n, np.int16), np.empty(n, np.int16),
            np.empty(n, np.uint8)]


def new_stats() -> dict[str, int]:
    """The counters every reader fills while it reads."""
    return {"events": 0, "skipped_non_polarity": 0, "skipped_external": 0,
            "skipped_invalid": 0, "backwards_steps": 0, "max_backwards_us": 0,
            "dropped_bytes": 0, "timestamp_wraps": 0}


class Recording:
    """An event file opened for streaming: metadata now, events chunk by chunk on demand.

    ``chunks()`` starts from the first event on every call and resets :attr:`stats`.
    """

    format: str = ""

    def __init__(self, path: str | os.PathLike, sensor_size: tuple[int, int], camera: str):
        self.path = Path(path)
        self.sensor_size = (int(sensor_size[0]), int(sensor_size[1]))
        self.camera = camera
        self.stats: dict[str, int] = new_stats()

    def chunks(self, max_events: int = DEFAULT_CHUNK) -> Iterator[Events]:
        """Yield the polarity events in file order, at most ``max_events`` per chunk."""
        if max_events < 1:
            raise ValueError("max_events must be at least 1")
        self.stats = new_stats()
        self._last_t: int | None = None
        for chunk in self._chunks(int(max_events)):
            if len(chunk):
                self.stats["events"] += len(chunk)
                yield chunk

    def _chunks(self, max_events: int) -> Iterator[Events]:
        raise NotImplementedError

    def __repr__(self) -> str:
        return (f"<{type(self).__name__} {self.format} {self.path} {self.camera!r} "
                f"{self.sensor_size[0]}x{self.sensor_size[1]}>")

    # helpers for the readers -------------------------------------------------------------

    def _events(self, t: np.ndarray, x: np.ndarray, y: np.ndarray, p: np.ndarray,
                offset_of: Callable[[int], int] | int | None = None) -> Events:
        """Check one decoded block (coordinates, time order) and wrap it as :class:`Events`.

        ``offset_of`` (event index -> byte offset, or the block's offset) lets an error name
        the byte.
        """
        from evgrasp.io._kernels import check_block

        width, height = self.sensor_size
        checks = check_block(t, x, y, width, height, self._last_t or 0, self._last_t is not None)
        return self._accept(t, x, y, p, checks, offset_of)

    def _accept(self, t: np.ndarray, x: np.ndarray, y: np.ndarray, p: np.ndarray,
                checks: tuple, offset_of: Callable[[int], int] | int | None = None,
                bad_xy: tuple[int, int] | None = None) -> Events:
        """Act on the counters of :func:`~evgrasp.io._kernels.check_block` (or of a kernel
        that copied and checked in one pass): raise for a bad event, count the steps back.
        ``bad_xy`` gives the bad event's coordinates when ``x``/``y`` may have wrapped."""
        width, height = self.sensor_size
        bad, n_back, worst, worst_i, last = checks
        if bad >= 0:
            where = offset_of(bad) if callable(offset_of) else offset_of
            bx, by = bad_xy if bad_xy is not None else (int(x[bad]), int(y[bad]))
            raise FormatError(self.path, f"event at ({bx}, {by}) is outside "
                                         f"the {width}x{height} sensor", where)
        if worst > MAX_BACKWARDS_US:
            where = offset_of(worst_i) if callable(offset_of) else offset_of
            raise FormatError(self.path, f"timestamp goes back by {worst} us (more than "
                                         f"{MAX_BACKWARDS_US} us allowed)", where)
        if len(t):
            self._last_t = int(last)
        self._count_backwards(int(n_back), int(worst))
        return Events(t, x, y, p, self.sensor_size, self.camera)

    def _count_backwards(self, n_back: int, worst: int) -> None:
        """Add ``n_back`` steps back in time, the largest of them ``worst`` us, to the stats."""
        if n_back:
            self.stats["backwards_steps"] += n_back
            self.stats["max_backwards_us"] = max(self.stats["max_backwards_us"], worst)

    def _warn_dropped(self, offset: int, n_bytes: int, what: str) -> None:
        self.stats["dropped_bytes"] += n_bytes
        warnings.warn(f"{self.path} (byte {offset}): {what}; dropped {n_bytes} bytes, "
                      f"kept the events before", RecoveryWarning, stacklevel=3)


class Rebatcher:
    """Collect decoded arrays of any size and hand out blocks of at most ``max_events``."""

    def __init__(self, max_events: int):
        self.max_events = max_events
        self.parts: list[tuple[np.ndarray, ...]] = []
        self.n = 0

    def add(self, *arrays: np.ndarray) -> Iterator[tuple[np.ndarray, ...]]:
        if len(arrays[0]):
            self.parts.append(arrays)
            self.n += len(arrays[0])
        while self.n >= self.max_events:
            yield self._take(self.max_events)

    def flush(self) -> Iterator[tuple[np.ndarray, ...]]:
        if self.n:
            yield self._take(self.n)

    def _take(self, n: int) -> tuple[np.ndarray, ...]:
        fields = len(self.parts[0])
        taken, got = [], 0
        while got < n:
            part = self.parts[0]
            need = n - got
            if len(part[0]) <= need:
                taken.append(self.parts.pop(0))
                got += len(part[0])
            else:
                taken.append(tuple(a[:need] for a in part))
                self.parts[0] = tuple(a[need:] for a in part)
                got = n
        self.n -= n
        if len(taken) == 1:
            return tuple(np.ascontiguousarray(a) for a in taken[0])
        return tuple(np.concatenate([t[k] for t in taken]) for k in range(fields))
