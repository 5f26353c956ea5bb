"""Training pixel-wise grasp detectors: the rectangle-metric accumulator and the real CLI."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from conftest import assert_clean_error, run_cli

from evgrasp.data.toy import write_toy_frames
from evgrasp.grasp.metric import metric_key
from evgrasp.grasp.rect import params_to_corners
from evgrasp.training.pixel_module import TASK, TASK_KEY, GraspAccuracy, PixelGraspModule

ROOT = Path(__file__).resolve().parents[1]
GRCONVNET = ROOT / "configs" / "grasp" / "grconvnet.yaml"


def test_grasp_accuracy_counts_images():
    metric = GraspAccuracy((0.25, 0.5), (10.0, 30.0))
    gt = params_to_corners(np.array([[20.0, 20.0, 0.0, 20.0, 10.0]]))
    good = params_to_corners([20.5, 20.0, np.radians(15), 20.0, 10.0])  # 15 degrees off
    metric.update([good, None, gt[0]], [gt, gt, gt[:0]])
    out = metric.compute()
    assert out[metric_key(0.25)] == pytest.approx(1 / 3)  # the miss and the image without truth
    assert out[metric_key(0.25, 10.0)] == 0.0  # 15 degrees is not below 10
    assert set(out) == {metric_key(t, a) for t in (0.25, 0.5) for a in (10.0, 30.0)}


@pytest.fixture(scope="module")
def toy_setup(tmp_path_factory):
    """Toy event frames (9 recordings) and a tiny config to stack on configs/grasp/grconvnet.yaml."""
    root = tmp_path_factory.mktemp("pixel_fit")
    frames = root / "toy.h5"
    write_toy_frames(frames, n_frames=90, n_recordings=9, class_per_recording=True,
                     multi_grasp=True)
    tiny = root / "tiny.yaml"
    tiny.write_text(yaml.safe_dump({
        "model": {"input_size": 64, "model_options": {"channel_size": 8}, "lr": 0.003,
                  "channels_last": True},
        "trainer": {"max_epochs": 4, "default_root_dir": str(root / "run"),
                    "logger": [{"class_path": "pytorch_lightning.loggers.CSVLogger",
                                "init_args": {"save_dir": str(root / "logs"), "name": "px"}}]},
        "data": {"split": "recording", "val_fraction": 0.2, "test_fraction": 0.2,
                 "augment": False}}))
    return {"root": root, "frames": frames, "tiny": tiny}


@pytest.fixture(scope="module")
def trained(toy_setup):
    """A 4-epoch GR-ConvNet (width 8) at 64 x 64 on the toy frames, through `evgrasp fit`."""
    root, frames, tiny = toy_setup["root"], toy_setup["frames"], toy_setup["tiny"]
    run_cli("fit", "--config", GRCONVNET, "--config", tiny, "--data.frames", frames, "--quiet",
            check=True, cwd=root)
    return {"root": root, "frames": frames, "tiny": tiny,
            "ckpt": root / "logs" / "px" / "version_0" / "checkpoints" / "best.ckpt",
            "metrics": root / "logs" / "px" / "version_0" / "metrics.csv"}


@pytest.mark.slow
def test_fit_logs_the_rectangle_metric_and_learns(trained):
    rows = list(csv.DictReader(trained["metrics"].open()))
    val = [float(r["val/grasp_acc@0.25"]) for r in rows if r.get("val/grasp_acc@0.25")]
    assert len(val) == 4 and all(0 <= v <= 1 for v in val)
    train = [float(r["train/loss_epoch"]) for r in rows if r.get("train/loss_epoch")]
    assert len(train) == 4 and train[-1] < train[0]  # it learns something in 4 epochs
    ckpt = torch.load(trained["ckpt"], map_location="cpu", weights_only=True)
    assert ckpt[TASK_KEY] == TASK
    hp = ckpt["hyper_parameters"]
    assert hp["channels"] == ["frequency", "sae", "lif"] and hp["input_size"] == 64
    assert hp["max_width_px"] > 0 and hp["decode"]["top_k"] >= 1 and hp["channels_last"] is True
    assert "val/grasp_acc@0.25" in str(ckpt["callbacks"])  # what the checkpoint monitored


@pytest.mark.slow
def test_checkpoint_tests_and_predicts(trained):
    out = trained["root"] / "test.json"
    run_cli("test", "--config", GRCONVNET, "--config", trained["tiny"], "--data.frames",
            trained["frames"], "--ckpt_path", trained["ckpt"], "--metrics_json", out, "--quiet",
            check=True, cwd=trained["root"])
    metrics = json.loads(out.read_text())
    assert 0 <= metrics["test/grasp_acc@0.25"] <= 1 and "test/grasp_acc@0.40/10deg" in metrics
    assert metrics["protocol"].startswith("recording-wise") and metrics["n_test_frames"] > 0
    module = PixelGraspModule.load_from_checkpoint(trained["ckpt"], map_location="cpu")
    module.eval()
    with torch.no_grad():
        maps = module(torch.rand(2, 3, 64, 64))
    assert set(maps) == {"q", "cos", "sin", "width"} and maps["q"].shape == (2, 1, 64, 64)
    grasps = module.decode(maps)
    assert len(grasps) == 2 and all(g.shape[1:] == (6,) for g in grasps)


@pytest.mark.slow
def test_wrong_kind_of_checkpoint_is_one_clear_line(trained, tmp_path):
    proc = run_cli("test", "--data.frames", trained["frames"], "--ckpt_path", trained["ckpt"],
                   cwd=tmp_path)
    assert_clean_error(proc, "pixel-wise grasp detector's checkpoint")
    classifier = tmp_path / "classifier.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": {"model": "csa_aincepnet",
                                                        "class_names": ["a"]}}, classifier)
    proc = run_cli("test", "--config", GRCONVNET, "--data.frames", trained["frames"],
                   "--ckpt_path", classifier, cwd=tmp_path)
    assert_clean_error(proc, "classifier's checkpoint")


@pytest.mark.parametrize("args, message", [
    (["--model.model", "resnet"], "unknown pixel-wise model 'resnet'"),
    (["--model.input_size", "66"], "multiple of 4"),
    (["--stage", "source"], "--stage source, but the config's stage is 'pixel'"),
])
def test_bad_pixel_configs(toy_setup, tmp_path, args, message):
    proc = run_cli("fit", "--config", GRCONVNET, "--config", toy_setup["tiny"], "--data.frames",
                   toy_setup["frames"], *args, cwd=tmp_path)
    assert_clean_error(proc, message)


@pytest.mark.parametrize("model, in_channels, size", [("grconvnet", 3, 32), ("ggcnn", 1, 36)])
def test_channels_last_computes_the_same_maps(model, in_channels, size):
    torch.manual_seed(0)
    plain = PixelGraspModule(model=model, in_channels=in_channels, input_size=size).eval()
    nhwc = PixelGraspModule(model=model, in_channels=in_channels, input_size=size,
                            channels_last=True).eval()
    nhwc.load_state_dict(plain.state_dict())
    conv = next(m for m in nhwc.net.modules() if isinstance(m, torch.nn.Conv2d))
    assert conv.weight.is_contiguous(memory_format=torch.channels_last)
    x = torch.rand(2, in_channels, size, size)
    with torch.no_grad():
        a, b = plain(x), nhwc(x)
    for k in ("q", "cos", "sin", "width"):
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5)
    assert nhwc.hparams.channels_last is True and plain.hparams.channels_last is False


def test_grasp_pixel_weight_is_a_weighted_mean_of_the_angle_and_width_losses():
    torch.manual_seed(0)
    maps = torch.zeros(2, 4, 8, 8)
    maps[:, 1] = 1.0  # background cos 2θ
    maps[:, :, 2:4, 2:4] = torch.tensor([1.0, 0.0, 1.0, 0.5])[:, None, None]  # a grasp
    out = {k: torch.rand(2, 1, 8, 8) for k in ("q", "cos", "sin", "width")}
    plain = PixelGraspModule(model="ggcnn", in_channels=1, input_size=12).losses(out, maps)
    weighted = PixelGraspModule(model="ggcnn", in_channels=1, input_size=12,
                                grasp_pixel_weight=9.0).losses(out, maps)
    assert torch.equal(plain["loss_q"], weighted["loss_q"])  # Q is never reweighted
    w = 1 + 9.0 * (maps[:, :1] > 0).float()
    each = torch.nn.functional.smooth_l1_loss(out["sin"], maps[:, 2:3], reduction="none")
    assert torch.allclose(weighted["loss_sin"], (each * w).sum() / w.sum())
    assert torch.allclose(plain["loss_sin"], each.mean())
    with pytest.raises(Exception, match="grasp_pixel_weight"):
        PixelGraspModule(model="ggcnn", in_channels=1, input_size=12, grasp_pixel_weight=-1.0)


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("model", ["tdmagnet", "lgarnet2", "odgnet", "aagdn"])
def test_a_short_fit_of_each_seed_network_through_the_cli(toy_setup, tmp_path, model):
    """Each seed network's own config (its loss, optimiser, labels) on the toy event frames,
    one epoch at 64 x 64: the rectangle metric is logged and the checkpoint is a pixel-wise one."""
    config = ROOT / "configs" / "grasp" / f"{model}.yaml"
    short = tmp_path / "short.yaml"
    short.write_text(yaml.safe_dump({
        "model": {"input_size": 64},
        "trainer": {"max_epochs": 1, "default_root_dir": str(tmp_path / "run"),
                    "logger": [{"class_path": "pytorch_lightning.loggers.CSVLogger",
                                "init_args": {"save_dir": str(tmp_path / "logs"),
                                              "name": model}}]},
        "data": {"split": "recording", "val_fraction": 0.2, "test_fraction": 0.2,
                 "augment": False, "batch_size": 8, "channels": ["frequency", "sae", "lif"]}}))
    run_cli("fit", "--config", config, "--config", short, "--data.frames", toy_setup["frames"],
            "--quiet", check=True, cwd=tmp_path)
    version = tmp_path / "logs" / model / "version_0"
    rows = list(csv.DictReader((version / "metrics.csv").open()))
    val = [float(r["val/grasp_acc@0.25"]) for r in rows if r.get("val/grasp_acc@0.25")]
    assert len(val) == 1 and 0 <= val[0] <= 1
    ckpt = torch.load(version / "checkpoints" / "best.ckpt", map_location="cpu",
                      weights_only=True)
    assert ckpt[TASK_KEY] == TASK and ckpt["hyper_parameters"]["model"] == model


@pytest.mark.parametrize("model, args, message", [
    ("tdmagnet", ["--model.model_options.bogus", "1"], "tdmagnet has no option 'bogus'"),
    ("aagdn", ["--model.input_size", "72"], "aagdn needs an input size that is a multiple of 16"),
    ("odgnet", ["--model.model_options.kernel_num", "0"], "kernel_num"),
])
def test_bad_seed_network_configs(toy_setup, tmp_path, model, args, message):
    """An unknown block option or an input size the network cannot take: one line, exit 2,
    before any training."""
    proc = run_cli("fit", "--config", ROOT / "configs" / "grasp" / f"{model}.yaml",
                   "--data.frames", toy_setup["frames"], "--trainer.max_epochs", "1", *args,
                   cwd=tmp_path)
    assert_clean_error(proc, message)
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").rglob("*.ckpt"))
