"""Frames of a frames file as PNG images or an MP4 video: channels side by side, labels drawn."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import h5py
import numpy as np

from evgrasp.errors import EvgraspError
from evgrasp.framesfile import read_meta
from evgrasp.utils import progress as progress_bar
from evgrasp.video import FrameWriter

HEADER_PX = 14
BOX_COLOUR = (0, 255, 0)        # BGR: axis-aligned grasp box
OPENING_COLOUR = (0, 0, 255)    # edges p1->p2 and p3->p4 (along the gripper's opening)
JAW_COLOUR = (255, 160, 0)      # edges p2->p3 and p4->p1 (the jaws)


def render_frame(frame: np.ndarray, channels: list[str], header: str = "",
                 bbox: np.ndarray | None = None, grasps: np.ndarray | None = None,
                 scale: int = 1) -> np.ndarray:
    """One (C, H, W) uint8 frame as a BGR image: a text header over the channels side by side.

    ``bbox`` (4,) and ``grasps`` (K, 4, 2) are in sensor pixels and drawn on every panel.
    """
    c, h, w = frame.shape
    hs, ws = h * scale, w * scale
    top = HEADER_PX * scale
    image = np.zeros((top + hs, c * ws + (c - 1) * scale, 3), np.uint8)
    image[top:, :] = 64  # separator colour between the panels
    for i in range(c):
        panel = frame[i]
        if scale != 1:
            panel = cv2.resize(panel, (ws, hs), interpolation=cv2.INTER_NEAREST)
        x0 = i * (ws + scale)
        image[top:, x0:x0 + ws] = panel[:, :, None]
        name = channels[i] if i < len(channels) else f"ch{i}"
        cv2.putText(image, name, (x0 + 2 * scale, top + 10 * scale), cv2.FONT_HERSHEY_PLAIN,
                    0.7 * scale, (0, 200, 255), max(1, scale // 2), cv2.LINE_AA)
        offset = np.array([x0, top], np.float64)
        if bbox is not None and np.all(np.isfinite(bbox)):
            b = np.rint(np.asarray(bbox, np.float64) * scale).astype(np.int64)
            cv2.rectangle(image, (int(b[0] + x0), int(b[1] + top)), (int(b[2] + x0), int(b[3] + top)),
                          BOX_COLOUR, 1)
        if grasps is not None:
            for rect in np.asarray(grasps, np.float64).reshape(-1, 4, 2):
                pts = np.rint(rect * scale + offset).astype(np.int32)
                for k in range(4):
                    colour = OPENING_COLOUR if k % 2 == 0 else JAW_COLOUR
                    cv2.line(image, tuple(map(int, pts[k])), tuple(map(int, pts[(k + 1) % 4])),
                             colour, 1, cv2.LINE_8)
    if header:
        cv2.putText(image, header, (2 * scale, 11 * scale), cv2.FONT_HERSHEY_PLAIN, 0.8 * scale,
                    (255, 255, 255), max(1, scale // 2), cv2.LINE_AA)
    return image


def selected_frames(n_frames: int, start: int = 0, stop: int | None = None, every: int = 1) -> range:
    """Indices ``start, start+every, ... < stop`` (negative start/stop count from the end)."""
    if every < 1:
        raise EvgraspError(f"--every must be at least 1, not {every}")
    indices = range(n_frames)[slice(start, stop, every)]
    if len(indices) == 0:
        raise EvgraspError(f"no frame selected (the file has {n_frames} frames; "
                           f"start {start}, stop {stop}, every {every})")
    return indices


def show(frames_path: str | os.PathLike, out: str | os.PathLike, start: int = 0,
         stop: int | None = None, every: int = 1, fps: float | None = None, scale: int = 1,
         force: bool = False, progress: bool = False) -> int:
    """Write the selected frames as ``OUT/frame_NNNNNN.png`` (NNNNNN: the frame's index) or
    as one video (OUT ending with a :data:`~evgrasp.video.VIDEO_CODECS` extension, OpenCV);
    returns the number of frames written. ``fps`` defaults to real time."""
    meta = read_meta(frames_path)
    out = Path(out)
    if scale < 1:
        raise EvgraspError(f"--scale must be at least 1, not {scale}")
    indices = selected_frames(meta.n_frames, start, stop, every)
    stride_us = int(meta.attrs.get("stride_us", 20_000) or 20_000)
    if fps is None:
        fps = 1e6 / (stride_us * every)
    if fps <= 0:
        raise EvgraspError(f"--fps must be positive, not {fps}")
    with (progress_bar(len(indices), unit="frame", desc="show", enabled=progress) as bar,
          h5py.File(meta.path, "r") as f, _ShowWriter(out, fps, force=force) as writer):
        frames = f["frames"]
        class_id = f["labels/class_id"][:]
        bboxes = f["labels/bbox"][:]
        offsets = f["labels/grasp_offsets"][:]
        grasps = f["labels/grasps"]
        t_start = f["t_start_us"][:]
        for i in indices:
            cid = int(class_id[i])
            label = meta.classes[cid] if 0 <= cid < len(meta.classes) else ""
            header = f"#{i}  t=+{(t_start[i] - t_start[0]) / 1000:.1f} ms  {label}".rstrip()
            rects = grasps[offsets[i]:offsets[i + 1]] if offsets[i + 1] > offsets[i] else None
            writer.write(render_frame(frames[i], meta.channels, header,
                                      bboxes[i] if cid >= 0 else None, rects, scale), index=i)
            bar.update(1)
    return len(indices)


class _ShowWriter(FrameWriter):
    png_error = "cannot write PNG images here"
