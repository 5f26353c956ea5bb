"""Numba kernels of the readers: one pass per block decodes, unwraps and checks the events.

Each kernel returns counters instead of raising, so that the Python side can build a
:class:`~evgrasp.errors.FormatError` with the file name and byte offset.

The copy kernels keep their checks vectorisable: one pass copies the fields and reduces
"any coordinate outside", "steps back" and "largest step back" without branches (SIMD); only
when a coordinate is outside or time went back does a second, exact pass find the indices
(the counters of :func:`check_block`). Recordings without either (the normal case) pay one
pass at about twice the speed of per-event index bookkeeping.
"""

from __future__ import annotations

import numba as nb
import numpy as np

WRAP_HALF = np.int64(1) << 31


@nb.njit(inline="always")
def _check_event(i, ti, xi, yi, width, height, prev, bad, n_back, worst, worst_i):
    """One event's share of the checks: the first index outside the sensor, and the count,
    largest size and index of the steps back in time (``prev`` = the previous timestamp)."""
    if bad < 0 and (xi < 0 or xi >= width or yi < 0 or yi >= height):
        bad = i
    step = ti - prev
    if step < 0:
        n_back += 1
        if -step > worst:
            worst = -step
            worst_i = i
    return bad, n_back, worst, worst_i


@nb.njit(inline="always")
def _outside(xi, yi, width, height):
    """1 when (xi, yi) lies outside the sensor; unsigned compares, no branch.

    The three copy kernels below repeat the four lines of the branch-free checks around this
    call: an inlined helper returning the (outside, steps back, worst) tuple instead was 10-20 %
    slower (measured on DV packets)."""
    return (np.uint64(np.int64(xi)) >= np.uint64(width)) | (np.uint64(np.int64(yi))
                                                             >= np.uint64(height))


@nb.njit(cache=True, nogil=True)
def check_block(t, x, y, width, height, last_t, has_last):
    """(first bad index or -1, steps back, largest step back, index of it, last t).

    ``last_t`` is the previous block's last timestamp (if ``has_last``).
    """
    bad = -1
    n_back = 0
    worst = 0
    worst_i = -1
    prev = last_t if has_last else (t[0] if len(t) else 0)
    for i in range(len(t)):
        bad, n_back, worst, worst_i = _check_event(i, t[i], x[i], y[i], width, height, prev,
                                                   bad, n_back, worst, worst_i)
        prev = t[i]
    return bad, n_back, worst, worst_i, prev


@nb.njit(cache=True, nogil=True)
def copy_check_fields(ts, xs, ys, ps, width, height, last_t, has_last, out_t, out_x, out_y,
                      out_p):
    """Copy record fields of any integer types (strided views of a structured block) into the
    contiguous ``out_*`` columns and check them in the same pass; the counters of
    :func:`check_block`, the coordinates tested before they are narrowed to int16."""
    n = len(ts)
    prev = last_t if has_last else (np.int64(ts[0]) if n else 0)
    first = prev
    outside = False
    n_back = 0
    worst = np.int64(0)
    for i in range(n):
        ti = np.int64(ts[i])
        xi = np.int64(xs[i])
        yi = np.int64(ys[i])
        outside |= _outside(xi, yi, width, height)
        back = prev - ti
        n_back += back > 0
        worst = max(worst, back)
        prev = ti
        out_t[i] = ti
        out_x[i] = xi
        out_y[i] = yi
        out_p[i] = ps[i]
    if not outside and worst == 0:
        return -1, n_back, worst, -1, prev
    bad = -1
    n_back = 0
    worst = 0
    worst_i = -1
    prev = first
    for i in range(n):  # rare: the exact indices, on the unnarrowed fields
        ti = np.int64(ts[i])
        bad, n_back, worst, worst_i = _check_event(i, ti, np.int64(xs[i]), np.int64(ys[i]),
                                                   width, height, prev, bad, n_back, worst,
                                                   worst_i)
        prev = ti
    return bad, n_back, worst, worst_i, prev


#: the .npy record layout of our writer (numpy's packed t <i8, x <i2, y <i2, p 1 byte)
NPY_RECORD_BYTES = 13


@nb.njit(inline="always")
def _le_int64(buf, at):
    """The little-endian int64 at byte ``at`` of ``buf`` (LLVM makes it one load)."""
    v = np.int64(0)
    for k in range(8):
        v |= np.int64(buf[at + k]) << (8 * k)
    return v


@nb.njit(cache=True, nogil=True)
def decode_npy_records(buf, n, p_bool, width, height, last_t, has_last, out_t, out_x, out_y,
                       out_p):
    """Copy and check ``n`` packed 13-byte records (t ``<i8``, x and y ``<i2``, p one byte,
    a bool when ``p_bool``) from the raw bytes ``buf``; the counters of :func:`check_block`.

    Same result as :func:`copy_check_fields` on that layout. With the record size and field
    offsets constant, LLVM merges each field's byte loads into one load (a runtime record
    size is slower than the strided views).
    """
    outside = False
    n_back = 0
    worst = np.int64(0)
    prev = last_t if has_last or not n else _le_int64(buf, 0)
    for i in range(n):
        at = i * NPY_RECORD_BYTES
        ti = _le_int64(buf, at)
        xi = np.int16(np.uint16(buf[at + 8]) | (np.uint16(buf[at + 9]) << 8))
        yi = np.int16(np.uint16(buf[at + 10]) | (np.uint16(buf[at + 11]) << 8))
        outside |= _outside(xi, yi, width, height)
        back = prev - ti
        n_back += back > 0
        worst = max(worst, back)
        prev = ti
        out_t[i] = ti
        out_x[i] = xi
        out_y[i] = yi
        pv = buf[at + 12]
        out_p[i] = (pv != 0) if p_bool else pv
    if not outside and worst == 0:
        return -1, n_back, worst, -1, prev
    # rare: exact indices from the columns (int16 coordinates: nothing was narrowed)
    return check_block(out_t[:n], out_x[:n], out_y[:n], width, height, last_t, has_last)


@nb.njit(cache=True, nogil=True)
def copy_fields(ts, xs, ys, ps, out_t, out_x, out_y, out_p, start):
    """Copy strided record fields (a dv-processing batch) into contiguous arrays at ``start``."""
    for i in range(len(ts)):
        out_t[start + i] = ts[i]
        out_x[start + i] = xs[i]
        out_y[start + i] = ys[i]
        out_p[start + i] = ps[i]
    return start + len(ts)


@nb.njit(cache=True, nogil=True)
def decode_davis_aedat2(buf, n, width, height, prev_raw, has_prev, wrap_us,
                        out_t, out_x, out_y, out_p, out_src):
    """Decode ``n`` big-endian jAER DAVIS (address, timestamp) pairs from the bytes ``buf``.

    Keeps DVS events (bit 31 and bit 10 clear), mirrors to top-left, unwraps the 32-bit time.
    Returns (kept, APS/IMU skipped, external skipped, wraps, last raw t, wrap_us).
    ``out_src[k]`` is the index of kept event k in the block (for error offsets).
    """
    k = 0
    n_aps = 0
    n_ext = 0
    wraps = 0
    for i in range(n):
        j = 8 * i
        addr = ((np.uint32(buf[j]) << 24) | (np.uint32(buf[j + 1]) << 16)
                | (np.uint32(buf[j + 2]) << 8) | np.uint32(buf[j + 3]))
        if addr & np.uint32(0x80000000):
            n_aps += 1
            continue
        if addr & np.uint32(0x400):
            n_ext += 1
            continue
        raw = np.int64((np.uint32(buf[j + 4]) << 24) | (np.uint32(buf[j + 5]) << 16)
                       | (np.uint32(buf[j + 6]) << 8) | np.uint32(buf[j + 7]))
        if has_prev:
            step = raw - prev_raw
            if step < -WRAP_HALF:
                wraps += 1
                wrap_us += np.int64(1) << 32
            elif step > WRAP_HALF:
                wraps -= 1
                wrap_us -= np.int64(1) << 32
        prev_raw = raw
        has_prev = True
        out_t[k] = raw + wrap_us
        out_x[k] = (width - 1) - np.int64((addr >> np.uint32(12)) & np.uint32(0x3FF))
        out_y[k] = (height - 1) - np.int64((addr >> np.uint32(22)) & np.uint32(0x1FF))
        out_p[k] = (addr >> np.uint32(11)) & np.uint32(1)
        out_src[k] = i
        k += 1
    return k, n_aps, n_ext, wraps, prev_raw, wrap_us


@nb.njit(cache=True, nogil=True)
def decode_polarity_aedat3(words, counts, overflows, out_t, out_x, out_y, out_p, out_src):
    """Decode cAER polarity events (uint32 data, int32 ts pairs) of several packets at once.

    Returns (kept, invalid skipped); ``out_src[k]`` = index of kept event k in ``words``/2.
    """
    k = 0
    n_invalid = 0
    e = 0
    for packet in range(len(counts)):
        high = np.int64(overflows[packet]) << 31
        for _ in range(counts[packet]):
            data = words[2 * e]
            if data & np.uint32(1):
                out_t[k] = high | np.int64(words[2 * e + 1] & np.uint32(0x7FFFFFFF))
                out_x[k] = np.int64(data >> np.uint32(17))
                out_y[k] = np.int64((data >> np.uint32(2)) & np.uint32(0x7FFF))
                out_p[k] = (data >> np.uint32(1)) & np.uint32(1)
                out_src[k] = e
                k += 1
            else:
                n_invalid += 1
            e += 1
    return k, n_invalid


@nb.njit(cache=True, nogil=True)
def decode_events_aedat4(words, width, height, last_t, has_last, out_t, out_x, out_y, out_p, at):
    """Copy DV Event structs into ``out_*[at:]`` and check them in the same pass; returns the
    counters of :func:`check_block` for the copied events.

    ``words`` is the structs' memory as int64, two words per event (little-endian host): the
    timestamp, then x (bits 0-15), y (16-31) and the polarity bool (32-39). Reading whole
    words is faster than four strided field views. Polarity is 1 for any nonzero byte.
    """
    n = len(words) // 2
    prev = last_t if has_last else (words[0] if n else 0)
    outside = False
    n_back = 0
    worst = np.int64(0)
    for i in range(n):
        ti = words[np.uint64(2 * i)]  # unsigned indices: no negative-index wraparound
        rest = words[np.uint64(2 * i + 1)]
        xi = np.int16(rest & 0xFFFF)
        yi = np.int16((rest >> 16) & 0xFFFF)
        outside |= _outside(xi, yi, width, height)
        back = prev - ti
        n_back += back > 0
        worst = max(worst, back)
        prev = ti
        k = np.uint64(at + i)
        out_t[k] = ti
        out_x[k] = xi
        out_y[k] = yi
        out_p[k] = ((rest >> 32) & 0xFF) != 0
    if not outside and worst == 0:
        return -1, n_back, worst, -1, prev
    # rare: exact indices from the columns (int16 coordinates: nothing was narrowed)
    return check_block(out_t[at:at + n], out_x[at:at + n], out_y[at:at + n], width, height,
                       last_t, has_last)
