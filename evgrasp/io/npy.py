"""``.npy`` recordings: one structured array of :data:`~evgrasp.events.EVENT_DTYPE`.

A ``.npy`` header cannot hold the sensor size or the camera, so the writer puts them in a
sidecar ``NAME.npy.json`` (``{"width": W, "height": H, "camera": "..."}``). Without a sidecar
the reader infers the size as (max x + 1, max y + 1) from one pass over the file and records
``stats["sensor_size_inferred"] = 1``. The array is read by blocks with ``readinto``, never
memory-mapped whole, so memory stays flat in the file size.
"""

from __future__ import annotations

import ast
import json
import os
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from evgrasp.errors import FormatError
from evgrasp.events import EVENT_DTYPE, Events
from evgrasp.io._kernels import copy_check_fields
from evgrasp.io.base import Recording, event_columns

MAGIC = b"\x93NUMPY"
#: reserved header size of our writer (room for any 20-digit event count), a multiple of 64
_HEADER_BYTES = 128


def sidecar_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    return path.with_name(path.name + ".json")


def _read_header(path: Path, f) -> tuple[np.dtype, int, int]:
    """(dtype, number of records, byte offset of the data) of an open .npy file."""
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except (ValueError, OSError, SyntaxError) as exc:
        raise FormatError(path, f"bad .npy header: {' '.join(str(exc).split())[:200]}", 0) from None
    if len(shape) != 1 or dtype.names is None or not {"t", "x", "y", "p"} <= set(dtype.names):
        raise FormatError(path, f".npy holds {dtype} {shape}, not a 1-D array with fields "
                                "t, x, y, p", 0)
    if any(dtype[name].kind not in "iub" for name in "txyp"):
        raise FormatError(path, f".npy fields t, x, y, p must be integers, not {dtype}", 0)
    return dtype, int(shape[0]), f.tell()


class NpyRecording(Recording):
    """A structured ``.npy`` array of events (fields t, x, y, p; any integer types)."""

    format = "npy"

    def __init__(self, path: str | os.PathLike):
        path = self.path = Path(path)
        with open(path, "rb") as f:
            self.dtype, self.n_records, self.data_offset = _read_header(path, f)
        have = path.stat().st_size - self.data_offset
        self.n_whole = min(self.n_records, have // self.dtype.itemsize)
        side = sidecar_path(path)
        inferred = False
        if side.is_file():
            try:
                meta = json.loads(side.read_text())
                size, camera = (int(meta["width"]), int(meta["height"])), str(meta.get("camera", ""))
            except (ValueError, KeyError, TypeError) as exc:
                raise FormatError(side, f"bad sidecar (want width, height, camera): {exc}") from None
        else:
            size, camera, inferred = self._infer_size(path), "", True
        super().__init__(path, size, camera)
        self._inferred = inferred

    def _blocks(self, max_events: int) -> Iterator[tuple[int, np.ndarray]]:
        """(index of the first record, block of records) over the intact records.

        Two buffers, reused (``readinto``: no new memory per block): a reader thread fills
        the next one while the consumer works on the block it was given, which stays valid
        until it asks for the next.
        """
        size = min(max_events, max(self.n_whole, 1))
        buffers = (np.empty(size, self.dtype), np.empty(size, self.dtype))
        itemsize = self.dtype.itemsize
        with open(self.path, "rb") as f, ThreadPoolExecutor(1, "npy-read") as pool:
            f.seek(self.data_offset)

            def fill(k: int, first: int) -> int:
                n = min(size, self.n_whole - first)
                return f.readinto(memoryview(buffers[k][:n]).cast("B")) // itemsize if n > 0 else 0

            done, k = 0, 0
            pending = pool.submit(fill, 0, 0)
            while True:
                got = pending.result()
                if not got:
                    return
                pending = pool.submit(fill, 1 - k, done + got)
                yield done, buffers[k][:got]
                done, k = done + got, 1 - k

    def _infer_size(self, path: Path) -> tuple[int, int]:
        width = height = 0
        for _, block in self._blocks(4_000_000):
            width, height = max(width, int(block["x"].max()) + 1), max(height, int(block["y"].max()) + 1)
        return max(width, 1), max(height, 1)

    def _chunks(self, max_events: int) -> Iterator[Events]:
        self.stats["sensor_size_inferred"] = int(self._inferred)
        width, height = self.sensor_size
        for first, block in self._blocks(max_events):
            t, x, y, p = event_columns(len(block))
            checks = copy_check_fields(block["t"], block["x"], block["y"], block["p"], width,
                                       height, self._last_t or 0, self._last_t is not None,
                                       t, x, y, p)
            bad = checks[0]
            yield self._accept(t, x, y, p, checks,
                               lambda i, first=first: self.data_offset
                               + (first + i) * self.dtype.itemsize,
                               (int(block["x"][bad]), int(block["y"][bad])) if bad >= 0 else None)
        if self.n_whole < self.n_records:
            start = self.data_offset + self.n_whole * self.dtype.itemsize
            self._warn_dropped(start, self.path.stat().st_size - start,
                               f"file ends inside record {self.n_whole} of {self.n_records}")


def _header(n: int) -> bytes:
    """A version-1.0 .npy header for ``n`` events, padded to :data:`_HEADER_BYTES`."""
    text = repr({"descr": np.lib.format.dtype_to_descr(EVENT_DTYPE), "fortran_order": False,
                 "shape": (n,)})
    ast.literal_eval(text)
    body = text.encode("latin1")
    pad = _HEADER_BYTES - 10 - len(body) - 1
    return MAGIC + b"\x01\x00" + (_HEADER_BYTES - 10).to_bytes(2, "little") + body + b" " * pad + b"\n"


def write_npy(path: Path, chunks: Iterable[Events], sensor_size: tuple[int, int],
              camera: str) -> int:
    """Stream events into ``path`` (count patched into the header at the end)."""
    total = 0
    with open(path, "wb") as f:
        f.write(_header(0))
        for chunk in chunks:
            f.write(chunk.to_structured().tobytes())
            total += len(chunk)
        f.seek(0)
        f.write(_header(total))
    return total


def write_sidecar(path: Path, sensor_size: tuple[int, int], camera: str) -> None:
    path.write_text(json.dumps({"width": int(sensor_size[0]), "height": int(sensor_size[1]),
                                "camera": camera}) + "\n")
