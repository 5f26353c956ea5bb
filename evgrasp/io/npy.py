"""``.npy`` recordings: one structured array of :data:`~evgrasp.events.EVENT_DTYPE`.

A ``.npy`` header cannot hold the sensor size or the camera, so the writer puts them in a
sidecar ``NAME.npy.json`` (``{"width": W, "height": H, "camera": "..."}``). Without a sidecar
the reader infers the size as (max x + 1, max y + 1) from one pass over the file and records
``stats["sensor_size_inferred"] = 1``. The array is read by blocks, each memory-mapped on its
own and unmapped when converted, so memory stays flat in the file size; each block is split into
columns and checked by one kernel pass, in parallel over the usable cores (the checks chain
from part to part through the timestamp before each part, read from the file).
"""

from __future__ import annotations

import json
import mmap
import os
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from evgrasp.errors import FormatError
from evgrasp.events import EVENT_DTYPE, Events
from evgrasp.io._kernels import NPY_RECORD_BYTES, copy_check_fields, decode_npy_records
from evgrasp.io.base import Recording, event_columns
from evgrasp.utils import usable_cores

MAGIC = b"\x93NUMPY"
#: reserved header size of our writer (room for event counts of up to 12 digits), a multiple of 64
_HEADER_BYTES = 128
#: a block is converted in parallel parts of at least this many events
_MIN_PART = 1 << 16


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
    """A structured ``.npy`` array of events (fields t, x, y, p; any integer types).

    ``threads`` convert each block in parallel parts (default: the usable cores).
    """

    format = "npy"

    def __init__(self, path: str | os.PathLike, threads: int | None = None):
        path = self.path = Path(path)
        with open(path, "rb") as f:
            self.dtype, self.n_records, self.data_offset = _read_header(path, f)
        have = path.stat().st_size - self.data_offset
        self.n_whole = min(self.n_records, have // self.dtype.itemsize)
        self.threads = max(1, int(threads)) if threads else usable_cores()
        self._layout = _common_layout(self.dtype)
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

        Each block is a read-only view of its own memory map, unmapped when the caller drops
        it: no copy into a buffer, and at most one block's pages mapped at a time. The file
        size is checked before each map (a file cut short while it is read would otherwise
        fault on the missing pages).
        """
        size = min(max_events, max(self.n_whole, 1))
        itemsize, granularity = self.dtype.itemsize, mmap.ALLOCATIONGRANULARITY
        with open(self.path, "rb") as f:
            first = 0
            while first < self.n_whole:
                n = min(size, self.n_whole - first)
                start = self.data_offset + first * itemsize
                base = start - start % granularity
                if os.fstat(f.fileno()).st_size < start + n * itemsize:
                    raise FormatError(self.path, "file shrank while it was read", start)
                mapped = mmap.mmap(f.fileno(), start - base + n * itemsize,
                                   access=mmap.ACCESS_READ, offset=base)
                if hasattr(mapped, "madvise"):
                    mapped.madvise(mmap.MADV_WILLNEED)  # read ahead when not yet cached
                yield first, np.frombuffer(mapped, self.dtype, n, start - base)
                first += n

    def _infer_size(self, path: Path) -> tuple[int, int]:
        width = height = 0
        for _, block in self._blocks(4_000_000):
            width, height = max(width, int(block["x"].max()) + 1), max(height, int(block["y"].max()) + 1)
        return max(width, 1), max(height, 1)

    def _convert(self, block: np.ndarray, pool: ThreadPoolExecutor | None, has_last: bool):
        """Columns of ``block`` and the counters of :func:`copy_check_fields` over all of it,
        computed in up to ``threads`` parts at once."""
        width, height = self.sensor_size
        cols = event_columns(len(block))
        n_parts = max(1, min(self.threads, len(block) // _MIN_PART)) if pool else 1
        cuts = [len(block) * k // n_parts for k in range(n_parts + 1)]

        raw = block.view(np.uint8) if self._layout else None
        itemsize = self.dtype.itemsize

        def part(k: int) -> tuple:
            a, b = cuts[k], cuts[k + 1]
            prev, has_prev = ((self._last_t or 0, has_last) if k == 0
                              else (int(block["t"][a - 1]), True))
            out = (c[a:b] for c in cols)
            if raw is not None:
                return decode_npy_records(raw[a * itemsize:b * itemsize], b - a,
                                          self._layout == "bool", width, height, prev,
                                          has_prev, *out)
            return copy_check_fields(block["t"][a:b], block["x"][a:b], block["y"][a:b],
                                     block["p"][a:b], width, height, prev, has_prev, *out)

        futures = [pool.submit(part, k) for k in range(1, n_parts)] if n_parts > 1 else []
        results = [part(0), *(fut.result() for fut in futures)]
        bad, n_back, worst, worst_i, last = -1, 0, 0, -1, results[-1][4]
        for a, (p_bad, p_back, p_worst, p_worst_i, _) in zip(cuts, results, strict=False):
            if bad < 0 and p_bad >= 0:
                bad = a + p_bad
            n_back += p_back
            if p_worst > worst:
                worst, worst_i = p_worst, a + p_worst_i
        return cols, (bad, n_back, worst, worst_i, last)

    def _chunks(self, max_events: int) -> Iterator[Events]:
        self.stats["sensor_size_inferred"] = int(self._inferred)
        pool = ThreadPoolExecutor(self.threads - 1, "npy") if self.threads > 1 else None
        try:
            for first, block in self._blocks(max_events):
                cols, checks = self._convert(block, pool, self._last_t is not None)
                bad = checks[0]
                bad_xy = (int(block["x"][bad]), int(block["y"][bad])) if bad >= 0 else None
                del block  # unmaps the block
                yield self._accept(*cols, checks,
                                   lambda i, first=first: self.data_offset
                                   + (first + i) * self.dtype.itemsize, bad_xy)
        finally:
            if pool:
                pool.shutdown(wait=True)
        if self.n_whole < self.n_records:
            start = self.data_offset + self.n_whole * self.dtype.itemsize
            self._warn_dropped(start, self.path.stat().st_size - start,
                               f"file ends inside record {self.n_whole} of {self.n_records}")


def _common_layout(dtype: np.dtype) -> str | None:
    """"bool" or "byte" (the type of p) when the records have our writer's packed 13-byte
    layout (t ``<i8``, x, y ``<i2``, p, in that order; numpy's default for those fields), else
    None (read through strided views)."""
    if dtype.itemsize != NPY_RECORD_BYTES or dtype.names[:4] != ("t", "x", "y", "p"):
        return None
    f = dtype.fields
    if ([f[name][0].str for name in "txy"] != ["<i8", "<i2", "<i2"]
            or [f[name][1] for name in "txyp"] != [0, 8, 10, 12] or f["p"][0].itemsize != 1):
        return None
    return "bool" if f["p"][0].kind == "b" else "byte"


def _header(n: int) -> bytes:
    """A version-1.0 .npy header for ``n`` events, padded to :data:`_HEADER_BYTES`."""
    # a repr of str, bool and int values is the Python literal np.lib.format parses (int(n): the
    # repr of a NumPy integer, "np.int64(5)", is not one)
    text = repr({"descr": np.lib.format.dtype_to_descr(EVENT_DTYPE), "fortran_order": False,
                 "shape": (int(n),)})
    body = text.encode("latin1")
    pad = _HEADER_BYTES - 10 - len(body) - 1
    if pad < 0:  # 13 digits and more (10**12 events, 13 TB)
        raise ValueError(f"{n} events do not fit the {_HEADER_BYTES}-byte .npy header")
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
