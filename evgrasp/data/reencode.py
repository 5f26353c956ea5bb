"""Event-level augmentation: training windows encoded anew from the events every epoch.

A frames file fixes each window once: where it starts, how long it is, which events fall in it.
Augmenting the frame afterwards cannot move the window in time or thin out the events the way a
faster arm, another start of the recording or a less sensitive sensor would. Here the training
recordings are read again each epoch and encoded with the frames file's own encoder and the
same labels rule as ``evgrasp encode`` (the labels row at the window's end, within the file's
``label_tolerance_us``), after drawing per recording:

- an offset: every window ends up to ``max_offset_us`` earlier;
- a window length: ``window_us`` times ``1 +- window_jitter``;
- a time scale: the event and label times times ``1 +- time_scale`` (a faster or slower motion,
  seen through the same 20 ms windows and time constants);
- an event drop-out: a share of up to ``drop`` of the events removed at random.

Item ``k`` of a recording stays window ``k``: its class is the file's, its rectangles those of
the moved window. With every setting at 0 the frames are the frames file's, byte for byte.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from evgrasp.encode.config import EncoderConfig
from evgrasp.encode.stream import StreamEncoder
from evgrasp.errors import EvgraspError, FormatError
from evgrasp.events import Events
from evgrasp.labels import DEFAULT_TOLERANCE_US, GraspLabels, read_labels_csv, rect_to_bbox
from evgrasp.resize import resize_frame


@dataclass(frozen=True)
class EventAugment:
    """Ranges of the per-recording, per-epoch event-level augmentation (see the module doc)."""

    max_offset_us: int = 20_000
    window_jitter: float = 0.25
    time_scale: float = 0.2
    drop: float = 0.3

    def check(self) -> None:
        """Raise :class:`EvgraspError` for a range out of bounds (called by its users, not at
        construction: the CLI's parser builds it before any error can be reported)."""
        if not (isinstance(self.max_offset_us, (int, np.integer)) and self.max_offset_us >= 0):
            raise EvgraspError(f"reencode max_offset_us must be a whole number >= 0, not "
                               f"{self.max_offset_us!r}")
        for name, hi in (("window_jitter", 1.0), ("time_scale", 1.0), ("drop", 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v < hi):
                raise EvgraspError(f"reencode {name} must be in [0, {hi:g}), not {v!r}")

    def draw(self, rng: np.random.Generator, window_us: int) -> WindowPlan:
        """One recording's plan for one epoch."""
        return WindowPlan(
            offset_us=int(rng.integers(0, self.max_offset_us + 1)),
            window_us=max(1, int(round(window_us * rng.uniform(1 - self.window_jitter,
                                                               1 + self.window_jitter)))),
            scale=float(rng.uniform(1 - self.time_scale, 1 + self.time_scale)),
            drop=float(rng.uniform(0.0, self.drop)))


@dataclass(frozen=True)
class WindowPlan:
    """How one recording is encoded in one epoch."""

    offset_us: int
    window_us: int
    scale: float = 1.0
    drop: float = 0.0


def reencode_recording(events: Sequence[Events], labels: GraspLabels, cfg: EncoderConfig,
                       first_end_us: int, plan: WindowPlan, rng: np.random.Generator,
                       tolerance_us: int = DEFAULT_TOLERANCE_US
                       ) -> tuple[np.ndarray, list[str | None], list[np.ndarray]]:
    """Frames (n, C, H, W) uint8 of one recording's windows under ``plan``, with each
    window's class name (None: unlabelled) and rectangles (K, 4, 2) in sensor pixels.

    ``first_end_us`` is the end of the frames file's first window of the recording: window
    ``k`` here ends at ``scale * (first_end_us + k * stride) - offset``.
    """
    s = plan.scale
    stride = max(1, int(round(cfg.stride_us * s)))
    t0 = int(round(s * first_end_us)) - plan.offset_us - plan.window_us
    run_cfg = replace(cfg, window_us=plan.window_us, stride_us=stride, t0_us=t0)
    if t0 < 0:  # windows before time 0: the same windows, the events shifted up
        shift = -t0
        run_cfg = replace(run_cfg, t0_us=0)
    else:
        shift = 0
    enc: StreamEncoder | None = None
    batches = []
    for chunk in events:
        if enc is None:
            enc = StreamEncoder(run_cfg, chunk.sensor_size)
        if plan.drop > 0:
            chunk = chunk[rng.random(len(chunk)) >= plan.drop]
        if s != 1.0 or shift:
            t = np.round(chunk.t * s).astype(np.int64) + shift if s != 1.0 else chunk.t + shift
            chunk = Events(t, chunk.x, chunk.y, chunk.p, chunk.sensor_size, chunk.camera)
        batches.extend(enc.iter_push(chunk))
    if enc is None:
        raise EvgraspError("no events to encode")
    batches.extend(enc.iter_flush())
    frames = np.concatenate([b[0] for b in batches]) if batches else np.zeros((0,), np.uint8)
    t_end = np.concatenate([b[2] for b in batches]) if batches else np.zeros(0, np.int64)
    names, rects = [], []
    for te in t_end:
        name, r = labels.for_window(int(round((int(te) - shift) / s)), tolerance_us)
        names.append(name)
        rects.append(r)
    return frames, names, rects


class EpochReencoder:
    """The training items of a frames file, encoded anew from their recordings for each epoch.

    ``items`` are the frames file's (file index, frame index) of the training split, in the
    dataset's order. :meth:`epoch` gives, for a seed and epoch, every item's image resized to
    ``input_size`` (uint8, n x C x H x W) and its rectangles (normalised like
    :class:`~evgrasp.data.FrameLabels.rects`), with ``ok`` False where the moved window has no
    label (the caller keeps the file's frame there). The result is a pure function of
    ``(seed, epoch)``, so each DataLoader worker or DDP rank computes the same.
    """

    def __init__(self, frames_paths: Sequence[str | os.PathLike], items_file: np.ndarray,
                 items_frame: np.ndarray, input_size: Sequence[int], augment: EventAugment,
                 events_dir: str | os.PathLike | None = None, max_rects: int = 1):
        import h5py

        from evgrasp.io import open_recording

        augment.check()
        self.augment = augment
        self.input_size = (int(input_size[0]), int(input_size[1]))
        self.max_rects = int(max_rects)
        self.n = len(items_frame)
        # per (file, recording): its source, labels, first window end and the items it has
        self.recordings: list[dict] = []
        index: dict[tuple[int, int], int] = {}
        self.item_rec = np.empty(self.n, np.int64)
        self.item_k = np.empty(self.n, np.int64)
        for fi, path in enumerate(frames_paths):
            with h5py.File(path, "r") as f:
                attrs = dict(f.attrs)
                sources = [s.decode() if isinstance(s, bytes) else str(s)
                           for s in np.atleast_1d(attrs.get("sources", []))]
                rec_of = f["recording"][:] if "recording" in f else np.zeros(
                    len(f["t_end_us"]), np.int32)
                t_end = f["t_end_us"][:]
                width, height = int(attrs["width"]), int(attrs["height"])
            cfg = EncoderConfig.from_attrs(attrs)
            tolerance = int(attrs.get("label_tolerance_us", DEFAULT_TOLERANCE_US))
            mine = np.flatnonzero(items_file == fi)
            for r in np.unique(rec_of[items_frame[mine]]):
                if r >= len(sources):
                    raise FormatError(path, f"recording {r} is not in the file's sources")
                src = self._find(Path(sources[r]), events_dir, path)
                csv = src.with_suffix(".csv")
                if not csv.is_file():
                    raise EvgraspError(f"{csv}: labels file missing (encoding training windows "
                                       "from the events needs each recording's labels CSV)")
                rec = open_recording(src)
                if rec.sensor_size != (width, height):
                    raise FormatError(src, f"sensor {rec.sensor_size} is not the frames "
                                           f"file's {width} x {height}")
                frames_of_r = np.flatnonzero(rec_of == r)
                index[(fi, int(r))] = len(self.recordings)
                self.recordings.append({
                    "path": src, "labels": read_labels_csv(csv, rec.sensor_size), "cfg": cfg,
                    "first_frame": int(frames_of_r[0]), "first_end": int(t_end[frames_of_r[0]]),
                    "tolerance": tolerance, "size": (width, height)})
            for i in mine:
                r = index[(fi, int(rec_of[items_frame[i]]))]
                self.item_rec[i] = r
                self.item_k[i] = int(items_frame[i]) - self.recordings[r]["first_frame"]

    @staticmethod
    def _find(source: Path, events_dir: str | os.PathLike | None, frames_path) -> Path:
        """The recording a frames file names: in ``events_dir`` by name, else its stored path."""
        candidates = ([Path(events_dir) / source.name] if events_dir is not None else []) + [source]
        for c in candidates:
            if c.is_file():
                return c
        where = f" or in {events_dir}" if events_dir is not None else ""
        raise EvgraspError(f"{source}: recording of {frames_path} not found{where} (give "
                           "--data.events_dir, the directory that holds the recordings)")

    def epoch(self, seed: int, epoch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(images, rects, ok)`` of every item for this epoch (see the class doc)."""
        from evgrasp.io import open_recording

        h, w = self.input_size
        images, rects, ok = None, None, np.zeros(self.n, bool)
        for r, rec in enumerate(self.recordings):
            rng = np.random.default_rng([seed, epoch, r, 31])
            plan = self.augment.draw(rng, rec["cfg"].window_us)
            frames, names, found = reencode_recording(
                open_recording(rec["path"]).chunks(), rec["labels"], rec["cfg"],
                rec["first_end"], plan, rng, rec["tolerance"])
            if images is None:
                c = frames.shape[1] if frames.ndim == 4 else len(rec["cfg"].channels)
                images = np.zeros((self.n, c, h, w), np.uint8)
                rects = np.full((self.n, self.max_rects, 4, 2), np.nan, np.float32)
            scale = np.array(rec["size"], np.float32)
            for i in np.flatnonzero(self.item_rec == r):
                k = int(self.item_k[i])
                if k >= len(frames) or names[k] is None or not len(found[k]):
                    continue
                boxes = rect_to_bbox(found[k])
                keep = found[k][~np.isnan(boxes).any(axis=1)][:self.max_rects]
                if not len(keep):
                    continue
                resize_frame(frames[k], (h, w), out=images[i])
                rects[i, :len(keep)] = keep / scale
                ok[i] = True
        if images is None:
            images = np.zeros((0, 1, h, w), np.uint8)
            rects = np.zeros((0, self.max_rects, 4, 2), np.float32)
        return images, rects, ok
