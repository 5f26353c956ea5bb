"""Window-by-window encoding of an event stream, with state carried across pushes."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from evgrasp.encode import kernels
from evgrasp.encode.config import EncoderConfig
from evgrasp.errors import EvgraspError
from evgrasp.events import Events

Frames = tuple[np.ndarray, np.ndarray, np.ndarray]

#: frames one kernel call writes at most (bounds memory however long an empty gap is). 8 made
#: the kernel alone 6-11 % faster (the batch stays in cache) but `evgrasp encode` 10 % slower
#: (every batch costs the frames writer HDF5 calls), so it stays 64
MAX_FRAMES_PER_CALL = 64


class StreamEncoder:
    """Turns a time-ordered event stream into frames, one per window, as the windows complete.

    ``push`` returns the windows that the pushed events completed (an event at or after a
    window's end completes it); ``flush`` closes the rest at the end of the stream. Feeding a
    stream in chunks of any size gives byte-identical frames to feeding it whole.
    """

    def __init__(self, cfg: EncoderConfig, sensor_size: tuple[int, int]):
        self.cfg = cfg
        self.sensor_size = (int(sensor_size[0]), int(sensor_size[1]))
        w, h = self.sensor_size
        if w <= 0 or h <= 0:
            raise EvgraspError(f"sensor size must be positive, not {w} x {h}")
        n_pix = w * h
        n_slots = cfg.open_windows
        ch = {name: i for i, name in enumerate(cfg.channels)}
        self._ch = (ch.get("frequency", -1), ch.get("sae", -1), ch.get("lif", -1))
        self._state = np.zeros(4, np.int64)
        self._t0_set = cfg.t0_us is not None
        if self._t0_set:
            self._start_at(int(cfg.t0_us))
        self._t_last = np.full(n_pix, kernels.T_NEVER, np.int32)  # widened after 35 minutes
        self._v = np.zeros(n_pix, np.float64)
        self._count = np.zeros((n_slots, n_pix), np.uint32)
        self._touched = np.zeros((n_slots, n_pix + 1), np.int32)
        self._n_touched = np.zeros(n_slots, np.int64)
        self._lut_tanh = kernels.tanh_lut()
        self._lut_sae = kernels.sae_lut(cfg.window_us)
        self._leak_per_us = cfg.lif_leak_per_ms / 1000.0
        self.n_events = 0

    def _start_at(self, t0: int) -> None:
        self._state[kernels.S_T0] = t0
        self._state[kernels.S_WATERMARK] = t0 - 1
        self._t0_set = True

    @property
    def channels(self) -> tuple[str, ...]:
        return self.cfg.channels

    @property
    def t0_us(self) -> int | None:
        """Start of window 0 (the first event's timestamp unless set), None before any event."""
        return int(self._state[kernels.S_T0]) if self._t0_set else None

    @property
    def n_late(self) -> int:
        """Events whose timestamp was below an earlier event's (backward steps)."""
        return int(self._state[kernels.S_LATE])

    @property
    def frames_done(self) -> int:
        """Windows closed so far."""
        return int(self._state[kernels.S_NEXT])

    def _windows_until(self, t_us: int) -> int:
        """How many windows, from the next one to close, end at or before ``t_us``."""
        cfg = self.cfg
        start = int(self._state[kernels.S_T0]) + self.frames_done * cfg.stride_us
        return max(0, (t_us - cfg.window_us - start) // cfg.stride_us + 1)

    def _run(self, t: np.ndarray, x: np.ndarray, y: np.ndarray, stop_t: int,
             max_frames: int) -> Iterator[Frames]:
        cfg = self.cfg
        w, h = self.sensor_size
        n_ch = len(cfg.channels)
        start = 0
        while True:
            close_by = int(t[-1]) if len(t) else stop_t + cfg.window_us - 1
            cap = min(max_frames, self._windows_until(close_by) + 1)
            out = np.empty((cap, n_ch, h * w), np.uint8)
            out_t = np.empty(cap, np.int64)
            start, n_out = kernels.encode_chunk(
                t, x, y, start, stop_t, self._state, self._t_last, self._v, self._count,
                self._touched, self._n_touched, out, out_t, w, h, cfg.window_us, cfg.stride_us,
                *self._ch, self._leak_per_us, cfg.lif_weight, cfg.lif_threshold,
                cfg.lif_reset_radius, self._lut_tanh, self._lut_sae)
            if n_out:
                yield (out[:n_out].reshape(n_out, n_ch, h, w), out_t[:n_out].copy(),
                       out_t[:n_out] + cfg.window_us)
            if n_out == cap:
                continue
            if start == len(t):
                break
            self._widen()  # the kernel stopped before a window ending past int32 time

    def _widen(self) -> None:
        """Switch ``t_last`` to int64 (the stream now spans more than ``T32_LIMIT`` us)."""
        if self._t_last.dtype == np.int64:
            raise EvgraspError("event timestamps span more than 2**62 us")
        self._t_last = self._t_last.astype(np.int64)

    def _check_pixels(self, x: np.ndarray, y: np.ndarray) -> None:
        w, h = self.sensor_size
        if x.min() >= 0 and y.min() >= 0 and x.max() < w and y.max() < h:
            return
        bad = int(np.flatnonzero((x < 0) | (x >= w) | (y < 0) | (y >= h))[0])
        raise EvgraspError(f"event {self.n_events + bad}: pixel ({int(x[bad])}, {int(y[bad])}) "
                           f"outside the {w} x {h} sensor")

    def iter_push(self, events: Events, max_frames: int = MAX_FRAMES_PER_CALL) -> Iterator[Frames]:
        """Like :meth:`push`, in batches of at most ``max_frames`` frames (bounded memory)."""
        if tuple(events.sensor_size) != self.sensor_size:
            raise EvgraspError(f"events of a {events.width} x {events.height} sensor pushed to an "
                               f"encoder for {self.sensor_size[0]} x {self.sensor_size[1]}")
        if len(events) == 0:
            return
        if not self._t0_set:
            self._start_at(int(events.t[0]))
        t = np.ascontiguousarray(events.t)
        x = np.ascontiguousarray(events.x)
        y = np.ascontiguousarray(events.y)
        self._check_pixels(x, y)
        try:
            yield from self._run(t, x, y, np.iinfo(np.int64).min, max_frames)
        finally:
            self.n_events += len(t)

    def iter_flush(self, t_end_us: int | None = None,
                   max_frames: int = MAX_FRAMES_PER_CALL) -> Iterator[Frames]:
        """Like :meth:`flush`, in batches of at most ``max_frames`` frames."""
        if not self._t0_set:
            return
        stop = int(self._state[kernels.S_WATERMARK]) + 1 if t_end_us is None else int(t_end_us)
        empty = np.zeros(0, np.int64)
        yield from self._run(empty, empty.astype(np.int16), empty.astype(np.int16), stop, max_frames)

    def push(self, events: Events) -> Frames:
        """Frames (n, C, H, W) uint8 and windows (n,) of the windows these events completed."""
        return _join(self.iter_push(events), len(self.channels), self.sensor_size)

    def flush(self, t_end_us: int | None = None) -> Frames:
        """Close the open windows at the end of the stream.

        Every window starting before ``t_end_us`` is closed (default: just after the latest
        event, so the last window is the last one that starts at or before that event).
        """
        return _join(self.iter_flush(t_end_us), len(self.channels), self.sensor_size)


def _join(batches: Iterator[Frames], n_ch: int, sensor_size: tuple[int, int]) -> Frames:
    parts = list(batches)
    if not parts:
        w, h = sensor_size
        return (np.zeros((0, n_ch, h, w), np.uint8), np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(parts) == 1:
        return parts[0]
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))  # type: ignore[return-value]


def encode_events(events: Events, cfg: EncoderConfig) -> Frames:
    """Encode a whole in-memory batch: every window from t0 to the last event."""
    enc = StreamEncoder(cfg, events.sensor_size)
    first = enc.push(events)
    last = enc.flush()
    return _join(iter([first, last]), len(cfg.channels), events.sensor_size)
