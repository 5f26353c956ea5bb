"""The encoder's parameters (docs/encoding.md), recorded as attributes of every frames file."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from evgrasp.channels import CHANNELS
from evgrasp.errors import EvgraspError


def parse_channels(value: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """Channel names from ``"frequency,sae"`` or a sequence; unknown or repeated names are errors."""
    if isinstance(value, str):
        names = [c.strip() for c in value.split(",") if c.strip()]
    else:
        names = [str(c.decode() if isinstance(c, bytes) else c).strip() for c in value]
    if not names:
        raise EvgraspError("no channel given (choose from " + ", ".join(CHANNELS) + ")")
    for name in names:
        if name not in CHANNELS:
            raise EvgraspError(f"unknown channel {name!r} (choose from {', '.join(CHANNELS)})")
    if len(set(names)) != len(names):
        raise EvgraspError(f"channel given twice in {','.join(names)}")
    return tuple(names)


def _as_int(name: str, value: Any) -> int:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise EvgraspError(f"{name} must be an integer, not {value!r}") from None
    if not np.isfinite(f) or f != int(f):
        raise EvgraspError(f"{name} must be a whole number of microseconds, not {value!r}")
    return int(f)


def _as_float(name: str, value: Any) -> float:
    try:
        f = float(value)
    except (TypeError, ValueError):
        raise EvgraspError(f"{name} must be a number, not {value!r}") from None
    if not np.isfinite(f):
        raise EvgraspError(f"{name} must be finite, not {value!r}")
    return f


@dataclass(frozen=True)
class EncoderConfig:
    """What the encoder computes: windows, channels and LIF parameters.

    Window k covers ``[t0 + k*stride, t0 + k*stride + window)`` in microseconds; ``stride_us``
    defaults to ``window_us`` (and is stored resolved, so ``from_attrs(to_attrs())`` round-trips);
    ``t0_us`` defaults to the first event's timestamp. Invalid values raise :class:`EvgraspError`.
    """

    window_us: int = 20_000
    stride_us: int | None = None
    t0_us: int | None = None
    channels: tuple[str, ...] = CHANNELS
    lif_leak_per_ms: float = 0.02
    lif_weight: float = 1.0
    lif_threshold: float = 1.2
    lif_reset_radius: int = 2

    def __post_init__(self) -> None:
        window = _as_int("window", self.window_us)
        stride = window if self.stride_us is None else _as_int("stride", self.stride_us)
        if window <= 0:
            raise EvgraspError(f"window must be positive, not {self.window_us} us")
        if stride <= 0:
            raise EvgraspError(f"stride must be positive, not {self.stride_us} us")
        t0 = None if self.t0_us is None else _as_int("start time", self.t0_us)
        leak = _as_float("LIF leak", self.lif_leak_per_ms)
        weight = _as_float("LIF weight", self.lif_weight)
        threshold = _as_float("LIF threshold", self.lif_threshold)
        radius = _as_int("LIF reset radius", self.lif_reset_radius)
        if leak < 0:
            raise EvgraspError(f"LIF leak must not be negative, not {leak}")
        if radius < 0:
            raise EvgraspError(f"LIF reset radius must not be negative, not {radius}")
        for name, value in (("window_us", window), ("stride_us", stride), ("t0_us", t0),
                            ("channels", parse_channels(self.channels)),
                            ("lif_leak_per_ms", leak), ("lif_weight", weight),
                            ("lif_threshold", threshold), ("lif_reset_radius", radius)):
            object.__setattr__(self, name, value)

    @property
    def open_windows(self) -> int:
        """How many windows can hold one timestamp at once: ``ceil(window / stride)``."""
        return -(-self.window_us // self.stride_us)

    def to_attrs(self) -> dict[str, Any]:
        """Plain JSON- and HDF5-storable values; ``t0_us`` only when it was set."""
        attrs: dict[str, Any] = {f.name: getattr(self, f.name) for f in fields(self)}
        attrs["channels"] = list(self.channels)
        if self.t0_us is None:
            del attrs["t0_us"]
        return attrs

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any]) -> EncoderConfig:
        """Rebuild from :meth:`to_attrs` output or a frames file's attributes (other keys ignored)."""
        names = {f.name for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in attrs.items():
            if key not in names:
                continue
            if isinstance(value, np.ndarray):
                value = value.tolist()
            elif isinstance(value, np.generic):
                value = value.item()
            if key == "channels":
                value = tuple(value) if not isinstance(value, (str, bytes)) else (value,)
            kwargs[key] = value
        return cls(**kwargs)
