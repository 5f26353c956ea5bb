"""The area-resize kernel against a plain NumPy reference of area averaging and against OpenCV's
INTER_AREA (the resize the project used before, and what models were trained with)."""

import cv2
import numpy as np
import pytest

from evgrasp.resize import area_taps, resize_frame

SIZES = [(224, 224), (64, 64), (96, 128), (130, 173), (65, 173), (260, 173), (1, 1), (259, 345)]


def reference_area(frame: np.ndarray, h: int, w: int) -> np.ndarray:
    """Area averaging written out: each output pixel is the mean of the input it covers,
    each input pixel weighted by the covered fraction of it (float64, unrounded)."""
    def matrix(src: int, dst: int) -> np.ndarray:
        m = np.zeros((dst, src))
        scale = src / dst
        for i in range(dst):
            lo, hi = i * scale, (i + 1) * scale
            for j in range(src):
                m[i, j] = max(0.0, min(hi, j + 1) - max(lo, j)) / scale
        return m

    fh, fw = frame.shape[-2:]
    return matrix(fh, h) @ frame.astype(np.float64) @ matrix(fw, w).T


def random_frame(rng, density: float, shape=(3, 260, 346)) -> np.ndarray:
    return ((rng.random(shape) < density) * rng.integers(0, 256, shape)).astype(np.uint8)


@pytest.mark.parametrize("size", SIZES)
@pytest.mark.parametrize("density", [0.05, 1.0])
def test_area_resize_matches_reference_and_opencv(size, density):
    frame = random_frame(np.random.default_rng(hash((size, density)) % 2**32), density)
    ours = resize_frame(frame, size)
    assert ours.shape == (3, *size) and ours.dtype == np.uint8
    ref = np.stack([reference_area(frame[c], *size) for c in range(3)])
    assert np.abs(ours - ref).max() <= 0.5 + 1e-3  # rounded to the nearest integer
    opencv = np.stack([cv2.resize(frame[c], size[::-1], interpolation=cv2.INTER_AREA)
                       for c in range(3)])
    # float sums in another order: a sum within float32 rounding of .5 may round the other way
    diff = np.abs(ours.astype(int) - opencv)
    assert diff.max() <= 1 and (diff > 0).mean() < 1e-4


@pytest.mark.parametrize("size", [(224, 224), (64, 64), (130, 173), (300, 400), (260, 346)])
def test_float_output_is_uint8_over_255(size):
    frame = random_frame(np.random.default_rng(1), 0.3)
    as_float = resize_frame(frame, size, out=np.empty((3, *size), np.float32), scale=255.0)
    np.testing.assert_array_equal(as_float, resize_frame(frame, size).astype(np.float32)
                                  / np.float32(255))


def test_growing_and_equal_sizes_use_bilinear_and_copy():
    frame = random_frame(np.random.default_rng(2), 0.3, (2, 60, 80))
    np.testing.assert_array_equal(resize_frame(frame, (60, 80)), frame)
    grown = resize_frame(frame, (120, 160))
    np.testing.assert_array_equal(grown[1], cv2.resize(frame[1], (160, 120),
                                                       interpolation=cv2.INTER_LINEAR))


def test_saturated_input_stays_255_and_empty_stays_0():
    full = np.full((1, 260, 346), 255, np.uint8)
    assert (resize_frame(full, (224, 224)) == 255).all()
    assert not resize_frame(np.zeros_like(full), (224, 224)).any()


@pytest.mark.parametrize("src,dst", [(346, 224), (260, 64), (10, 3), (7, 7), (8, 4)])
def test_area_taps_cover_each_output_with_unit_weight(src, dst):
    first, weight = area_taps(src, dst)
    np.testing.assert_allclose(weight.sum(axis=1), 1.0, rtol=1e-6)
    assert (first >= 0).all() and (first + weight.shape[1] <= src).all()


@pytest.mark.parametrize("src,dst", [(4, 8), (5, 0)])
def test_area_taps_refuse_growing(src, dst):
    with pytest.raises(ValueError, match="0 < dst <= src"):
        area_taps(src, dst)
