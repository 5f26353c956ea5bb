"""The frames Dataset and the LightningDataModule on small frames files written by FramesWriter."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from evgrasp.data import GraspDataModule, split_indices
from evgrasp.data.toy import CHANNELS, write_toy_frames
from evgrasp.errors import EvgraspError, FormatError
from evgrasp.framesfile import FramesWriter


@pytest.fixture
def toy(tmp_path):
    path = tmp_path / "toy.h5"
    write_toy_frames(path, n_frames=30, multi_grasp=True, n_recordings=5, seed=1)
    return path


def test_items_are_resized_and_boxes_normalised(tmp_path):
    path = tmp_path / "one.h5"
    frame = np.zeros((3, 40, 80), np.uint8)
    frame[:, 10:30, 20:60] = 255
    rects = np.array([[[20, 10], [60, 10], [60, 30], [20, 30]],
                      [[30, 0], [40, 0], [40, 40], [30, 40]]], np.float32)
    with FramesWriter(path, CHANNELS, (80, 40), classes=["cup", "pen"], attrs={"window_us": 20_000}) as fw:
        fw.append(np.stack([frame, frame]), np.array([0, 1]), np.array([1, 2]), ["pen", None],
                  [rects, np.zeros((0, 4, 2))])
    dm = GraspDataModule([str(path)], input_size=(20, 40), split="all", num_workers=0)
    assert dm.class_names == ["cup", "pen"] and dm.num_classes == 2 and dm.in_channels == 3
    assert dm.sensor_size == [80, 40] and dm.encoder["window_us"] == 20_000
    ds = dm.dataset("train")
    assert len(ds) == 1  # the unlabelled frame is skipped
    item = ds[0]
    assert item["image"].shape == (3, 20, 40) and item["image"].dtype == torch.float32
    assert 0.0 <= item["image"].min() and item["image"].max() == 1.0
    assert item["class_id"].item() == 1 and item["n_boxes"].item() == 2
    assert torch.allclose(item["boxes"], torch.tensor([[0.25, 0.25, 0.75, 0.75], [0.375, 0.0, 0.5, 1.0]]))
    # the object's box, scaled with the image: bright where the box says
    img = item["image"][0]
    assert img[5:15, 10:30].min() == 1.0 and img[:4].max() == 0.0


def test_multi_box_padding_batches(toy):
    dm = GraspDataModule([str(toy)], input_size=(24, 32), batch_size=4, num_workers=0)
    batch = next(iter(dm.train_dataloader()))
    assert batch["image"].shape == (4, 3, 24, 32)
    assert batch["boxes"].shape == (4, 2, 4) and (batch["n_boxes"] == 2).all()
    assert float(batch["boxes"].min()) >= 0.0 and float(batch["boxes"].max()) <= 1.0


def test_image_split_is_seeded_and_disjoint(toy):
    a = GraspDataModule([str(toy)], seed=3, num_workers=0).splits
    b = GraspDataModule([str(toy)], seed=3, num_workers=0).splits
    c = GraspDataModule([str(toy)], seed=4, num_workers=0).splits
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["test"], c["test"])
    every = np.concatenate([a["train"], a["val"], a["test"]])
    assert sorted(every.tolist()) == list(range(30))
    assert len(a["test"]) == len(a["val"]) == round(0.15 * 30)


@pytest.mark.parametrize("split", ["recording", "object"])
def test_group_splits_keep_groups_whole(toy, tmp_path, split):
    if split == "recording":  # one class per recording, three recordings per class
        toy = tmp_path / "takes.h5"
        write_toy_frames(toy, n_frames=36, n_recordings=9, class_per_recording=True)
    dm = GraspDataModule([str(toy)], split=split, val_fraction=0.2, test_fraction=0.2, num_workers=0)
    key = dm.labels.group if split == "recording" else dm.labels.class_id
    sets = {k: set(key[v].tolist()) for k, v in dm.splits.items()}
    assert sets["train"] and sets["val"] and sets["test"]
    assert not (sets["train"] & sets["val"]) and not (sets["train"] & sets["test"])
    assert not (sets["val"] & sets["test"])


def _recording_classes(dm, split):
    idx = dm.splits[split]
    return dict(zip(dm.labels.group[idx].tolist(), dm.labels.class_id[idx].tolist(), strict=True))


@pytest.mark.parametrize(("per_class", "val", "test"), [(3, 0.15, 0.15), (5, 0.2, 0.2), (8, 0.1, 0.3),
                                                        (4, 0.0, 0.25)])
def test_recording_split_is_stratified_and_seeded(tmp_path, per_class, val, test):
    path = tmp_path / "takes.h5"
    classes = ("cup", "pen", "box", "mug")
    write_toy_frames(path, n_frames=len(classes) * per_class * 4, classes=classes, n_unlabelled=0,
                     n_recordings=len(classes) * per_class, class_per_recording=True)
    kw = {"split": "recording", "val_fraction": val, "test_fraction": test, "num_workers": 0}
    dm = GraspDataModule([str(path)], seed=0, **kw)
    recs = {s: _recording_classes(dm, s) for s in ("train", "val", "test")}
    for s in ("train", "val", "test"):
        if s == "val" and val == 0:
            assert not recs[s]
            continue
        assert sorted(set(recs[s].values())) == [0, 1, 2, 3], (s, recs[s])  # every class
    assert not (recs["train"].keys() & recs["val"].keys())
    assert not (recs["train"].keys() & recs["test"].keys())
    assert not (recs["val"].keys() & recs["test"].keys())
    assert sum(len(v) for v in dm.splits.values()) == len(dm.labels)  # every frame, once
    n_test = sum(1 for c in recs["test"].values() if c == 0)
    assert n_test == max(1, round(test * per_class))
    same = GraspDataModule([str(path)], seed=0, **kw).splits
    assert all(np.array_equal(dm.splits[k], same[k]) for k in same)
    others = [GraspDataModule([str(path)], seed=s, **kw).splits for s in (1, 2, 3)]
    assert any(not np.array_equal(dm.splits["test"], o["test"]) for o in others)


def test_recording_split_names_the_class_with_too_few_recordings(tmp_path):
    path = tmp_path / "few.h5"
    # 8 recordings: cup, pen, box, cup, pen, box, cup, pen: box has two, a train/val/test split
    # needs three
    write_toy_frames(path, n_frames=32, classes=("cup", "pen", "box"), n_unlabelled=0,
                     n_recordings=8, class_per_recording=True)
    with pytest.raises(EvgraspError, match=r"class 'box' has 2 recording\(s\).*at least 3"):
        GraspDataModule([str(path)], split="recording", num_workers=0)
    GraspDataModule([str(path)], split="recording", val_fraction=0, num_workers=0)  # train/test
    write_toy_frames(path, n_frames=16, classes=("cup", "pen", "box"), n_unlabelled=0,
                     n_recordings=4, class_per_recording=True)
    with pytest.raises(EvgraspError, match=r"class 'pen' has 1 .*train/test split needs at least 2"):
        GraspDataModule([str(path)], split="recording", val_fraction=0, num_workers=0)


def test_split_errors():
    from evgrasp.data.dataset import FrameLabels

    labels = FrameLabels(*(np.zeros(3, np.int64),) * 3, np.zeros((3, 1, 4), np.float32), np.zeros(3, np.int64))
    with pytest.raises(EvgraspError, match="has 1 recording"):
        split_indices(labels, "recording", 0.2, 0.2, 0)
    with pytest.raises(EvgraspError, match="fraction"):
        split_indices(labels, "image", 0.6, 0.6, 0)


def test_hdf5_is_opened_lazily_per_process(toy):
    dm = GraspDataModule([str(toy)], input_size=(16, 16), num_workers=0, cache=False)
    ds = dm.dataset("train")
    assert ds._handles == {} and ds.images is None
    ds[0]
    assert len(ds._handles) == 1
    clone = pickle.loads(pickle.dumps(ds))  # what a spawned worker receives
    assert clone._handles == {} and torch.equal(clone[0]["image"], ds[0]["image"])
    loader = GraspDataModule([str(toy)], input_size=(16, 16), num_workers=2, batch_size=8).train_dataloader()
    assert sum(b["image"].shape[0] for b in loader) == len(ds)


@pytest.mark.parametrize(("batch_size", "train_batches"), [(4, [4, 4]), (3, [3, 3, 3]),
                                                           (2, [2, 2, 2, 2]), (9, [9]), (10, [9])])
def test_a_lone_last_training_sample_is_dropped(tmp_path, batch_size, train_batches):
    """9 frames: a last training batch of one (BatchNorm cannot train on it) is left out; other
    remainders, a batch bigger than the set and the evaluation loaders keep every frame."""
    path = tmp_path / "nine.h5"
    write_toy_frames(path, n_frames=9, seed=2)
    dm = GraspDataModule([str(path)], split="all", input_size=(16, 16), num_workers=0,
                         batch_size=batch_size)
    assert [b["image"].shape[0] for b in dm.train_dataloader()] == train_batches
    assert sum(b["image"].shape[0] for b in dm.test_dataloader()) == 9


def test_several_files_merge_classes(tmp_path):
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    write_toy_frames(a, n_frames=6, classes=("cup", "pen"))
    write_toy_frames(b, n_frames=6, classes=("box", "cup"))
    dm = GraspDataModule([str(a), str(b)], split="all", input_size=(16, 16), num_workers=0)
    assert dm.class_names == ["cup", "pen", "box"]
    names = [dm.class_names[c] for c in dm.labels.class_id]
    assert names == ["cup", "pen"] * 3 + ["box", "cup"] * 3


def test_bad_files(tmp_path):
    unl = tmp_path / "unl.h5"
    write_toy_frames(unl, n_frames=0, n_unlabelled=3)
    with pytest.raises(FormatError, match="no labelled frames"):
        GraspDataModule([str(unl)])
    with pytest.raises(FormatError, match="no such frames file"):
        GraspDataModule([str(tmp_path / "nope.h5")])
    with pytest.raises(EvgraspError, match="no frames file"):
        GraspDataModule([])
    other = tmp_path / "two.h5"
    with FramesWriter(other, ["frequency", "sae"], (8, 8), classes=["a"]) as fw:
        fw.append(np.zeros((1, 2, 8, 8)), np.array([0]), np.array([1]), ["a"],
                  [np.array([[[0, 0], [4, 0], [4, 4], [0, 4]]], np.float32)])
    good = tmp_path / "good.h5"
    write_toy_frames(good, n_frames=3)
    with pytest.raises(FormatError, match="channels"):
        GraspDataModule([str(good), str(other)])


@pytest.mark.parametrize("augment", [False, True])
def test_memory_cache_serves_the_same_items(toy, augment):
    """``cache=True`` gives exactly the items read from HDF5, and no HDF5 handle per item."""
    kw = dict(input_size=(24, 32), num_workers=0, augment=augment, seed=2)
    plain = GraspDataModule([str(toy)], cache=False, **kw)
    cached = GraspDataModule([str(toy)], cache=True, **kw)
    for name in ("train", "val", "test"):
        a, b = plain.dataset(name), cached.dataset(name)
        assert b.images is not None and b.images.shape == (len(a), 3, 24, 32)
        for i in range(len(a)):
            if augment:  # random per item: compare the un-augmented frame
                assert np.array_equal(a.read_frame(i), b.read_frame(i))
            else:
                x, y = a[i], b[i]
                assert torch.equal(x["image"], y["image"]) and torch.equal(x["boxes"], y["boxes"])
        assert not b._handles  # every item came from memory
    # the cache survives setup() (fit, then test) and is not read twice
    images = cached.dataset("test").images
    cached.setup("test")
    assert cached.dataset("test").images is images


def test_cache_default_follows_the_size_of_the_frames(toy, monkeypatch):
    """cache=None: in memory when all resized frames fit in CACHE_AUTO_BYTES, HDF5 otherwise."""
    import evgrasp.data.datamodule as dmod

    small = GraspDataModule([str(toy)], input_size=(24, 32), num_workers=0)
    assert small.cache is None and small.use_cache and small.dataset("train").images is not None
    need = len(small.labels) * 3 * 24 * 32
    monkeypatch.setattr(dmod, "CACHE_AUTO_BYTES", need - 1)
    big = GraspDataModule([str(toy)], input_size=(24, 32), num_workers=0)
    assert not big.use_cache and big.dataset("train").images is None
    monkeypatch.setattr(dmod, "CACHE_AUTO_BYTES", need)
    assert GraspDataModule([str(toy)], input_size=(24, 32), num_workers=0).use_cache


def test_holdout_gives_the_image_wise_figure_of_a_recording_split(tmp_path):
    path = tmp_path / "takes.h5"
    write_toy_frames(path, n_frames=120, classes=("cup", "pen", "box"), n_unlabelled=0,
                     n_recordings=12, class_per_recording=True)
    kw = {"split": "recording", "holdout_fraction": 0.2, "num_workers": 0, "batch_size": 64}
    dm = GraspDataModule([str(path)], **kw)
    plain = GraspDataModule([str(path)], split="recording", num_workers=0)
    train, held = dm.splits["train"], dm.splits["holdout"]
    assert not set(train.tolist()) & set(held.tolist())
    # taken out of the training recordings only, a fifth of each
    assert sorted(np.concatenate([train, held]).tolist()) == plain.splits["train"].tolist()
    for g in np.unique(dm.labels.group[plain.splits["train"]]):
        n = int((dm.labels.group[plain.splits["train"]] == g).sum())
        assert int((dm.labels.group[held] == g).sum()) in (int(0.2 * n), int(0.2 * n) + 1)
    n_train = len(plain.splits["train"])
    assert abs(len(held) - 0.2 * n_train) <= 0.1 * n_train
    assert np.array_equal(dm.splits["test"], plain.splits["test"])
    assert np.array_equal(held, GraspDataModule([str(path)], **kw).splits["holdout"])
    assert "recording-wise" in dm.protocol
    on_holdout = GraspDataModule([str(path)], test_on="holdout", **kw)
    assert len(next(iter(on_holdout.test_dataloader()))["image"]) == len(held)
    assert "image-wise" in on_holdout.protocol


@pytest.mark.parametrize(("kw", "message"), [
    ({"holdout_fraction": 1.0}, "holdout_fraction"),
    ({"holdout_fraction": -0.1}, "holdout_fraction"),
    ({"test_on": "holdout"}, "needs a holdout_fraction"),
    ({"test_on": "train"}, "test_on"),
])
def test_holdout_options_are_checked(toy, kw, message):
    with pytest.raises(EvgraspError, match=message):
        GraspDataModule([str(toy)], num_workers=0, **kw)


def test_holdout_of_short_recordings_rounds_at_random_in_proportion(tmp_path):
    path = tmp_path / "short.h5"
    write_toy_frames(path, n_frames=200, classes=("cup", "pen", "box", "mug"), n_unlabelled=0,
                     n_recordings=40, class_per_recording=True)  # 5 frames each
    dm = GraspDataModule([str(path)], split="recording", holdout_fraction=0.1, num_workers=0)
    per_rec = np.bincount(dm.labels.group[dm.splits["holdout"]])
    assert set(per_rec.tolist()) <= {0, 1}
    n_train_recs = len(np.unique(dm.labels.group[np.concatenate([dm.splits["train"],
                                                                  dm.splits["holdout"]])]))
    assert 0.2 * n_train_recs <= len(dm.splits["holdout"]) <= 0.8 * n_train_recs
