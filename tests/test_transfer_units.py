"""Weight transfer and IoU-threshold curves, in process (no CLI start-up)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import pytorch_lightning as pl
import torch
from test_transfer import write_frames

from evgrasp.data import GraspDataModule
from evgrasp.errors import EvgraspError, FormatError
from evgrasp.training import GraspModule
from evgrasp.training.curves import IoUCurve, curve_thresholds
from evgrasp.training.transfer import (
    SharedLayersFinetuning,
    TransferGraspModule,
    check_source,
    classifier_prefix,
    transfer_weights,
)

SMALL = (32, 32)


def save_source(path: Path, module: GraspModule) -> Path:
    """A checkpoint laid out like Lightning's: state_dict + hyper_parameters."""
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams)}, path)
    return path


def test_transfer_weights_filters_by_name_and_shape(tmp_path):
    torch.manual_seed(0)
    src = GraspModule(num_classes=3, input_size=SMALL)
    tgt = GraspModule(num_classes=7, input_size=SMALL)
    before = {k: v.clone() for k, v in tgt.state_dict().items()}
    report = transfer_weights(tgt, save_source(tmp_path / "src.ckpt", src))
    assert classifier_prefix(tgt) == "net.cls_head.3."
    assert report.new == ["net.cls_head.3.weight", "net.cls_head.3.bias"]
    assert report.mismatched == [] and report.unexpected == []
    s, t = src.state_dict(), tgt.state_dict()
    for key in report.loaded:
        assert torch.equal(t[key], s[key]), key
    assert torch.equal(t["net.cls_head.3.weight"], before["net.cls_head.3.weight"])
    assert t["net.cls_head.3.weight"].shape == (7, 128)
    assert "2 new" not in report.summary() and "new: net.cls_head.3.weight" in report.summary()


def test_keep_classifier_and_bare_state_dict(tmp_path):
    src = GraspModule(num_classes=4, input_size=SMALL)
    tgt = GraspModule(num_classes=4, input_size=SMALL)
    bare = tmp_path / "net.pt"
    torch.save(src.net.state_dict(), bare)  # names without the "net." prefix, no hparams
    report = transfer_weights(tgt, bare, keep_classifier=True)
    assert report.new == []
    assert torch.equal(tgt.net.cls_head[3].weight, src.net.cls_head[3].weight)


@pytest.mark.parametrize("target, needle", [
    ({"model": "m2"}, "incompatible source backbone"),
    ({"in_channels": 2}, "in_channels 2"),
    ({"input_size": (40, 40)}, "input size [32, 32]"),
])
def test_incompatible_source(tmp_path, target, needle):
    path = save_source(tmp_path / "src.ckpt", GraspModule(num_classes=3, input_size=SMALL))
    tgt = GraspModule(num_classes=5, **{"input_size": SMALL, **target})
    before = {k: v.clone() for k, v in tgt.state_dict().items()}
    with pytest.raises(EvgraspError, match="incompatible|input size") as info:
        transfer_weights(tgt, path)
    assert needle in str(info.value) and str(path) in str(info.value)
    assert "\n" not in str(info.value)
    assert all(torch.equal(v, before[k]) for k, v in tgt.state_dict().items())  # nothing copied


def test_check_source_before_building(tmp_path):
    path = save_source(tmp_path / "src.ckpt", GraspModule(num_classes=3, input_size=SMALL))
    report = check_source(path, "csa_aincepnet", 3, SMALL)  # any class count: nothing skipped
    assert report.new == [] and report.mismatched == [] and len(report.loaded) == 42
    with pytest.raises(EvgraspError, match="incompatible source backbone"):
        check_source(path, "m5", 3, SMALL)
    with pytest.raises(EvgraspError, match="in_channels 1"):
        check_source(path, "csa_aincepnet", 1, SMALL)


def test_source_must_be_weights_only(tmp_path):
    evil = tmp_path / "pickled.ckpt"
    torch.save({"state_dict": {"w": torch.zeros(1)}, "obj": Path("x")}, evil)
    with pytest.raises(FormatError, match="refused: the checkpoint holds a Python object"):
        transfer_weights(GraspModule(num_classes=2, input_size=SMALL), evil)
    with pytest.raises(EvgraspError, match="no such source checkpoint"):
        transfer_weights(GraspModule(num_classes=2, input_size=SMALL), tmp_path / "none.ckpt")


def test_curve_thresholds():
    assert curve_thresholds(0.05) == [round(0.05 * i, 2) for i in range(1, 21)]
    assert curve_thresholds(0.25) == [0.25, 0.5, 0.75, 1.0]
    with pytest.raises(EvgraspError):
        curve_thresholds(0.07)


@pytest.mark.slow  # a real Lightning Trainer fit
def test_curve_matches_logged_jaccard_and_frozen_optimizer(tmp_path):
    """Train and test in process: the curve at 0.25..0.40 equals the logged Jaccard accuracies
    (both use the best of 3 ground-truth boxes), and only the heads reach the optimiser."""
    frames = write_frames(tmp_path / "t.h5", ("p", "q"), 16, 3, seed=2)
    src = save_source(tmp_path / "src.ckpt", GraspModule(num_classes=3, input_size=SMALL))
    dm = GraspDataModule(str(frames), input_size=SMALL, batch_size=4, num_workers=0)
    module = TransferGraspModule(num_classes=dm.num_classes, class_names=dm.class_names,
                                 input_size=SMALL, sensor_size=dm.sensor_size)
    curve = IoUCurve(dirpath=str(tmp_path / "curves"))
    ft = SharedLayersFinetuning(source=str(src), verbose=False)
    trainer = pl.Trainer(max_epochs=1, limit_train_batches=2, logger=False,
                         enable_checkpointing=False, enable_progress_bar=False,
                         enable_model_summary=False, callbacks=[ft, curve])
    trainer.fit(module, dm)
    opt_params = {id(p) for g in trainer.optimizers[0].param_groups for p in g["params"]}
    assert opt_params == {id(p) for n, p in module.named_parameters() if not n.startswith("net.backbone.")}
    assert not any(p.requires_grad for p in module.net.backbone.parameters())
    trainer.test(module, dm)
    data = json.loads((tmp_path / "curves" / "iou_curve_test.json").read_text())
    assert data["n_frames"] == len(dm.splits["test"])
    for theta in (0.25, 0.30, 0.35, 0.40):
        logged = float(trainer.callback_metrics[f"test/jacc@{theta:.2f}"])
        assert data["jaccard"][data["thresholds"].index(theta)] == pytest.approx(logged, abs=1e-6)
    assert data["miou"] == pytest.approx(float(trainer.callback_metrics["test/miou"]), abs=1e-6)
    assert np.all(np.diff(data["jaccard"]) <= 1e-9)
