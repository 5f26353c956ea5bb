"""LZF compression in Numba, for writing HDF5 chunks that h5py's built-in ``lzf`` filter reads.

Only the compressor: h5py's filter decodes (the tests hold a reference decoder).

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

HLOG = 14
MAX_LIT = 32
MAX_OFF = 1 << 13
MAX_REF = (1 << 8) + (1 << 3)  # 264
#: after 2**SKIP_TRIGGER probes without a match, probe every 2nd position, then every 3rd...
SKIP_TRIGGER = 4


U = np.uint64  # array indices as unsigned: Numba then skips the negative-index wraparound

#: de Bruijn sequence B(2, 6): the top 6 bits of ``lowest_bit * _DE_BRUIJN`` (mod 2**64) are
#: distinct for each of the 64 single-bit values
_DE_BRUIJN = U(0x03F79D71B4CB0A89)


def _de_bruijn_index() -> np.ndarray:
    """Bit position of each single-bit value, by the top 6 bits of its de Bruijn product."""
    index = np.zeros(64, np.uint64)
    for bit in range(64):
        index[(_DE_BRUIJN << U(bit)) >> U(58)] = bit  # uint64 shifts wrap, as in the kernel
    return index


_DE_BRUIJN_INDEX = _de_bruijn_index()


@nb.njit(inline="always")
def trailing_zeros_fallback(v):
    """Trailing zero bits of a uint64 (64 for 0), with a de Bruijn multiplication: used when
    Numba no longer has ``numba.cpython.unsafe.numbers.trailing_zeros`` (one LLVM ``cttz``)."""
    v = U(v)
    if v == U(0):
        return U(64)
    return _DE_BRUIJN_INDEX[((v & (~v + U(1))) * _DE_BRUIJN) >> U(58)]


try:  # semi-private: the LLVM intrinsic, one instruction; tests/test_lzf.py says when it goes
    from numba.cpython.unsafe.numbers import trailing_zeros
except ImportError:  # pragma: no cover - depends on the Numba version
    trailing_zeros = trailing_zeros_fallback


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


def compress(data: np.ndarray | bytes) -> bytes | None:
    """LZF bytes of ``data``, or None when compression would not make it smaller."""
    src = np.frombuffer(data, np.uint8) if isinstance(data, bytes) else \
        np.ascontiguousarray(data).reshape(-1).view(np.uint8)
    dst = np.empty(max(len(src) - 1, 0), np.uint8)
    size = compress_into(src, dst, np.empty(1 << HLOG, np.int64))
    return dst[:size].tobytes() if size else None
