"""LightningDataModule over frames files: labelled frames, seeded splits, lazily opened HDF5."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import pytorch_lightning as pl
from torch.utils.data import DataLoader

from evgrasp.data.dataset import (
    FrameLabels,
    FramesDataset,
    SeededEpochSampler,
    encoder_attrs,
    load_images,
    load_labels,
    merged_classes,
    open_metas,
)
from evgrasp.data.reencode import EpochReencoder, EventAugment
from evgrasp.data.transforms import Transform
from evgrasp.errors import EvgraspError

Split = Literal["image", "recording", "object", "all"]
TestOn = Literal["test", "holdout"]
#: what the test figures of each split measure (written beside them in the metrics file)
PROTOCOLS = {
    "image": "image-wise: random frames, neighbours of training frames (the paper's protocol)",
    "recording": "recording-wise: whole recordings never seen in training",
    "object": "object-wise: classes never seen in training",
    "all": "every labelled frame of the given files",
    "holdout": "image-wise: random frames held out of the training recordings (the paper's "
               "protocol)",
}
#: ``cache=None`` keeps the resized frames in memory up to this size (all splits together)
CACHE_AUTO_BYTES = 1 << 30


def split_indices(labels: FrameLabels, split: str, val_fraction: float, test_fraction: float,
                  seed: int, class_names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Indices of the train/val/test frames.

    ``image``: a seeded random permutation of all frames (the paper's protocol: test frames are
    neighbours of training frames). ``recording``: whole recordings, stratified by class (see
    :func:`recording_split`). ``object``: whole classes go to one split (classes shuffled with
    the seed, then test and val filled until they hold at least their fraction of the frames;
    the test classes are unseen in training). ``all``: every frame in every split (to validate
    or test on a separate file).
    """
    n = len(labels)
    if not (0 <= val_fraction < 1 and 0 <= test_fraction < 1 and val_fraction + test_fraction < 1):
        raise EvgraspError(f"val_fraction {val_fraction} and test_fraction {test_fraction} must be in "
                           "[0, 1) with a sum below 1")
    rng = np.random.default_rng(seed)
    if split == "all":
        every = np.arange(n)
        return {"train": every, "val": every, "test": every}
    if split == "image":
        perm = rng.permutation(n)
        n_test = int(round(test_fraction * n)) if test_fraction > 0 else 0
        n_val = int(round(val_fraction * n)) if val_fraction > 0 else 0
        n_test, n_val = max(n_test, int(test_fraction > 0)), max(n_val, int(val_fraction > 0))
        if n_test + n_val >= n:
            raise EvgraspError(f"{n} labelled frames are too few for a {split}-wise split")
        return {"test": np.sort(perm[:n_test]), "val": np.sort(perm[n_test:n_test + n_val]),
                "train": np.sort(perm[n_test + n_val:])}
    if split == "recording":
        return recording_split(labels, val_fraction, test_fraction, seed, class_names)
    if split != "object":
        raise EvgraspError(f"unknown split {split!r} (image, recording, object or all)")
    key = labels.class_id
    groups = rng.permutation(np.unique(key))
    sizes = {g: int((key == g).sum()) for g in groups}
    out: dict[str, list] = {"test": [], "val": [], "train": []}
    filled = {"test": 0, "val": 0}
    goal = {"test": test_fraction * n, "val": val_fraction * n}
    for g in groups:
        name = next((s for s in ("test", "val") if goal[s] > 0 and filled[s] < goal[s]), "train")
        out[name].append(g)
        filled[name] = filled.get(name, 0) + sizes[g]
    if not out["train"] or any(goal[s] > 0 and not out[s] for s in ("test", "val")):
        raise EvgraspError(f"{len(groups)} {split}s are too few for a {split}-wise train/val/test split")
    return {s: np.flatnonzero(np.isin(key, out[s])) for s in out}


def recording_split(labels: FrameLabels, val_fraction: float, test_fraction: float, seed: int,
                    class_names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Whole recordings to train/val/test, stratified by class and seeded.

    A recording's class is the class of most of its labelled frames. The recordings of every
    class are shuffled (one generator seeded with ``seed``, classes in id order) and dealt out:
    ``round(test_fraction x n)`` to test and ``round(val_fraction x n)`` to val, at least one each
    when the fraction is above 0, and at least one to train. So every class has recordings in
    every split, no recording is in two, and the test frames come from recordings the model
    never saw (the figure a user meets on a new recording day). A class with fewer recordings
    than that needs is an :class:`EvgraspError` naming it.
    """
    rng = np.random.default_rng(seed)
    groups, inverse = np.unique(labels.group, return_inverse=True)
    # majority class of each recording
    counts = np.zeros((len(groups), int(labels.class_id.max(initial=0)) + 1), np.int64)
    np.add.at(counts, (inverse, labels.class_id), 1)
    group_class = counts.argmax(axis=1)
    need = 1 + int(val_fraction > 0) + int(test_fraction > 0)
    chosen: dict[str, list[int]] = {"train": [], "val": [], "test": []}
    for c in np.unique(group_class):
        members = rng.permutation(np.flatnonzero(group_class == c))
        n = len(members)
        if n < need:
            name = class_names[c] if class_names is not None and c < len(class_names) else str(c)
            parts = "/".join(s for s, f in (("train", 1), ("val", val_fraction),
                                            ("test", test_fraction)) if f > 0)
            raise EvgraspError(f"class {name!r} has {n} recording(s); a recording-wise {parts} "
                               f"split needs at least {need} per class")
        n_test = max(int(round(test_fraction * n)), 1) if test_fraction > 0 else 0
        n_val = max(int(round(val_fraction * n)), 1) if val_fraction > 0 else 0
        while n_test + n_val > n - 1:  # keep a training recording: take from the larger one
            if n_val >= n_test and n_val > int(val_fraction > 0):
                n_val -= 1
            else:
                n_test -= 1
        chosen["test"] += members[:n_test].tolist()
        chosen["val"] += members[n_test:n_test + n_val].tolist()
        chosen["train"] += members[n_test + n_val:].tolist()
    return {s: np.flatnonzero(np.isin(inverse, chosen[s])) for s in ("train", "val", "test")}


def holdout_split(train: np.ndarray, group: np.ndarray, fraction: float,
                  seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, holdout): ``fraction`` of the frames of every training recording, drawn at random
    (seeded), held out of training. Tested on, they give the image-wise figure of a model
    trained on a recording-wise split: one training run, both protocols. Where ``fraction``
    of a recording is not a whole number of frames, it is rounded up or down at random, in
    proportion (short recordings: 0.1 of 5 frames holds one frame out of every other one)."""
    rng = np.random.default_rng([seed, 1])
    held = []
    for g in np.unique(group[train]):
        members = train[group[train] == g]
        share = fraction * len(members)
        k = int(np.floor(share)) + int(rng.random() < share - np.floor(share))
        held.append(rng.choice(members, size=k, replace=False))
    holdout = np.sort(np.concatenate(held)) if held else np.zeros(0, np.int64)
    return np.setdiff1d(train, holdout), holdout


class FramesLoaders(pl.LightningDataModule):
    """The loaders of a data module with a ``dataset(name)`` method: the training split in the
    seeded ``(epoch, index)`` order of :class:`SeededEpochSampler` when it augments (the same
    augmentation in any worker), validation and test in file order; ``test_on`` names the split
    that test and predict read."""

    batch_size: int
    num_workers: int
    seed: int
    test_on: str = "test"
    _sampler: SeededEpochSampler | None = None

    def dataset(self, name: str):
        raise NotImplementedError

    def set_loader_options(self, batch_size: object, num_workers: object) -> None:
        """Check and keep ``data.batch_size`` (>= 1) and ``data.num_workers`` (>= 0)."""
        for key, value, low in (("batch_size", batch_size, 1), ("num_workers", num_workers, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise EvgraspError(f"data.{key} must be an integer >= {low}, got {value!r}")
        self.batch_size, self.num_workers = batch_size, num_workers

    def _loader(self, name: str, shuffle: bool) -> DataLoader:
        ds = self.dataset(name)
        if len(ds) == 0:
            raise EvgraspError(f"the {name} split is empty (check --data.split and the fractions)")
        sampler = None
        if shuffle and ds.augment:  # (epoch, index) keys: the same augmentation in any worker
            if self._sampler is None or len(self._sampler) != len(ds):
                self._sampler = SeededEpochSampler(len(ds), self.seed)
            sampler, shuffle = self._sampler, False
        # a last training batch of one sample is dropped: BatchNorm cannot train on one value
        # per channel (a 1 x 1 feature map at a stride-32 backbone's end)
        lone = shuffle and len(ds) > self.batch_size and len(ds) % self.batch_size == 1
        return DataLoader(ds, batch_size=self.batch_size, shuffle=shuffle, sampler=sampler,
                          num_workers=self.num_workers, persistent_workers=self.num_workers > 0,
                          drop_last=lone)

    def set_epoch(self, epoch: int) -> None:
        """Tell the augmenting train sampler the epoch (see :class:`SeededEpochSampler`)."""
        if self._sampler is not None:
            self._sampler.set_epoch(epoch)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader(self.test_on, shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader(self.test_on, shuffle=False)


class GraspDataModule(FramesLoaders):
    """Train/val/test loaders over the labelled frames of ``frames`` (one or more files).

    After construction it knows what the model needs (linked into the module by the CLI):
    ``class_names``, ``num_classes``, ``in_channels``, ``sensor_size`` (W, H) and ``encoder``
    (the first file's encoder attributes). Boxes are normalised by each file's sensor size.

    ``cache=True`` reads each split's frames once, resized, into memory (N x H x W x C bytes,
    e.g. 110 MB for 4,000 frames at 96 x 96) and serves every epoch from there: no HDF5
    decompression or resize per item, so ``num_workers=0`` is enough and the cores stay with
    training. ``cache=None`` (the default) caches when all labelled frames take at most
    :data:`CACHE_AUTO_BYTES` at the input size, and reads HDF5 per item otherwise.

    ``holdout_fraction`` holds that share of every training recording's frames out of training
    (split ``holdout``); ``test_on="holdout"`` tests on them instead of the test split.
    ``reencode`` (an :class:`~evgrasp.data.reencode.EventAugment`) encodes the training frames
    anew from their recordings every epoch (found by the paths the frames file stores, or by
    name in ``events_dir``), with random window offsets and lengths, time scaling and event
    drop-out; validation and test frames stay the file's. With
    ``split="recording"`` one training run then gives both protocols: the test split's figures
    (recordings never seen) and the holdout's (the paper's image-wise protocol).
    """

    def __init__(self, frames: list[str] | str, input_size: tuple[int, int] = (224, 224),
                 split: Split = "image", val_fraction: float = 0.15, test_fraction: float = 0.15,
                 seed: int = 0, batch_size: int = 16, num_workers: int = 2, augment: bool = False,
                 flip_p: float = 0.5, max_shift: float = 0.1, cache: bool | None = None,
                 holdout_fraction: float = 0.0, test_on: TestOn = "test",
                 transform: Transform | None = None, reencode: EventAugment | None = None,
                 events_dir: str | None = None):
        super().__init__()
        self.frames = [str(p) for p in ([frames] if isinstance(frames, str) else frames)]
        self.input_size = (int(input_size[0]), int(input_size[1]))
        self.split, self.seed = split, int(seed)
        self.val_fraction, self.test_fraction = float(val_fraction), float(test_fraction)
        self.set_loader_options(batch_size, num_workers)
        self.augment, self.flip_p, self.max_shift = bool(augment), float(flip_p), float(max_shift)
        self.transform = transform
        self._sampler: SeededEpochSampler | None = None
        self.metas = open_metas(self.frames)
        self.class_names: list[str] = merged_classes(self.metas)
        self.num_classes = len(self.class_names)
        self.in_channels = self.metas[0].frame_shape[0]
        self.channels = list(self.metas[0].channels)
        self.sensor_size = [int(v) for v in self.metas[0].sensor_size]
        self.encoder: dict[str, Any] = encoder_attrs(self.metas[0])
        self.labels = load_labels(self.metas, self.class_names)
        self.splits = split_indices(self.labels, split, self.val_fraction, self.test_fraction,
                                    self.seed, self.class_names)
        if not 0 <= holdout_fraction < 1:
            raise EvgraspError(f"holdout_fraction must be in [0, 1), not {holdout_fraction}")
        if test_on not in ("test", "holdout"):
            raise EvgraspError(f"test_on must be test or holdout, not {test_on!r}")
        if test_on == "holdout" and not holdout_fraction > 0:
            raise EvgraspError("test_on holdout needs a holdout_fraction above 0")
        self.holdout_fraction, self.test_on = float(holdout_fraction), test_on
        if holdout_fraction > 0:
            self.splits["train"], self.splits["holdout"] = holdout_split(
                self.splits["train"], self.labels.group, holdout_fraction, self.seed)
        self.cache = cache
        self.reencode, self.events_dir = reencode, events_dir
        self._reencoder: EpochReencoder | None = None
        if reencode is not None:  # finds every recording and labels file now, not mid-training
            train = self.labels.subset(self.splits["train"])
            self._reencoder = EpochReencoder(self.frames, train.file, train.frame,
                                             self.input_size, reencode, events_dir,
                                             max_rects=train.rects.shape[1])
        self.datasets: dict[str, FramesDataset] = {}
        self._images: dict[tuple[str, tuple[int, int]], Any] = {}

    def dataset(self, name: str) -> FramesDataset:
        """The ``train``, ``val`` or ``test`` dataset (built on first use)."""
        if name not in self.datasets:
            labels = self.labels.subset(self.splits[name])
            images = None
            if self.use_cache:
                key = (name, self.input_size)
                if key not in self._images:
                    self._images[key] = load_images(self.frames, labels, self.input_size)
                images = self._images[key]
            train = name == "train"
            reencoder = self._reencoder if train else None
            if reencoder is not None:
                reencoder.input_size = self.input_size
            self.datasets[name] = FramesDataset(
                self.frames, labels, self.input_size,
                augment=self.augment and train, flip_p=self.flip_p, max_shift=self.max_shift,
                seed=self.seed, images=images, transform=self.transform if train else None,
                channels=self.channels, sensor_size=self.sensor_size, reencoder=reencoder)
        return self.datasets[name]

    @property
    def use_cache(self) -> bool:
        """Whether frames are served from memory (``cache``, or the automatic choice)."""
        if self.cache is not None:
            return bool(self.cache)
        need = len(self.labels) * self.in_channels * self.input_size[0] * self.input_size[1]
        return need <= CACHE_AUTO_BYTES

    def setup(self, stage: str | None = None) -> None:
        self.datasets = {}  # the input size may have changed since (e.g. taken from a checkpoint)

    @property
    def protocol(self) -> str:
        """What the test loader's figures measure (see :data:`PROTOCOLS`)."""
        return PROTOCOLS["holdout" if self.test_on == "holdout" else self.split]


def check_classes(data_classes: Sequence[str], model_classes: Sequence[str], where: str) -> None:
    """The model's classes must be the data's, in the same order (ids index into the list)."""
    if list(data_classes) != list(model_classes):
        diff = sorted(set(data_classes) ^ set(model_classes))
        detail = f"differ in {', '.join(diff[:5])}" if diff else "are in a different order"
        raise EvgraspError(f"{where}: the frames' {len(data_classes)} classes do not match the "
                           f"model's {len(model_classes)} classes ({detail})")
