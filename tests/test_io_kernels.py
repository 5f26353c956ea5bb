"""The readers' Numba kernels against a plain NumPy reference of their checks."""

from __future__ import annotations

import numpy as np
import pytest

from evgrasp.io import _aedat4_format as fmt
from evgrasp.io._kernels import (
    check_block,
    copy_check_fields,
    decode_events_aedat4,
    decode_npy_records,
)

W, H = 346, 260


def reference(t, x, y, last_t, has_last):
    """(first bad index or -1, steps back, largest step back, its index, last t) in NumPy."""
    t, x, y = (np.asarray(a, np.int64) for a in (t, x, y))
    outside = np.flatnonzero((x < 0) | (x >= W) | (y < 0) | (y >= H))
    prev = np.concatenate([[last_t if has_last else (t[0] if len(t) else 0)], t[:-1]])
    back = prev - t
    n_back = int((back > 0).sum())
    worst = int(back.max()) if n_back else 0
    worst_i = int(np.argmax(back)) if n_back else -1
    return (int(outside[0]) if len(outside) else -1, n_back, worst, worst_i,
            int(t[-1]) if len(t) else (last_t if has_last else 0))


def random_block(seed: int, n: int, bad: bool, monotonic: bool = False):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.integers(0 if monotonic else -30, 100, n))  # else some steps back
    x, y = rng.integers(0, W, n), rng.integers(0, H, n)
    if bad:
        k = rng.integers(0, n, 2)
        x[k[0]] = W + 70_000  # would wrap to a valid-looking int16
        y[k[1]] = -1
    p = rng.integers(0, 2, n)
    return t, x, y, p


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("bad", [False, True])
@pytest.mark.parametrize("has_last", [False, True])
@pytest.mark.parametrize("monotonic", [False, True])
def test_kernels_equal_the_reference(seed, bad, has_last, monotonic):
    """Every copy kernel against the NumPy reference: monotonic blocks without bad events
    take the kernels' one-pass path, the others their exact second pass."""
    t, x, y, p = random_block(seed, 500, bad, monotonic)
    # has_last: a step back into the block, or (monotonic) a last timestamp just before it
    last_t = int(t[0]) + (-5 if monotonic else 50)
    want = reference(t, x, y, last_t, has_last)
    # check_block on int16 columns: only comparable where nothing wraps
    if not bad:
        got = check_block(t, x.astype(np.int16), y.astype(np.int16), W, H, last_t, has_last)
        assert tuple(int(v) for v in got) == want
    # .npy path: wide record fields, copied and checked in one pass
    rec = np.zeros(len(t), [("t", "<i8"), ("x", "<i4"), ("y", "<i4"), ("p", "u1")])
    rec["t"], rec["x"], rec["y"], rec["p"] = t, x, y, p
    out = [np.empty(len(t), np.int64), np.empty(len(t), np.int16), np.empty(len(t), np.int16),
           np.empty(len(t), np.uint8)]
    got = copy_check_fields(rec["t"], rec["x"], rec["y"], rec["p"], W, H, last_t, has_last, *out)
    assert tuple(int(v) for v in got) == want
    np.testing.assert_array_equal(out[0], t)
    np.testing.assert_array_equal(out[3], p)
    if not bad:
        np.testing.assert_array_equal(out[1], x)
        np.testing.assert_array_equal(out[2], y)
    # .npy fast path: our packed 13-byte records read from raw bytes (int16 by layout, so a
    # bad x is one int16 can hold)
    x16 = np.where(x > W, W + 5, x)
    packed = np.zeros(len(t), [("t", "<i8"), ("x", "<i2"), ("y", "<i2"), ("p", "?")])
    packed["t"], packed["x"], packed["y"], packed["p"] = t, x16, y, p
    outn = [np.empty(len(t), c.dtype) for c in out]
    got = decode_npy_records(packed.view(np.uint8), len(t), True, W, H, last_t, has_last, *outn)
    assert tuple(int(v) for v in got) == reference(t, x16, y, last_t, has_last)
    for col, ref in zip(outn, (t, x16, y, p != 0), strict=True):
        np.testing.assert_array_equal(col, ref)
    # AEDAT 4.0 path: DV Event structs as int64 words (int16 coordinates by format)
    if not bad:
        structs = np.zeros(len(t), fmt.EVENT_STRUCT)
        structs["t"], structs["x"], structs["y"], structs["p"] = t, x, y, p
        words = structs.view(np.uint8).view(np.int64)
        out4 = [np.empty(len(t) + 3, np.int64), np.empty(len(t) + 3, np.int16),
                np.empty(len(t) + 3, np.int16), np.empty(len(t) + 3, np.uint8)]
        got = decode_events_aedat4(words, W, H, last_t, has_last, *out4, 3)
        assert tuple(int(v) for v in got) == want
        for col, ref in zip(out4, (t, x, y, p), strict=True):
            np.testing.assert_array_equal(col[3:], ref)
