"""Augmentations: labels stay on the pixels, event transforms follow the encoders, seeding."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from evgrasp.data import GraspDataModule
from evgrasp.data.dataset import SeededEpochSampler
from evgrasp.data.toy import write_toy_frames
from evgrasp.data.transforms import (
    ChannelGain,
    Compose,
    EventDropout,
    EventNoise,
    Frame,
    RandomAffine,
    boxes_of,
    default_augmentation,
)
from evgrasp.errors import EvgraspError

CHANNELS = ("frequency", "sae", "lif")


def _drawn(h: int = 60, w: int = 80, box=(20, 15, 50, 35)) -> Frame:
    """A frame with a filled rectangle in every channel and that rectangle as its label."""
    x0, y0, x1, y1 = box
    image = np.zeros((3, h, w), np.uint8)
    image[:, y0:y1, x0:x1] = 200
    rect = np.array([[[x0, y0], [x1, y0], [x1, y1], [x0, y1]]], np.float32) / (w, h)
    pad = np.full((1, 4, 2), np.nan, np.float32)
    return Frame(image, np.concatenate([rect, pad]).astype(np.float32), CHANNELS)


def _lit_box(image: np.ndarray) -> tuple[float, float, float, float]:
    ys, xs = np.nonzero(image[0] > 100)  # bilinear edges: count pixels more than half lit
    return xs.min(), ys.min(), xs.max() + 1, ys.max() + 1


@pytest.mark.parametrize("seed", range(12))
@pytest.mark.parametrize("aspect", [1.0, 1.33])
def test_random_affine_moves_the_rectangle_with_the_pixels(seed, aspect):
    drawn = _drawn()
    frame = Frame(drawn.image, drawn.rects, drawn.channels, aspect)
    t = RandomAffine(degrees=30, scale=(0.8, 1.2), translate=0.1, hflip_p=0.5, vflip_p=0.5)
    out = t(frame, np.random.default_rng(seed))
    h, w = out.image.shape[1:]
    box = boxes_of(out.rects)[0] * (w, h, w, h)
    lit = _lit_box(out.image)
    # the box of the moved rectangle is the box of the moved pixels, within a pixel or two
    np.testing.assert_allclose(lit, np.clip(box, 0, (w, h, w, h)), atol=2.0)
    assert np.isnan(out.rects[1]).all()  # padding stays padding
    # a rotated rectangle stays a rectangle in the scene (sides at right angles in sensor units)
    px = out.rects[0] * (w * aspect, h)
    a, b = px[1] - px[0], px[3] - px[0]
    assert abs(a @ b) / (np.linalg.norm(a) * np.linalg.norm(b)) < 1e-3


def test_affine_flip_alone_mirrors_exactly():
    frame = _drawn()
    out = RandomAffine(degrees=0, scale=(1, 1), translate=0, hflip_p=1.0)(
        frame, np.random.default_rng(0))
    np.testing.assert_array_equal(out.image, frame.image[:, :, ::-1])
    np.testing.assert_allclose(boxes_of(out.rects)[0], [1 - 50 / 80, 15 / 60, 1 - 20 / 80, 35 / 60],
                               atol=1e-6)


def test_a_rectangle_pushed_out_of_the_frame_has_no_box():
    rects = np.array([[[1.2, 0.1], [1.5, 0.1], [1.5, 0.3], [1.2, 0.3]],
                      [[0.9, 0.1], [1.5, 0.1], [1.5, 0.3], [0.9, 0.3]]], np.float32)
    boxes = boxes_of(rects)
    assert np.isnan(boxes[0]).all()
    np.testing.assert_allclose(boxes[1], [0.9, 0.1, 1.0, 0.3], atol=1e-6)  # clipped


def _encode(n: np.ndarray) -> np.ndarray:
    return np.rint(255 * np.tanh(n / 2)).astype(np.uint8)


def test_event_noise_counts_like_the_encoder():
    counts = np.array([[0, 1, 3], [0, 0, 2]], np.float64)
    spikes = np.array([[0, 0, 1], [0, 0, 0]], np.float64)
    sae = np.array([[0, 40, 250], [0, 0, 90]], np.uint8)
    frame = Frame(np.stack([_encode(counts), sae, _encode(spikes)]),
                  np.full((1, 4, 2), np.nan, np.float32), CHANNELS)
    t = EventNoise(background_hz=100.0, hot_pixels=1, hot_pixel_hz=2000.0, p=1.0)
    out = t(frame, np.random.default_rng(3))
    rng = np.random.default_rng(3)  # the same draws: the p test, then the noise counts
    rng.random()
    m = t.noise_counts(rng, (2, 3))
    assert m.sum() > 0 and m.max() >= 10  # the hot pixel fired
    np.testing.assert_array_equal(out.image[0], _encode(counts + m))
    np.testing.assert_array_equal(out.image[2], _encode(spikes + m // 2))
    assert (out.image[1] >= sae).all()  # the latest event can only be later
    assert (out.image[1][m == 0] == sae[m == 0]).all() and (out.image[1][m > 0] > 0).all()


def test_event_dropout_removes_events_and_their_traces():
    counts = np.array([[0, 1, 6, 12]], np.float64)
    frame = Frame(np.stack([_encode(counts), np.array([[0, 80, 200, 250]], np.uint8),
                            _encode(np.array([[0, 0, 2, 5]], np.float64))]),
                  np.full((1, 4, 2), np.nan, np.float32), CHANNELS)
    out = EventDropout(rate=(0.99, 0.99), p=1.0)(frame, np.random.default_rng(0))
    kept = np.rint(2 * np.arctanh(np.minimum(out.image[0], 254.5) / 255))
    assert (kept <= counts).all() and kept.sum() < counts.sum()
    assert (out.image[1][kept == 0] == 0).all() and (out.image[2][kept == 0] == 0).all()
    same = EventDropout(rate=(0.0, 0.0), p=1.0)(frame, np.random.default_rng(0))
    np.testing.assert_array_equal(same.image, frame.image)


def test_channel_gain_scales_each_channel():
    frame = _drawn()
    out = ChannelGain(gain=(0.5, 0.5), p=1.0)(frame, np.random.default_rng(0))
    np.testing.assert_array_equal(out.image, np.rint(frame.image * 0.5).astype(np.uint8))
    np.testing.assert_array_equal(out.rects, frame.rects)


@pytest.mark.parametrize("make", [
    lambda: RandomAffine(hflip_p=-0.1), lambda: RandomAffine(scale=(0, 1)),
    lambda: RandomAffine(scale=(1.2, 1.1)), lambda: RandomAffine(translate=1.0),
    lambda: EventNoise(p=1.5), lambda: EventNoise(background_hz=-1),
    lambda: EventDropout(rate=(0.2, 1.0)), lambda: ChannelGain(gain=(0.0, 1.0)),
    lambda: ChannelGain(p=-1)])
def test_bad_options_are_clear_errors(make):
    with pytest.raises(EvgraspError):
        make()


@pytest.fixture
def takes(tmp_path):
    path = tmp_path / "takes.h5"
    write_toy_frames(path, n_frames=48, classes=("cup", "pen"), n_recordings=6,
                     class_per_recording=True, n_unlabelled=0, multi_grasp=True)
    return path


def _epoch_items(dm: GraspDataModule, workers: int) -> list[tuple]:
    loader = dm.train_dataloader()
    loader = DataLoader(loader.dataset, batch_size=None, sampler=loader.sampler,
                        num_workers=workers)
    return [(item["image"].numpy().copy(), item["boxes"].numpy().copy()) for item in loader]


def test_augmentation_is_the_same_in_any_worker_and_run(takes):
    kw = {"input_size": (24, 32), "augment": True, "num_workers": 0, "split": "image"}
    a = GraspDataModule([str(takes)], seed=5, **kw)
    b = GraspDataModule([str(takes)], seed=5, **kw)
    first, again = _epoch_items(a, workers=0), _epoch_items(b, workers=2)
    assert len(first) == len(again) == len(a.splits["train"])
    for (x1, b1), (x2, b2) in zip(first, again, strict=True):
        np.testing.assert_array_equal(x1, x2)
        np.testing.assert_array_equal(b1, b2)
    a.set_epoch(1)
    second = _epoch_items(a, workers=1)  # the next epoch: new order, new augmentation
    assert any(not np.array_equal(x1, x2) for (x1, _), (x2, _) in zip(first, second, strict=True))
    other = _epoch_items(GraspDataModule([str(takes)], seed=6, **kw), workers=0)
    assert any(not np.array_equal(x1, x2) for (x1, _), (x2, _) in zip(first, other, strict=True))


def test_augmented_items_keep_their_boxes_on_the_object(takes):
    dm = GraspDataModule([str(takes)], input_size=(48, 64), split="all", num_workers=0,
                         transform=Compose((RandomAffine(degrees=20, scale=(0.8, 1.2)),
                                            ChannelGain(p=1.0))))
    ds = dm.dataset("train")
    assert ds.augment and not dm.dataset("val").augment
    for epoch in range(3):
        for i in range(len(ds)):
            item = ds[(epoch, i)]
            boxes = item["boxes"].numpy()
            assert item["n_boxes"] >= 1 and np.isfinite(boxes[0]).all()
            lit = item["image"][1].numpy() > 0.3  # the toy object is lit in channel 1
            if lit.sum() < 20:
                continue  # moved (almost) out of the frame
            ys, xs = np.nonzero(lit)
            union = np.nanmin(boxes[:, :2], axis=0), np.nanmax(boxes[:, 2:], axis=0)
            got = np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]) / (64, 48, 64, 48)
            np.testing.assert_allclose(got, np.concatenate(union), atol=3 / 48)


def test_default_augmentation_runs_on_real_sized_frames():
    rng = np.random.default_rng(0)
    frame = Frame(rng.integers(0, 255, (3, 64, 64), dtype=np.uint8),
                  _drawn(64, 64).rects, CHANNELS, 346 / 260)
    out = default_augmentation()(frame, rng)
    assert out.image.shape == (3, 64, 64) and out.image.dtype == np.uint8
    assert out.rects.shape == frame.rects.shape


def test_sampler_yields_the_epoch_it_is_set_to():
    s = SeededEpochSampler(10, seed=1)
    first, again = list(s), list(s)  # iterating does not advance the epoch
    assert first == again and {e for e, _ in first} == {0}
    s.set_epoch(1)
    second = list(s)
    assert {e for e, _ in second} == {1} and sorted(i for _, i in second) == list(range(10))
    assert [i for _, i in first] != [i for _, i in second]
    other = SeededEpochSampler(10, seed=1)
    other.set_epoch(1)  # a resumed run is told its epoch by Lightning
    assert list(other) == second


def test_items_are_float_tensors_in_range(takes):
    dm = GraspDataModule([str(takes)], input_size=(24, 32), augment=True, num_workers=0,
                         split="all")
    batch = next(iter(dm.train_dataloader()))
    assert batch["image"].dtype == torch.float32
    assert 0.0 <= float(batch["image"].min()) and float(batch["image"].max()) <= 1.0
