"""The events type every part of evgrasp passes around."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

#: NumPy structured dtype of one event, the layout of ``.npy`` recordings.
EVENT_DTYPE = np.dtype([("t", "<i8"), ("x", "<i2"), ("y", "<i2"), ("p", "u1")])


@dataclass(frozen=True, eq=False)
class Events:
    """A time-ordered batch of DVS events.

    ``t`` is int64 microseconds, ``x``/``y`` int16 pixel coordinates with a top-left origin,
    ``p`` uint8 polarity (1 = ON). ``sensor_size`` is ``(width, height)``.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    p: np.ndarray
    sensor_size: tuple[int, int]
    camera: str = ""

    def __post_init__(self) -> None:
        n = len(self.t)
        if not (len(self.x) == len(self.y) == len(self.p) == n):
            raise ValueError("t, x, y and p must have the same length")
        object.__setattr__(self, "t", np.asarray(self.t, dtype=np.int64))
        object.__setattr__(self, "x", np.asarray(self.x, dtype=np.int16))
        object.__setattr__(self, "y", np.asarray(self.y, dtype=np.int16))
        object.__setattr__(self, "p", np.asarray(self.p, dtype=np.uint8))
        object.__setattr__(self, "sensor_size", (int(self.sensor_size[0]), int(self.sensor_size[1])))

    @property
    def width(self) -> int:
        return self.sensor_size[0]

    @property
    def height(self) -> int:
        return self.sensor_size[1]

    def __len__(self) -> int:
        return len(self.t)

    def __getitem__(self, index: slice | np.ndarray) -> Events:
        """Index or slice all fields at once (a slice is a view, no copy)."""
        return Events(self.t[index], self.x[index], self.y[index], self.p[index],
                      self.sensor_size, self.camera)

    def slice_time(self, t_start_us: int, t_end_us: int) -> Events:
        """Events with ``t_start_us <= t < t_end_us``, found by binary search (needs sorted t)."""
        i0, i1 = np.searchsorted(self.t, [t_start_us, t_end_us], side="left")
        return self[int(i0):int(i1)]

    def to_structured(self) -> np.ndarray:
        """A structured array with fields ``t, x, y, p`` (:data:`EVENT_DTYPE`)."""
        out = np.empty(len(self), dtype=EVENT_DTYPE)
        out["t"], out["x"], out["y"], out["p"] = self.t, self.x, self.y, self.p
        return out

    @classmethod
    def empty(cls, sensor_size: tuple[int, int], camera: str = "") -> Events:
        z = np.zeros(0)
        return cls(z, z, z, z, sensor_size, camera)

    @classmethod
    def concat(cls, parts: Iterable[Events]) -> Events:
        """Concatenate batches of one recording (same sensor) in order."""
        parts = list(parts)
        if not parts:
            raise ValueError("nothing to concatenate")
        first = parts[0]
        return cls(np.concatenate([e.t for e in parts]), np.concatenate([e.x for e in parts]),
                   np.concatenate([e.y for e in parts]), np.concatenate([e.p for e in parts]),
                   first.sensor_size, first.camera)

    def equals(self, other: Events) -> bool:
        """Same events, event for event (sensor size included, camera name ignored)."""
        return (self.sensor_size == other.sensor_size and len(self) == len(other)
                and bool(np.array_equal(self.t, other.t) and np.array_equal(self.x, other.x)
                         and np.array_equal(self.y, other.y) and np.array_equal(self.p, other.p)))
