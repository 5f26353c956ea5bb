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
    encoder_attrs,
    load_images,
    load_labels,
    merged_classes,
    open_metas,
)
from evgrasp.errors import EvgraspError

Split = Literal["image", "recording", "object", "all"]
#: ``cache=None`` keeps the resized frames in memory up to this size (all splits together)
CACHE_AUTO_BYTES = 1 << 30


def split_indices(labels: FrameLabels, split: str, val_fraction: float, test_fraction: float,
                  seed: int) -> dict[str, np.ndarray]:
    """Indices of the train/val/test frames.

    ``image``: a seeded random permutation of all frames. ``recording``/``object``: whole
    recordings / whole classes go to one split (groups shuffled with the seed, then test and val
    filled until they hold at least their fraction of the frames). ``all``: every frame in every
    split (to validate or test on a separate file).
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
    if split not in ("recording", "object"):
        raise EvgraspError(f"unknown split {split!r} (image, recording, object or all)")
    key = labels.group if split == "recording" else labels.class_id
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


class GraspDataModule(pl.LightningDataModule):
    """Train/val/test loaders over the labelled frames of ``frames`` (one or more files).

    After construction it knows what the model needs (linked into the module by the CLI):
    ``class_names``, ``num_classes``, ``in_channels``, ``sensor_size`` (W, H) and ``encoder``
    (the first file's encoder attributes). Boxes are normalised by each file's sensor size.

    ``cache=True`` reads each split's frames once, resized, into memory (N x H x W x C bytes,
    e.g. 110 MB for 4,000 frames at 96 x 96) and serves every epoch from there: no HDF5
    decompression or resize per item, so ``num_workers=0`` is enough and the cores stay with
    training. ``cache=None`` (the default) caches when all labelled frames take at most
    :data:`CACHE_AUTO_BYTES` at the input size, and reads HDF5 per item otherwise.
    """

    def __init__(self, frames: list[str] | str, input_size: tuple[int, int] = (224, 224),
                 split: Split = "image", val_fraction: float = 0.15, test_fraction: float = 0.15,
                 seed: int = 0, batch_size: int = 16, num_workers: int = 2, augment: bool = False,
                 flip_p: float = 0.5, max_shift: float = 0.1, cache: bool | None = None):
        super().__init__()
        self.frames = [str(p) for p in ([frames] if isinstance(frames, str) else frames)]
        self.input_size = (int(input_size[0]), int(input_size[1]))
        self.split, self.seed = split, int(seed)
        self.val_fraction, self.test_fraction = float(val_fraction), float(test_fraction)
        self.batch_size, self.num_workers = int(batch_size), int(num_workers)
        self.augment, self.flip_p, self.max_shift = bool(augment), float(flip_p), float(max_shift)
        self.metas = open_metas(self.frames)
        self.class_names: list[str] = merged_classes(self.metas)
        self.num_classes = len(self.class_names)
        self.in_channels = self.metas[0].frame_shape[0]
        self.channels = list(self.metas[0].channels)
        self.sensor_size = [int(v) for v in self.metas[0].sensor_size]
        self.encoder: dict[str, Any] = encoder_attrs(self.metas[0])
        self.labels = load_labels(self.metas, self.class_names)
        self.splits = split_indices(self.labels, split, self.val_fraction, self.test_fraction, self.seed)
        self.cache = cache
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
            self.datasets[name] = FramesDataset(
                self.frames, labels, self.input_size,
                augment=self.augment and name == "train", flip_p=self.flip_p,
                max_shift=self.max_shift, seed=self.seed, images=images)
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

    def _loader(self, name: str, shuffle: bool) -> DataLoader:
        ds = self.dataset(name)
        if len(ds) == 0:
            raise EvgraspError(f"the {name} split is empty (check --data.split and the fractions)")
        return DataLoader(ds, batch_size=self.batch_size, shuffle=shuffle, num_workers=self.num_workers,
                          persistent_workers=self.num_workers > 0, drop_last=False)

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def split_sizes(self) -> dict[str, int]:
        return {k: len(v) for k, v in self.splits.items()}


def check_classes(data_classes: Sequence[str], model_classes: Sequence[str], where: str) -> None:
    """The model's classes must be the data's, in the same order (ids index into the list)."""
    if list(data_classes) != list(model_classes):
        diff = sorted(set(data_classes) ^ set(model_classes))
        detail = f"differ in {', '.join(diff[:5])}" if diff else "are in a different order"
        raise EvgraspError(f"{where}: the frames' {len(data_classes)} classes do not match the "
                           f"model's {len(model_classes)} classes ({detail})")
