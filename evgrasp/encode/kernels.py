"""Numba kernels: one pass over the events computes every requested encoding (docs/encoding.md).

The state lives in plain NumPy arrays owned by the caller (:class:`~evgrasp.encode.StreamEncoder`),
so a stream can be fed in chunks of any size with byte-identical results. Per pixel ``p``
(``p = y * width + x``):

- ``t_last[p]``: the largest timestamp of the pixel's events so far, relative to t0
  (``T_NEVER`` before its first event). It is both the LIF neuron's last update time and,
  when a window is closed, the SAE's ``t_last`` (every processed event is earlier than the
  end of the window being closed, so ``t_last >= start`` means the pixel's latest event lies
  in that window). int32 while the stream is shorter than ``T32_LIMIT`` (35 minutes; the
  kernel returns early before a window that ends later, and the caller widens it to int64):
  the per-pixel state then fits a core's L2 cache.
- ``v[p]`` float64: the LIF membrane potential.
- ``count[s, p]`` uint32: events (low 16 bits) and LIF spikes (high 16 bits) of the window in
  slot ``s`` (window k lives in slot ``k % n_slots``, ``n_slots = ceil(window / stride)``);
  one word, so an event updates both with one add; each half stops at 65,535 (a value only
  needs to know whether it reached 255);
  ``touched[s, :n_touched[s]]`` lists the pixels with events in that window, so closing a
  sparse window costs its events, not the sensor's size.
- ``state``: int64 ``[t0, next window to close, watermark, late events]``,
  the watermark being the largest timestamp processed.

Semantics of out-of-order timestamps: windows close, in order, when an event at or after their
end arrives (the watermark passes it). An event with a timestamp below the watermark is counted
in every window covering its timestamp that is still open; windows already closed miss it. The
LIF neuron sees it with ``dt`` clipped at 0, and ``t_last`` never decreases. Events before t0
are ignored by every encoding.
"""

from __future__ import annotations

import numba as nb
import numpy as np

#: ``t_last`` of a pixel without any event. Its potential is 0, and stays 0 however far in the
#: past this is, so any value below every event works; this one fits int32.
T_NEVER = -(1 << 31)
#: the largest relative timestamp an int32 ``t_last`` holds
T32_LIMIT = (1 << 31) - 1
#: state vector layout
S_T0, S_NEXT, S_WATERMARK, S_LATE = range(4)
#: SAE lookup tables are used up to this window length (us); longer windows compute directly
SAE_LUT_MAX = 1 << 20
#: ``count`` word: events in the low 16 bits, LIF spikes in the high 16 bits
SPIKE_SHIFT = 16
COUNT_MASK = (1 << SPIKE_SHIFT) - 1


@nb.njit(inline="always")
def _count_add(c, spike):
    """``c`` (a count word as int64) with one more event and ``spike`` (0/1) more spikes,
    each half saturating at ``COUNT_MASK``."""
    return (c + np.int64((c & COUNT_MASK) != COUNT_MASK)
            + ((spike & np.int64((c >> SPIKE_SHIFT) != COUNT_MASK)) << SPIKE_SHIFT))


def tanh_lut() -> np.ndarray:
    """``rint(255 * tanh(n / 2))`` for n = 0..255 (uint8); any n >= 255 maps to entry 255."""
    n = np.arange(256, dtype=np.float64)
    return np.clip(np.rint(255.0 * np.tanh(n / 2.0)), 0, 255).astype(np.uint8)


def sae_lut(window_us: int) -> np.ndarray:
    """``rint(255 * d / window)`` for d = 0..window-1 (uint8), or an empty table for long windows."""
    if window_us > SAE_LUT_MAX:
        return np.zeros(0, np.uint8)
    d = np.arange(window_us, dtype=np.float64)
    return np.clip(np.rint(255.0 * d / window_us), 0, 255).astype(np.uint8)


@nb.njit(cache=True, nogil=True)
def _close_window(slot, w_start, window, n_touched, touched, t_last, count, out_frame,
                  ch_freq, ch_sae, ch_lif, lut_tanh, lut_sae):
    """Write one window's channels into ``out_frame`` (C, P) and clear its slot
    (``w_start`` relative to t0, like ``t_last``).

    Only the pixels listed in ``touched[slot, :n_touched]`` had events; with many of them a
    sequential scan of the whole slot is faster than the scattered list.
    """
    out_frame[:, :] = 0
    if n_touched == 0:
        return
    n_pix = t_last.shape[0]
    c = count[slot]
    use_lut = lut_sae.shape[0] == window
    if n_touched * 4 > n_pix:
        n_visit = n_pix
    else:
        n_visit = n_touched
    for j in range(n_visit):
        if n_visit == n_pix:
            p = np.uint64(j)
            if c[p] == 0:
                continue
        else:
            p = np.uint64(touched[slot, j])  # unsigned: no negative-index wraparound
        word = np.int64(c[p])
        c[p] = 0
        if ch_freq >= 0:
            n = word & COUNT_MASK
            out_frame[ch_freq, p] = lut_tanh[n if n < 255 else 255]
        if ch_lif >= 0:
            n = word >> SPIKE_SHIFT
            out_frame[ch_lif, p] = lut_tanh[n if n < 255 else 255]
        if ch_sae >= 0:
            d = t_last[p] - w_start  # in [0, window): the pixel's latest event is in the window
            if use_lut:
                out_frame[ch_sae, p] = lut_sae[d]
            else:
                out_frame[ch_sae, p] = np.uint8(min(max(np.rint(255.0 * d / window), 0.0), 255.0))


@nb.njit(cache=True, nogil=True)
def _close_next(k, t0, window, stride, n_touched, touched, t_last, count, out, out_t_start,
                n_out, ch_freq, ch_sae, ch_lif, lut_tanh, lut_sae):
    """Close window ``k`` (slot ``k % n_slots``) into ``out[n_out]`` and free its slot."""
    slot = k % count.shape[0]
    w_start = k * stride
    _close_window(slot, w_start, window, n_touched[slot], touched, t_last, count, out[n_out],
                  ch_freq, ch_sae, ch_lif, lut_tanh, lut_sae)
    n_touched[slot] = 0
    out_t_start[n_out] = t0 + w_start


@nb.njit(inline="always")
def _lif_update(ti, tl, p, xi, yi, v, width, height, leak_per_us, weight, threshold, radius):
    """The LIF neuron of pixel ``p`` for an event at ``ti`` (last update ``tl``): 1 when it
    fired (and reset its neighbourhood), else 0."""
    pu = np.uint64(p)
    vp = v[pu]
    if ti > tl:
        vp -= leak_per_us * (ti - tl)
        vp = vp if vp > 0.0 else 0.0
    vp += weight
    spike = 0
    if vp > threshold:
        spike = 1
        if radius == 2 and 2 <= xi < width - 2 and 2 <= yi < height - 2:
            row = p - 2 * width - 2  # the default 5 x 5 square, unclipped: fixed loops
            for _ in range(5):
                for dx in range(5):
                    v[np.uint64(row + dx)] = 0.0
                row += width
        else:
            x_lo = max(xi - radius, 0)
            x_hi = min(xi + radius + 1, width)
            for yy in range(max(yi - radius, 0), min(yi + radius + 1, height)):
                row = yy * width
                for xx in range(x_lo, x_hi):
                    v[row + xx] = 0.0
    else:
        v[pu] = vp
    return spike


@nb.njit(cache=True, nogil=True)
def _segment_one_slot(t, x, y, i, w_end, ws0, t0, wm, late, t_last, v, count0, touched0, nt0,
                      width, height, do_lif, leak_per_us, weight, threshold, radius):
    """Events from ``i`` up to the first at or after ``w_end``, one open window (stride ==
    window); returns (that event's index, watermark, late events, touched pixels)."""
    n_ev = t.shape[0]
    while i < n_ev:
        ti = t[np.uint64(i)]  # unsigned: no negative-index wraparound per event
        if ti >= w_end:
            break
        i += 1
        if ti < t0:
            continue
        late += ti < wm
        wm = max(wm, ti)
        xi = np.int64(x[np.uint64(i - 1)])
        yi = np.int64(y[np.uint64(i - 1)])
        p = yi * width + xi
        pu = np.uint64(p)  # unsigned index: no negative-index wraparound per access
        tr = ti - t0
        tl = np.int64(t_last[pu])
        spike = 0
        if do_lif:
            spike = _lif_update(tr, tl, p, xi, yi, v, width, height, leak_per_us, weight,
                                threshold, radius)
        t_last[pu] = max(tl, tr)
        if ti >= ws0:  # ti < ws0 + window: the windows before ti are closed
            c = np.int64(count0[pu])
            touched0[np.uint64(nt0)] = p  # kept only if the pixel's first event (branchless)
            nt0 += c == 0
            count0[pu] = _count_add(c, spike)
    return i, wm, late, nt0


@nb.njit(cache=True, nogil=True)
def _segment_slots(t, x, y, i, w_end, ws0, slot0, window, stride, t0, wm, late, t_last, v,
                   count, touched, n_touched, width, height, do_lif, leak_per_us, weight,
                   threshold, radius):
    """As :func:`_segment_one_slot` for overlapping windows (several open slots).

    The per-event lines before the slot loop repeat those of :func:`_segment_one_slot` on
    purpose: moving them into an inlined helper that returns (pixel, spike) made Numba's
    code 2.5x slower (measured); helpers with one scalar result inline cleanly.
    """
    n_ev = t.shape[0]
    n_slots = count.shape[0]
    while i < n_ev:
        ti = t[np.uint64(i)]  # unsigned: no negative-index wraparound per event
        if ti >= w_end:
            break
        i += 1
        if ti < t0:
            continue
        late += ti < wm
        wm = max(wm, ti)
        xi = np.int64(x[np.uint64(i - 1)])
        yi = np.int64(y[np.uint64(i - 1)])
        p = yi * width + xi
        pu = np.uint64(p)
        tr = ti - t0
        tl = np.int64(t_last[pu])
        spike = 0
        if do_lif:
            spike = _lif_update(tr, tl, p, xi, yi, v, width, height, leak_per_us, weight,
                                threshold, radius)
        t_last[pu] = max(tl, tr)
        ws = ws0
        s = slot0
        for _ in range(n_slots):
            if ws > ti:
                break
            if ti < ws + window:
                su = np.uint64(s)
                c = np.int64(count[su, pu])
                nt = n_touched[su]
                touched[su, np.uint64(nt)] = p
                n_touched[su] = nt + (c == 0)
                count[su, pu] = _count_add(c, spike)
            ws += stride
            s += 1
            if s == n_slots:
                s = 0
    return i, wm, late


@nb.njit(cache=True, nogil=True)
def encode_chunk(t, x, y, start, stop_t, state, t_last, v, count, touched, n_touched,
                 out, out_t_start, width, height, window, stride,
                 ch_freq, ch_sae, ch_lif, leak_per_us, weight, threshold, radius,
                 lut_tanh, lut_sae):
    """Process events ``start..`` and close windows; returns ``(next event, frames written)``.

    ``out`` (N, C, P) uint8 and ``out_t_start`` (N,) int64 receive the closed windows. The
    call returns early, before event ``i``, when ``out`` is full, and, with an int32
    ``t_last``, before events of a window that ends more than ``T32_LIMIT`` after t0 (widen
    ``t_last`` to int64): call again from ``i``. With no events left, windows starting before
    ``stop_t`` are closed too (end of stream). Pixel coordinates must lie inside the sensor
    (the caller checks them).

    The events between two window ends go through one call of a segment function whose loop
    has no call in it (closing a window is one), which lets LLVM keep the loop's state in
    registers.
    """
    n_slots = count.shape[0]
    cap = out.shape[0]
    do_lif = ch_lif >= 0
    t_limit = T32_LIMIT if t_last.itemsize == 4 else 1 << 62
    t0 = state[S_T0]
    k_next = state[S_NEXT]  # the next window to close; its start, end and slot follow from it
    wm = state[S_WATERMARK]
    late = state[S_LATE]
    n_out = 0
    n_ev = t.shape[0]
    i = start
    while True:
        ws0 = t0 + k_next * stride
        slot0 = k_next % n_slots
        if k_next * stride + window > t_limit:
            break  # events of this window would not fit t_last: the caller widens it
        if n_slots == 1:
            i, wm, late, nt0 = _segment_one_slot(
                t, x, y, i, ws0 + window, ws0, t0, wm, late, t_last, v, count[0], touched[0],
                n_touched[0], width, height, do_lif, leak_per_us, weight, threshold, radius)
            n_touched[0] = nt0
        else:
            i, wm, late = _segment_slots(
                t, x, y, i, ws0 + window, ws0, slot0, window, stride, t0, wm, late, t_last, v,
                count, touched, n_touched, width, height, do_lif, leak_per_us, weight,
                threshold, radius)
        if i == n_ev:
            break
        ti = t[i]  # >= the window's end: close the windows that end at or before ti
        while n_out < cap and t0 + k_next * stride + window <= ti:
            _close_next(k_next, t0, window, stride, n_touched, touched, t_last, count, out,
                        out_t_start, n_out, ch_freq, ch_sae, ch_lif, lut_tanh, lut_sae)
            n_out += 1
            k_next += 1
        if t0 + k_next * stride + window <= ti:
            break  # ``out`` is full: the caller calls again from event i
    if i == n_ev:  # end of the events: close the windows that start before stop_t
        while n_out < cap and t0 + k_next * stride < stop_t:
            _close_next(k_next, t0, window, stride, n_touched, touched, t_last, count, out,
                        out_t_start, n_out, ch_freq, ch_sae, ch_lif, lut_tanh, lut_sae)
            n_out += 1
            k_next += 1
    state[S_NEXT] = k_next
    state[S_WATERMARK] = wm
    state[S_LATE] = late
    return i, n_out
