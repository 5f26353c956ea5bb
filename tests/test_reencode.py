"""Event-level augmentation: training windows encoded anew from the recordings each epoch."""

from __future__ import annotations

import shutil
from dataclasses import replace

import h5py
import numpy as np
import pytest
from conftest import ROOT, assert_clean_error, run_cli

from evgrasp.data import GraspDataModule
from evgrasp.data.reencode import EventAugment, WindowPlan, reencode_recording
from evgrasp.encode import encode_file
from evgrasp.encode.config import EncoderConfig
from evgrasp.errors import EvgraspError
from evgrasp.io import open_recording
from evgrasp.labels import read_labels_csv
from evgrasp.synth import SynthOptions, generate_dataset

NONE = EventAugment(max_offset_us=0, window_jitter=0.0, time_scale=0.0, drop=0.0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Synthetic recordings (3 classes x 3) and their frames file, as `evgrasp encode` writes."""
    work = tmp_path_factory.mktemp("reencode")
    generate_dataset(work / "rec", SynthOptions(classes=3, recordings_per_class=3, seconds=0.12,
                                                seed=4))
    summary = encode_file(work / "rec", work / "frames.h5", jobs=1)
    assert summary.n_labelled > 0
    return work


def _recording(frames_path, r):
    with h5py.File(frames_path, "r") as f:
        rows = np.flatnonzero(f["recording"][:] == r)
        src = f.attrs["sources"][r]
        src = src.decode() if isinstance(src, bytes) else str(src)
        frames = f["frames"][rows[0]:rows[-1] + 1]
        t_end = f["t_end_us"][rows]
        cfg = EncoderConfig.from_attrs(dict(f.attrs))
        tol = int(f.attrs["label_tolerance_us"])
        offsets = f["labels/grasp_offsets"][:]
        grasps = [f["labels/grasps"][offsets[i]:offsets[i + 1]] for i in rows]
    labels = read_labels_csv(src.replace(".aedat4", ".csv"))
    return src, frames, t_end, cfg, tol, grasps, labels


@pytest.mark.parametrize("r", [0, 4])
def test_without_augmentation_the_frames_are_the_files_byte_for_byte(dataset, r):
    src, frames, t_end, cfg, tol, grasps, labels = _recording(dataset / "frames.h5", r)
    out, names, rects = reencode_recording(open_recording(src).chunks(max_events=5000), labels,
                                           cfg, int(t_end[0]), WindowPlan(0, cfg.window_us),
                                           np.random.default_rng(0), tol)
    assert out.dtype == np.uint8 and np.array_equal(out, frames)
    assert all(n is not None for n in names)
    for mine, theirs in zip(rects, grasps, strict=True):
        assert np.array_equal(mine, theirs)


def test_offset_length_scale_and_dropout_do_what_they_say(dataset):
    src, frames, t_end, cfg, tol, grasps, labels = _recording(dataset / "frames.h5", 1)
    chunks = lambda: open_recording(src).chunks()  # noqa: E731
    rng = np.random.default_rng(0)
    # one stride earlier: window k is the file's window k - 1 (nothing before the first event)
    early, _, rects = reencode_recording(chunks(), labels, cfg, int(t_end[0]),
                                         WindowPlan(cfg.stride_us, cfg.window_us), rng, tol)
    assert np.array_equal(early[1:len(frames)], frames[:-1])
    # twice as slow: window k ends at 2 t_end(k), labelled by the labels at t_end(k), and
    # holds the events of the last 10 ms of the file's window
    slow, _, rects = reencode_recording(chunks(), labels, cfg, int(t_end[0]),
                                        WindowPlan(0, cfg.window_us, scale=2.0), rng, tol)
    assert len(slow) == len(frames)
    for k in range(len(frames)):
        assert np.array_equal(rects[k], grasps[k])
    assert 0 < (slow[1:, 0] > 0).sum() < 0.8 * (frames[1:, 0] > 0).sum()
    # half the events dropped: about half the counts in the frequency channel
    full, _, _ = reencode_recording(chunks(), labels, cfg, int(t_end[0]),
                                    WindowPlan(0, cfg.window_us), rng, tol)
    thin, _, _ = reencode_recording(chunks(), labels, cfg, int(t_end[0]),
                                    WindowPlan(0, cfg.window_us, drop=0.5), rng, tol)
    active_full, active_thin = (full[:, 0] > 0).sum(), (thin[:, 0] > 0).sum()
    assert 0.35 * active_full < active_thin < 0.8 * active_full
    # a longer window sees more events
    long, _, _ = reencode_recording(chunks(), labels, cfg, int(t_end[0]),
                                    WindowPlan(0, 2 * cfg.window_us), rng, tol)
    assert (long[1:, 0] > 0).sum() > 1.3 * (full[1:, 0] > 0).sum()


def test_epoch_frames_are_seeded_and_new_every_epoch(dataset):
    dm = GraspDataModule(str(dataset / "frames.h5"), input_size=(32, 32), split="recording",
                         val_fraction=0.34, test_fraction=0.0, reencode=EventAugment(),
                         cache=True, num_workers=0)
    train = dm.dataset("train")
    assert train.augment and train.reencoder is not None
    re = train.reencoder
    a, b = re.epoch(0, 1), re.epoch(0, 1)
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y, equal_nan=True)
    c = re.epoch(0, 2)
    assert not np.array_equal(a[0], c[0])
    assert a[2].mean() > 0.8  # most moved windows keep a label
    # the item serves the epoch's frame; val stays the file's; no augmentation = the file
    item1, item2 = train[(1, 0)], train[(2, 0)]
    assert not np.array_equal(item1["image"].numpy(), item2["image"].numpy())
    assert dm.dataset("val").reencoder is None
    same = GraspDataModule(str(dataset / "frames.h5"), input_size=(32, 32), split="recording",
                           val_fraction=0.34, test_fraction=0.0, reencode=NONE, cache=True,
                           num_workers=0)
    plain = GraspDataModule(str(dataset / "frames.h5"), input_size=(32, 32), split="recording",
                            val_fraction=0.34, test_fraction=0.0, cache=True, num_workers=0)
    for i in range(len(plain.dataset("train"))):
        x, y = same.dataset("train")[(3, i)], plain.dataset("train")[i]
        assert np.array_equal(x["image"].numpy(), y["image"].numpy())
        assert np.allclose(x["boxes"].numpy(), y["boxes"].numpy(), equal_nan=True, atol=1e-6)


def test_missing_recording_or_labels_and_bad_ranges_are_clear_errors(dataset, tmp_path):
    moved = tmp_path / "moved"
    shutil.copytree(dataset / "rec", moved)
    frames = tmp_path / "frames.h5"
    encode_file(moved, frames, jobs=1)
    kw = dict(input_size=(32, 32), split="recording", val_fraction=0.34, test_fraction=0.0)
    elsewhere = tmp_path / "elsewhere"
    moved.rename(elsewhere)
    with pytest.raises(EvgraspError, match="events_dir"):
        GraspDataModule(str(frames), reencode=EventAugment(), **kw)
    dm = GraspDataModule(str(frames), reencode=EventAugment(), events_dir=str(elsewhere), **kw)
    assert dm.dataset("train").reencoder is not None
    next(elsewhere.glob("*.csv")).unlink()
    with pytest.raises(EvgraspError, match=r"\.csv: labels file missing"):
        GraspDataModule(str(frames), reencode=EventAugment(), events_dir=str(elsewhere), **kw)
    for bad in (dict(drop=1.0), dict(drop=-0.1), dict(time_scale=1.5), dict(window_jitter=-1),
                dict(max_offset_us=-5)):
        with pytest.raises(EvgraspError, match="reencode"):
            replace(EventAugment(), **bad).check()


@pytest.mark.slow  # a real `evgrasp fit`
def test_fit_with_reencode_through_the_cli(dataset, tmp_path):
    """A real (short) training run whose training frames come from the events."""
    base = ["fit", "--config", ROOT / "configs" / "egrasp.yaml", "--data.frames",
            dataset / "frames.h5", "--model.input_size", "[32, 32]", "--data.batch_size", "4",
            "--data.num_workers", "0", "--data.split", "recording", "--data.val_fraction",
            "0.34", "--data.test_fraction", "0", "--trainer.logger", "false", "--quiet",
            "--checkpoint.dirpath", tmp_path / "ckpt"]
    proc = run_cli(*base, "--trainer.max_epochs", "2", "--data.reencode.drop", "0.2",
                   "--data.reencode.max_offset_us", "10000", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "ckpt" / "last.ckpt").is_file()
    assert_clean_error(run_cli(*base, "--data.reencode.drop", "1.5", cwd=tmp_path),
                       "drop")
