"""LZF compression in Numba, for writing HDF5 chunks that h5py's built-in ``lzf`` filter reads.

HDF5 compresses a dataset's chunks one at a time while holding h5py's lock, so the frames file
writer spent more time in the filter than the encoder in its kernel. This compressor releases
the GIL: the writer compresses frames on a thread pool, in parallel with the encoder, and hands
the finished chunks to ``write_direct_chunk``.

The format is liblzf's (the one h5py's filter decodes), a sequence of

- a control byte ``c < 32`` followed by ``c + 1`` literal bytes, or
- a back reference: ``c = (length - 2) << 5 | offset_high`` when the length is 3..8, or
  ``c = 7 << 5 | offset_high`` followed by ``length - 9``, then ``offset_low``; it copies
  ``length`` bytes (3..264) from ``offset + 1`` (1..8192) bytes back, byte by byte, so a
  reference may overlap the bytes it produces (a run of one value is one reference).

Matches are found with a hash table of 3-byte sequences (not refreshed inside a match, which
favours speed over ratio; sparse event frames are mostly long runs of zeros). A match is
extended 8 bytes at a time (the first differing byte from the XOR's trailing zeros), and after
16 positions without a match the search probes only every 2nd, 3rd, ... position, as LZ4
does: a quarter faster on sparse frames, twice as fast on dense ones, the same ratio on both.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numba.cpython.unsafe.numbers import trailing_zeros

HLOG = 14
MAX_LIT = 32
MAX_OFF = 1 << 13
MAX_REF = (1 << 8) + (1 << 3)  # 264
#: after 2**SKIP_TRIGGER probes without a match, probe every 2nd position, then every 3rd...
SKIP_TRIGGER = 4


U = np.uint64  # array indices as unsigned: Numba then skips the negative-index wraparound


@nb.njit(inline="always")
def _load8(a, at):
    """8 bytes of ``a`` from ``at`` as one integer (LLVM makes it one unaligned load)."""
    v = np.uint64(0)
    for k in range(8):
        v |= np.uint64(a[U(at + k)]) << U(8 * k)
    return v


@nb.njit(cache=True, nogil=True)
def compress_into(src: np.ndarray, dst: np.ndarray, table: np.ndarray) -> int:
    """Compress ``src`` (uint8) into ``dst``; the size written, or 0 if it does not fit.

    ``table`` is an int64 scratch array of ``1 << HLOG`` entries (overwritten). Each entry
    holds ``(position + 1) << 24 | the 3 bytes there``, so a candidate match is checked
    without loading the bytes at the earlier position.
    """
    n = src.shape[0]
    cap = dst.shape[0]
    if cap < 2:
        return 0
    table[:] = 0
    mask = (1 << HLOG) - 1
    op = 1  # dst[lit_start] is the open literal run's control byte
    lit_start = 0
    lit = 0
    i = 0
    misses = 0  # positions probed since the last match
    while i < n:
        match = False
        if i + 2 < n:
            v = (np.int64(src[U(i)]) << 16) | (np.int64(src[U(i + 1)]) << 8) | np.int64(src[U(i + 2)])
            h = ((v * 2654435761) >> (32 - HLOG)) & mask
            entry = table[U(h)]
            table[U(h)] = ((i + 1) << 24) | v
            ref = (entry >> 24) - 1
            off = i - ref - 1
            match = ((entry & 0xFFFFFF) == v) & (ref >= 0) & (off < MAX_OFF)
        if match:
            end = min(n - i, MAX_REF)
            length = 3
            while length + 8 <= end:
                diff = _load8(src, ref + length) ^ _load8(src, i + length)
                if diff:
                    length += np.int64(trailing_zeros(diff)) >> 3  # the first differing byte
                    break
                length += 8
            else:
                while length < end and src[U(ref + length)] == src[U(i + length)]:
                    length += 1
            if op + 3 > cap:
                return 0
            if lit:  # close the literal run, or reuse its unused control byte
                dst[lit_start] = lit - 1
            else:
                op -= 1
            code = length - 2
            if code < 7:
                dst[op] = (code << 5) | (off >> 8)
                op += 1
            else:
                dst[op] = (7 << 5) | (off >> 8)
                dst[op + 1] = code - 7
                op += 2
            dst[op] = off & 0xFF
            lit_start = op + 1
            op += 2
            lit = 0
            i += length
            misses = 0
        else:
            misses += 1
            for _ in range(1 + (misses >> SKIP_TRIGGER)):
                if i >= n:
                    break
                if op >= cap:
                    return 0
                dst[U(op)] = src[U(i)]
                op += 1
                lit += 1
                i += 1
                if lit == MAX_LIT:
                    dst[lit_start] = MAX_LIT - 1
                    lit_start = op
                    op += 1
                    lit = 0
    if lit:
        dst[lit_start] = lit - 1
    else:
        op -= 1
    return op


@nb.njit(cache=True, nogil=True)
def decompress_into(src: np.ndarray, dst: np.ndarray) -> int:
    """Decompress LZF ``src`` into ``dst``; the size produced, or -1 for corrupt input."""
    n = src.shape[0]
    cap = dst.shape[0]
    i = 0
    op = 0
    while i < n:
        c = np.int64(src[i])
        i += 1
        if c < 32:
            c += 1
            if i + c > n or op + c > cap:
                return -1
            dst[op:op + c] = src[i:i + c]
            op += c
            i += c
        else:
            length = c >> 5
            if length == 7:
                if i >= n:
                    return -1
                length += src[i]
                i += 1
            if i >= n:
                return -1
            ref = op - ((c & 0x1F) << 8) - 1 - src[i]
            i += 1
            length += 2
            if ref < 0 or op + length > cap:
                return -1
            for k in range(length):
                dst[op + k] = dst[ref + k]
            op += length
    return op


def compress(data: np.ndarray | bytes) -> bytes | None:
    """LZF bytes of ``data``, or None when compression would not make it smaller."""
    src = np.frombuffer(data, np.uint8) if isinstance(data, bytes) else \
        np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    dst = np.empty(max(len(src) - 1, 0), np.uint8)
    size = compress_into(src, dst, np.empty(1 << HLOG, np.int64))
    return dst[:size].tobytes() if size else None


def decompress(data: bytes, size: int) -> bytes:
    """The ``size`` bytes that LZF ``data`` encodes (ValueError if it is corrupt)."""
    dst = np.empty(size, np.uint8)
    got = decompress_into(np.frombuffer(data, np.uint8), dst)
    if got != size:
        raise ValueError(f"corrupt LZF data: {got} bytes decoded, {size} expected")
    return dst.tobytes()
