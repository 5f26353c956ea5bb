"""Resizing frames to a model's input: the one function training and inference share.

Shrinking uses area averaging (each output pixel is the mean of the input area it covers, as
OpenCV's ``INTER_AREA``), which keeps the single-pixel events of a sparse frame instead of
sampling past them. OpenCV's area resize takes 0.24 ms per channel for 346 x 260 -> 224 x 224
on our CPU (its general non-integer path); the separable Numba kernel here gives the same
pixels (at most 1 apart where a sum rounds the other way) several times faster, which matters
at batch 1 on a robot and in the per-item data loader. Enlarging (a frame smaller than the
input) stays OpenCV's bilinear resize.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import numpy as np
from numba import njit

__all__ = ["area_taps", "resize_frame"]


@functools.lru_cache(maxsize=32)
def area_taps(src: int, dst: int) -> tuple[np.ndarray, np.ndarray]:
    """First input index (dst,) and weights (dst, K) of area-averaging ``src`` samples to
    ``dst`` (dst <= src): output i covers input [i s, (i + 1) s) with s = src / dst, and input
    ``first[i] + k`` is weighted by its overlap with that interval over s (unused taps 0)."""
    if not 0 < dst <= src:
        raise ValueError(f"area resize needs 0 < dst <= src, got {src} -> {dst}")
    scale = src / dst
    taps: list[list[tuple[int, float]]] = []
    for i in range(dst):
        lo, hi = i * scale, min((i + 1) * scale, float(src))
        taps.append([(j, (min(hi, j + 1.0) - max(lo, float(j))) / (hi - lo))
                     for j in range(int(np.floor(lo)), min(int(np.ceil(hi)), src))
                     if min(hi, j + 1.0) - max(lo, float(j)) > 1e-6])
    k = max(len(row) for row in taps)
    first = np.array([min(row[0][0], src - k) for row in taps], np.int64)
    weight = np.zeros((dst, k), np.float32)
    for i, row in enumerate(taps):
        for j, w in row:
            weight[i, j - first[i]] = w
    first.setflags(write=False)
    weight.setflags(write=False)
    return first, weight


@njit(cache=True, nogil=True)
def _area_resize(src, y_first, y_weight, x_first, x_weight, half_up, scale, out, rows):  # pragma: no cover
    """Separable area resize of uint8 ``src`` (C, H, W) into ``out`` (C, h, w): the rows first
    (contiguous, vectorised) into float32 ``rows`` (W,), then the columns; each sum rounded
    as OpenCV rounds it (half up in its 2 x 2 fast path, else half to even), clipped to 255 and
    divided by ``scale`` (1 for uint8 ``out``, 255 for float32 input tensors).

    Indices are unsigned (Numba then skips its negative-index test on every access), and the
    columns of the common three-tap case (346 -> 224) are summed without a loop: 0.57 -> 0.3 ms
    at 224 x 224. The sums keep the loop's order, so the pixels are the same."""
    n_ch, _, width = src.shape
    h, w = out.shape[1], out.shape[2]
    ky, kx = y_weight.shape[1], x_weight.shape[1]
    one = np.uint64(1)
    for c in range(n_ch):
        for y in range(h):
            yu = np.uint64(y)
            for x in range(width):
                rows[np.uint64(x)] = 0.0
            for k in range(ky):
                wy = y_weight[yu, np.uint64(k)]
                if wy != 0.0:
                    line = src[c, np.uint64(y_first[yu] + k)]
                    for x in range(width):
                        xu = np.uint64(x)
                        rows[xu] += wy * np.float32(line[xu])
            line_out = out[c, yu]
            for x in range(w):
                xu = np.uint64(x)
                s = np.uint64(x_first[xu])
                if kx == 3:
                    acc = (x_weight[xu, 0] * rows[s] + x_weight[xu, one] * rows[s + one]
                           + x_weight[xu, 2] * rows[s + np.uint64(2)])
                else:
                    acc = np.float32(0.0)
                    for k in range(kx):
                        ku = np.uint64(k)
                        acc += x_weight[xu, ku] * rows[s + ku]
                acc = np.floor(acc + np.float32(0.5)) if half_up else np.rint(acc)
                acc = min(acc, np.float32(255.0))
                if scale == 1.0:
                    line_out[xu] = np.int32(acc)
                else:
                    line_out[xu] = acc / scale


def resize_frame(frame: np.ndarray, input_size: Sequence[int],
                 out: np.ndarray | None = None, scale: float = 1.0) -> np.ndarray:
    """A uint8 frame (C, H, W) at ``input_size`` (H, W): area averaging when neither side
    grows, else OpenCV's bilinear resize channel by channel. With a float32 ``out`` and
    ``scale`` 255 it writes the model's input directly (the same values as uint8 / 255)."""
    h, w = int(input_size[0]), int(input_size[1])
    c, fh, fw = frame.shape
    out = np.empty((c, h, w), np.uint8) if out is None else out
    if fh >= h and fw >= w and (fh, fw) != (h, w):
        y_first, y_weight = area_taps(fh, h)
        x_first, x_weight = area_taps(fw, w)
        _area_resize(np.ascontiguousarray(frame, dtype=np.uint8), y_first, y_weight, x_first,
                     x_weight, fh == 2 * h and fw == 2 * w, np.float32(scale), out,
                     np.empty(fw, np.float32))
        return out
    if (fh, fw) == (h, w):
        resized = frame
    else:
        import cv2  # here: the encoder, which imports evgrasp.framesfile, does not need it

        interp = cv2.INTER_AREA if fh > h or fw > w else cv2.INTER_LINEAR
        resized = np.stack([cv2.resize(frame[ch], (w, h), interpolation=interp)
                            for ch in range(c)])
    if scale == 1.0:
        out[:] = resized
    else:
        np.divide(resized, np.float32(scale), out=out, dtype=np.float32)
    return out
