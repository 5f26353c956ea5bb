"""The transfer stage through the real CLI: `evgrasp fit --stage transfer` on tiny frames files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import assert_clean_error, run_cli

from evgrasp.framesfile import FramesWriter

pytestmark = pytest.mark.slow  # every test uses `runs`: two real `evgrasp fit` runs

SIZE = (64, 48)  # sensor (W, H)
FAST = ["--model.input_size", "[32,32]", "--data.batch_size", "4", "--data.num_workers", "0",
        "--trainer.limit_train_batches", "3", "--trainer.limit_val_batches", "1",
        "--trainer.logger", "false", "--trainer.enable_checkpointing", "true", "--quiet"]


def write_frames(path: Path, classes: tuple[str, ...], n_frames: int, boxes_per_frame: int,
                 seed: int) -> Path:
    """A frames file of textured squares, ``boxes_per_frame`` grasp rectangles on each."""
    rng = np.random.default_rng(seed)
    w, h = SIZE
    with FramesWriter(path, ("frequency", "sae", "lif"), SIZE, classes=classes,
                      attrs={"window_us": 20_000}) as fw:
        fw.add_source("synthetic.aedat4")
        for i in range(n_frames):
            k = i % len(classes)
            x0, y0 = int(rng.integers(0, w // 2)), int(rng.integers(0, h // 2))
            frame = np.zeros((1, 3, h, w), np.uint8)
            frame[0, :, y0:y0 + h // 3, x0:x0 + w // 3] = 40 + 50 * k
            rects = []
            for j in range(boxes_per_frame):
                x, y, bw, bh = x0 + 2 * j, y0 + j, w // 3 - 2 * j, h // 3 - j
                rects.append([[x, y], [x + bw, y], [x + bw, y + bh], [x, y + bh]])
            t = np.array([i * 20_000], np.int64)
            fw.append(frame, t, t + 20_000, [classes[k]], [np.array(rects, np.float32)])
    return path


def fit(*args: str | Path, stage: str | None = None) -> None:
    extra = ["--stage", stage] if stage else []
    run_cli("fit", *extra, *map(str, args), *FAST, check=True)


def state(path: Path) -> dict[str, torch.Tensor]:
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """A source model (3 classes, one box per frame) and a 1-epoch transfer run on a target
    with 5 classes and 3 boxes per frame."""
    tmp = tmp_path_factory.mktemp("transfer")
    src_frames = write_frames(tmp / "egrasp.h5", ("a", "b", "c"), 24, 1, seed=0)
    tgt_frames = write_frames(tmp / "neuro.h5", ("p", "q", "r", "s", "t"), 30, 3, seed=1)
    fit("--data.frames", src_frames, "--trainer.max_epochs", "1",
        "--trainer.default_root_dir", tmp / "src", "--checkpoint.dirpath", tmp / "src")
    fit("--data.frames", tgt_frames, "--trainer.max_epochs", "1",
        "--transfer.source", tmp / "src" / "last.ckpt", "--iou_curve.dirpath", tmp / "curves",
        "--trainer.default_root_dir", tmp / "tl", "--checkpoint.dirpath", tmp / "tl", stage="transfer")
    return {"tmp": tmp, "src": tmp / "src" / "last.ckpt", "tl": tmp / "tl" / "last.ckpt",
            "tgt_frames": tgt_frames}


def test_transfer_freezes_shared_layers_bit_for_bit(runs):
    src, tl = state(runs["src"]), state(runs["tl"])
    shared = [k for k in tl if k.startswith("net.backbone.")]
    assert len(shared) > 20
    for key in shared:
        assert torch.equal(tl[key], src[key]), key
    heads = [k for k in tl if k.startswith(("net.box_head.", "net.cls_head.0."))]
    assert heads
    for key in heads:  # loaded from the source, then trained
        assert tl[key].shape == src[key].shape
        assert not torch.equal(tl[key], src[key]), key
    assert tl["net.cls_head.3.weight"].shape == (5, 128)
    assert src["net.cls_head.3.weight"].shape == (3, 128)
    ckpt = torch.load(runs["tl"], map_location="cpu", weights_only=True)
    assert ckpt["hyper_parameters"]["num_classes"] == 5
    assert ckpt["hyper_parameters"]["class_names"] == ["p", "q", "r", "s", "t"]
    # the optimiser holds the heads' parameters only
    n_head_params = sum(1 for k in tl if not k.startswith("net.backbone."))
    groups = ckpt["optimizer_states"][0]["param_groups"]
    assert [len(g["params"]) for g in groups] == [n_head_params]


def test_transfer_writes_iou_curves(runs):
    for split in ("train", "val"):
        data = json.loads((runs["tmp"] / "curves" / f"iou_curve_{split}.json").read_text())
        assert data["split"] == split
        assert data["thresholds"] == [round(0.05 * i, 2) for i in range(1, 21)]
        jacc = np.array(data["jaccard"])
        assert jacc.shape == (20,) and np.all(np.diff(jacc) <= 1e-9) and np.all(jacc >= 0)
        assert (runs["tmp"] / "curves" / f"iou_curve_{split}.png").read_bytes()[:4] == b"\x89PNG"


def test_transfer_resume_and_unfreeze(runs):
    """Resume the 1-epoch run: the backbone unfreezes at epoch 1 at a tenth of the lr; a second
    resume from a checkpoint written after the unfreeze keeps training the backbone."""
    tmp = runs["tmp"]
    common = ["--data.frames", runs["tgt_frames"], "--transfer.unfreeze_at_epoch", "1",
              "--checkpoint.save_top_k", "-1"]
    fit(*common, "--ckpt_path", runs["tl"], "--trainer.max_epochs", "2",
        "--trainer.default_root_dir", tmp / "r1", "--checkpoint.dirpath", tmp / "r1", stage="transfer")
    ckpt = torch.load(tmp / "r1" / "best.ckpt", map_location="cpu", weights_only=True)
    assert ckpt["epoch"] == 1 and ckpt["global_step"] == 6
    groups = ckpt["optimizer_states"][0]["param_groups"]
    n_shared = sum(1 for k in ckpt["state_dict"] if k.startswith("net.backbone."))
    assert [len(g["params"]) for g in groups] == [len(ckpt["state_dict"]) - n_shared, n_shared]
    assert groups[1]["lr"] == pytest.approx(0.1 * groups[0]["lr"])
    src = state(runs["src"])
    assert not torch.equal(ckpt["state_dict"]["net.backbone.0.0.weight"], src["net.backbone.0.0.weight"])

    fit(*common, "--ckpt_path", tmp / "r1" / "best.ckpt", "--trainer.max_epochs", "3",
        "--trainer.default_root_dir", tmp / "r2", "--checkpoint.dirpath", tmp / "r2", stage="transfer")
    after = torch.load(tmp / "r2" / "last.ckpt", map_location="cpu", weights_only=True)
    assert after["epoch"] == 2 and after["global_step"] == 9
    assert len(after["optimizer_states"][0]["param_groups"]) == 2
    assert not torch.equal(after["state_dict"]["net.backbone.0.0.weight"],
                           ckpt["state_dict"]["net.backbone.0.0.weight"])


def test_incompatible_source_is_one_line(runs):
    tmp = runs["tmp"]
    proc = run_cli("fit", "--stage", "transfer", "--data.frames", runs["tgt_frames"], *FAST,
                   "--model.model", "m5", "--transfer.source", runs["src"],
                   "--trainer.default_root_dir", tmp / "bad")
    assert_clean_error(proc, str(runs["src"]), "incompatible source backbone")
    junk = tmp / "junk.ckpt"
    junk.write_bytes(b"not a checkpoint at all")
    proc = run_cli("fit", "--stage", "transfer", "--data.frames", runs["tgt_frames"], *FAST,
                   "--transfer.source", junk, "--trainer.default_root_dir", tmp / "bad")
    assert_clean_error(proc, str(junk), "not a readable checkpoint")
    configs = Path(__file__).resolve().parents[1] / "configs"
    proc = run_cli("fit", "--stage", "transfer", "--config", configs / "transfer.yaml",
                   "--config", configs / "demo_transfer.yaml", "--data.frames", runs["tgt_frames"],
                   *FAST, "--trainer.default_root_dir", tmp / "bad")
    assert_clean_error(proc, "--transfer.source")
    assert not (tmp / "bad").exists()
