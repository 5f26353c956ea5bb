"""Seeded, composable augmentations of an encoded frame and its grasp rectangles.

A transform is a frozen dataclass called as ``transform(frame, rng) -> frame``: it takes all its
randomness from ``rng``, so the dataset decides the seeding (:class:`~evgrasp.data.FramesDataset`
draws one generator per item from ``(seed, epoch, index)``: the same augmented item in any
DataLoader worker and any DDP rank). Geometry moves the pixels and every grasp rectangle together;
the axis-aligned boxes the model regresses are recomputed from the moved rectangles and clipped
(:func:`boxes_of`). The event transforms change the frequency / SAE / LIF channels the way extra or
missing events would have changed the encoders' output (formulas of ``docs/encoding.md``,
"The three encodings"); they work on the frame as given, so after a resize one frame pixel stands
for the sensor pixels it covers (a rate per frame pixel, not per sensor pixel).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import cv2
import numpy as np

from evgrasp.errors import EvgraspError


@dataclass(frozen=True)
class Frame:
    """One training item before it becomes tensors.

    ``image`` uint8 (C, H, W); ``rects`` float32 (K, 4, 2) grasp rectangles, corners as (x, y)
    normalised to [0, 1] by the image width / height, NaN rows padding; ``channels`` the channel
    names (``frequency``, ``sae``, ``lif``, ...); ``pixel_aspect`` the width of a frame pixel over
    its height in sensor pixels (a 346 x 260 sensor resized to 64 x 64: 1.33), so that rotations
    are rigid in the scene and not in the squeezed frame.
    """

    image: np.ndarray
    rects: np.ndarray
    channels: tuple[str, ...]
    pixel_aspect: float = 1.0


class Transform:
    """Base of the augmentations: ``transform(frame, rng) -> frame`` (see the module docstring)."""

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        raise NotImplementedError


def _check_p(name: str, p: float) -> None:
    if not (0.0 <= p <= 1.0):
        raise EvgraspError(f"{name} must be a probability in [0, 1], not {p}")


@dataclass(frozen=True)
class Compose(Transform):
    """The transforms in order, each drawing from the same generator."""

    transforms: Sequence[Transform] = ()

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        for t in self.transforms:
            frame = t(frame, rng)
        return frame


@dataclass(frozen=True)
class RandomAffine(Transform):
    """Rotation (uniform in +-``degrees``), scale (uniform in ``scale``), translation (up to
    ``translate`` of the width / height), horizontal / vertical flips; applied with probability
    ``p`` to the image (bilinear, zero fill) and to every rectangle alike."""

    degrees: float = 10.0
    scale: tuple[float, float] = (0.9, 1.1)
    translate: float = 0.1
    hflip_p: float = 0.5
    vflip_p: float = 0.0
    p: float = 1.0

    def __post_init__(self) -> None:
        for name in ("hflip_p", "vflip_p", "p"):
            _check_p(f"RandomAffine.{name}", getattr(self, name))
        lo, hi = self.scale
        if not (0 < lo <= hi and math.isfinite(hi)):
            raise EvgraspError(f"RandomAffine.scale must be 0 < low <= high, not {self.scale}")
        if not (0 <= self.translate < 1) or not (0 <= self.degrees <= 180):
            raise EvgraspError("RandomAffine: translate must be in [0, 1) and degrees in "
                               f"[0, 180], not {self.translate} and {self.degrees}")

    def matrix(self, rng: np.random.Generator, size: tuple[int, int],
               pixel_aspect: float = 1.0) -> np.ndarray:
        """A random 2 x 3 affine map of frame pixel coordinates, (H, W) = ``size``."""
        h, w = size
        angle = math.radians(rng.uniform(-self.degrees, self.degrees))
        s = rng.uniform(*self.scale)
        fx = -1.0 if rng.random() < self.hflip_p else 1.0
        fy = -1.0 if rng.random() < self.vflip_p else 1.0
        tx, ty = rng.uniform(-self.translate, self.translate, 2) * (w, h)
        c, si = math.cos(angle), math.sin(angle)
        # rotate and scale in isotropic (sensor-proportional) units: D^-1 R S F D
        d = np.diag([pixel_aspect, 1.0])
        core = np.linalg.inv(d) @ (s * np.array([[c, -si], [si, c]])) @ np.diag([fx, fy]) @ d
        centre = np.array([w / 2.0, h / 2.0])
        offset = centre + (tx, ty) - core @ centre
        return np.hstack([core, offset[:, None]])

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        if rng.random() >= self.p:
            return frame
        c, h, w = frame.image.shape
        m = self.matrix(rng, (h, w), frame.pixel_aspect)
        # labels put pixel i's centre at i + 0.5, OpenCV at i: the same map in its coordinates
        m_cv = m.copy()
        m_cv[:, 2] += m[:, :2] @ (0.5, 0.5) - 0.5
        hwc = np.ascontiguousarray(frame.image.transpose(1, 2, 0))
        out = np.empty_like(hwc)
        for k in range(0, c, 4):  # OpenCV warps up to 4 channels at once
            part = np.ascontiguousarray(hwc[:, :, k:k + 4])
            warped = cv2.warpAffine(part, m_cv, (w, h), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            out[:, :, k:k + 4] = warped.reshape(h, w, -1)
        px = frame.rects * np.array([w, h], np.float32)
        moved = px @ m[:, :2].T.astype(np.float32) + m[:, 2].astype(np.float32)
        rects = (moved / np.array([w, h], np.float32)).astype(np.float32)
        return replace(frame, image=out.transpose(2, 0, 1), rects=rects)


def _count(value: np.ndarray) -> np.ndarray:
    """The count n behind an encoded value 255 tanh(n / 2) (frequency, LIF spikes), rounded."""
    v = np.minimum(value.astype(np.float64), 254.5) / 255.0
    return np.rint(2.0 * np.arctanh(v))


def _encode_count(n: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(255.0 * np.tanh(n / 2.0)), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class EventNoise(Transform):
    """Background-activity and hot-pixel events added to the frame, as the encoders count them.

    Per frame pixel a Poisson number m of noise events (``background_hz`` per pixel over the
    ``window_us`` window, plus ``hot_pixel_hz`` at ``hot_pixels`` random pixels). frequency:
    n -> n + m. SAE: the latest event time becomes the later of the old one and the latest of m
    uniform times. LIF: m // 2 more spikes (two events a few ms apart cross the threshold 1.2 with
    weight 1 and a leak of 0.02 per ms). Applied with probability ``p``.
    """

    background_hz: float = 5.0
    hot_pixels: int = 2
    hot_pixel_hz: float = 500.0
    window_us: int = 20_000
    p: float = 0.5

    def __post_init__(self) -> None:
        _check_p("EventNoise.p", self.p)
        if self.background_hz < 0 or self.hot_pixel_hz < 0 or self.hot_pixels < 0:
            raise EvgraspError("EventNoise: rates and hot_pixels must not be negative")
        if self.window_us <= 0:
            raise EvgraspError(f"EventNoise.window_us must be positive, not {self.window_us}")

    def noise_counts(self, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
        seconds = self.window_us * 1e-6
        m = rng.poisson(self.background_hz * seconds, shape).astype(np.float64)
        if self.hot_pixels:
            flat = rng.choice(shape[0] * shape[1], size=min(self.hot_pixels, m.size), replace=False)
            m.flat[flat] += rng.poisson(self.hot_pixel_hz * seconds, len(flat))
        return m

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        if rng.random() >= self.p:
            return frame
        m = self.noise_counts(rng, frame.image.shape[1:])
        hit = m > 0
        if not hit.any():
            return frame
        image = frame.image.copy()
        for k, name in enumerate(frame.channels):
            ch = image[k]
            if name == "frequency":
                image[k] = _encode_count(_count(ch) + m)
            elif name == "sae":
                latest = rng.random(ch.shape) ** (1.0 / np.maximum(m, 1.0))  # max of m uniforms
                noisy = np.rint(255.0 * latest).astype(np.uint8)
                image[k] = np.where(hit, np.maximum(ch, noisy), ch)
            elif name == "lif":
                image[k] = _encode_count(_count(ch) + m // 2)
        return replace(frame, image=image)


@dataclass(frozen=True)
class EventDropout(Transform):
    """A share of the events dropped (drawn uniformly in ``rate``), as the encoders count it.

    frequency: n -> Binomial(n, 1 - q); where no event is left, SAE and LIF become 0; LIF spikes
    S -> Binomial(S, 1 - q); SAE keeps its value elsewhere (the latest event survives with
    probability 1 - q; its time is otherwise near it in a dense pixel). Probability ``p``.
    """

    rate: tuple[float, float] = (0.0, 0.3)
    p: float = 0.5

    def __post_init__(self) -> None:
        _check_p("EventDropout.p", self.p)
        lo, hi = self.rate
        if not (0 <= lo <= hi < 1):
            raise EvgraspError(f"EventDropout.rate must be 0 <= low <= high < 1, not {self.rate}")

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        if rng.random() >= self.p:
            return frame
        q = rng.uniform(*self.rate)
        names = list(frame.channels)
        if "frequency" not in names:
            return frame
        image = frame.image.copy()
        f = names.index("frequency")
        n = _count(image[f]).astype(np.int64)
        kept = rng.binomial(n, 1.0 - q)
        image[f] = _encode_count(kept.astype(np.float64))
        empty = kept == 0
        for k, name in enumerate(names):
            if name == "sae":
                image[k][empty] = 0
            elif name == "lif":
                s = rng.binomial(_count(image[k]).astype(np.int64), 1.0 - q)
                image[k] = np.where(empty, 0, _encode_count(s.astype(np.float64)))
        return replace(frame, image=image)


@dataclass(frozen=True)
class ChannelGain(Transform):
    """Each channel's intensity times a factor drawn uniformly in ``gain`` (clipped to 255),
    with probability ``p``: event rates and contrast differ between scenes and cameras."""

    gain: tuple[float, float] = (0.8, 1.2)
    p: float = 0.5

    def __post_init__(self) -> None:
        _check_p("ChannelGain.p", self.p)
        lo, hi = self.gain
        if not (0 < lo <= hi and math.isfinite(hi)):
            raise EvgraspError(f"ChannelGain.gain must be 0 < low <= high, not {self.gain}")

    def __call__(self, frame: Frame, rng: np.random.Generator) -> Frame:
        if rng.random() >= self.p:
            return frame
        g = rng.uniform(*self.gain, size=(frame.image.shape[0], 1, 1))
        image = np.clip(np.rint(frame.image * g), 0, 255).astype(np.uint8)
        return replace(frame, image=image)


def default_augmentation(hflip_p: float = 0.5, translate: float = 0.1) -> Compose:
    """What ``--data.augment true`` applies: a random affine map, event noise and drop-out,
    channel gains."""
    return Compose((RandomAffine(hflip_p=hflip_p, translate=translate), EventDropout(),
                    EventNoise(), ChannelGain()))


def boxes_of(rects: np.ndarray) -> np.ndarray:
    """Axis-aligned boxes (K, 4) of normalised rectangles (K, 4, 2), clipped to [0, 1]; a
    rectangle moved wholly outside the frame (or a padding row) gives a NaN row."""
    rects = np.asarray(rects, np.float32).reshape(-1, 4, 2)
    boxes = np.concatenate([rects.min(axis=1), rects.max(axis=1)], axis=1)
    boxes = np.clip(boxes, 0.0, 1.0)
    gone = ~((boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1]))
    boxes[gone] = np.nan
    return boxes.astype(np.float32)
