"""Tiny synthetic frames files for tests and benchmarks (written through :class:`FramesWriter`).

Each frame shows one bright object whose texture names its class (class k: stripes with a period
of k + 2 pixels, a different orientation per parity) at a random place; its grasp rectangles
are the object's outline and, with ``multi_grasp``, a second, smaller rectangle inside it.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from evgrasp.channels import CHANNELS
from evgrasp.framesfile import FramesWriter
from evgrasp.utils import atomic_output


def toy_frame(class_id: int, box: Sequence[int], size: tuple[int, int]) -> np.ndarray:
    """A (3, H, W) uint8 frame with class ``class_id``'s texture inside ``box`` (x0, y0, x1, y1)."""
    w, h = size
    x0, y0, x1, y1 = box
    yy, xx = np.mgrid[y0:y1, x0:x1]
    coord = xx if class_id % 2 == 0 else yy
    stripes = ((coord // (class_id // 2 + 2)) % 2).astype(np.uint8)
    frame = np.zeros((3, h, w), np.uint8)
    frame[0, y0:y1, x0:x1] = 60 + 190 * stripes
    frame[1, y0:y1, x0:x1] = 200
    frame[2, y0:y1, x0:x1] = 255 * stripes
    return frame


def write_toy_frames(path: str | os.PathLike, n_frames: int = 48, classes: Sequence[str] = ("a", "b", "c"),
                     sensor_size: tuple[int, int] = (64, 48), n_unlabelled: int = 2,
                     multi_grasp: bool = False, n_recordings: int = 1, seed: int = 0,
                     force: bool = True, class_per_recording: bool = False) -> None:
    """Write a frames file of ``n_frames`` labelled frames (+ ``n_unlabelled``), classes cycling
    frame by frame, or (``class_per_recording``) recording by recording, as real takes are."""
    rng = np.random.default_rng(seed)
    w, h = sensor_size
    with atomic_output(path, force=force) as tmp:
        with FramesWriter(tmp, CHANNELS, sensor_size, classes=classes,
                          attrs={"window_us": 20_000, "stride_us": 20_000, "lif_threshold": 1.2}) as fw:
            recs = [fw.add_source(f"toy_{r}.aedat4") for r in range(n_recordings)]
            for i in range(n_frames + n_unlabelled):
                labelled = i < n_frames
                rec = i * n_recordings // (n_frames + n_unlabelled)
                k = rec % len(classes) if class_per_recording else i % len(classes)
                bw, bh = int(rng.integers(w // 4, w // 2)), int(rng.integers(h // 4, h // 2))
                x0, y0 = int(rng.integers(0, w - bw)), int(rng.integers(0, h - bh))
                frame = toy_frame(k, (x0, y0, x0 + bw, y0 + bh), sensor_size)
                rect = np.array([[x0, y0], [x0 + bw, y0], [x0 + bw, y0 + bh], [x0, y0 + bh]], np.float32)
                rects = [rect]
                if multi_grasp:
                    cx = x0 + bw / 2
                    rects.append(np.array([[cx - 2, y0], [cx + 2, y0], [cx + 2, y0 + bh], [cx - 2, y0 + bh]],
                                          np.float32))
                t = np.array([i * 20_000], np.int64)
                fw.append(frame[None], t, t + 20_000, [classes[k] if labelled else None],
                          [np.stack(rects) if labelled else np.zeros((0, 4, 2), np.float32)],
                          recording=recs[rec])
