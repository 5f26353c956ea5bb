"""`evgrasp fit|validate|test` through the real console script on tiny synthetic frames files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import ROOT, assert_clean_error, run_cli

from evgrasp.data import GraspDataModule
from evgrasp.data.toy import write_toy_frames
from evgrasp.hardware import cpu_info, cuda_info, resolve_training_precision
from evgrasp.training import GraspModule

pytestmark = pytest.mark.slow  # every test trains with Lightning (the CLI or `trained`)

CONFIG = ROOT / "configs" / "egrasp.yaml"
FAST = ["--model.input_size", "[32, 32]", "--data.batch_size", "8", "--data.num_workers", "0",
        "--trainer.max_epochs", "2", "--trainer.limit_train_batches", "3", "--quiet"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """One short `evgrasp fit` run shared by the tests of this module."""
    work = tmp_path_factory.mktemp("train")
    frames = work / "toy.h5"
    write_toy_frames(frames, n_frames=40, classes=("cup", "pen", "box"), multi_grasp=True)
    proc = run_cli("fit", "--config", CONFIG, "--data.frames", frames, *FAST, cwd=work)
    assert proc.returncode == 0, proc.stderr
    return work, frames


def test_fit_writes_checkpoints_and_logs(trained):
    work, _ = trained
    run = work / "runs" / "egrasp" / "version_0"
    assert (run / "checkpoints" / "best.ckpt").is_file()
    assert (run / "checkpoints" / "last.ckpt").is_file()
    assert (run / "config.yaml").is_file()
    header = (run / "metrics.csv").read_text().splitlines()[0].split(",")
    for key in ("val/loss", "val/acc", "val/miou", "val/jacc@0.25", "train/loss_epoch", "train/f1"):
        assert key in header, header
    assert list(run.glob("events.out.tfevents.*"))  # TensorBoard in the same version folder


def test_checkpoint_loads_alone_and_predicts(trained):
    work, frames = trained
    module = GraspModule.load_from_checkpoint(work / "runs/egrasp/version_0/checkpoints/best.ckpt",
                                              map_location="cpu").eval()
    hp = module.hparams
    assert hp.model == "csa_aincepnet" and hp.num_classes == 3
    assert hp.class_names == ["cup", "pen", "box"] and hp.input_size == [32, 32]
    assert hp.in_channels == 3 and hp.sensor_size == [64, 48] and hp.encoder["window_us"] == 20_000
    assert (hp.lambda_cls, hp.lambda_box, hp.lr) == (2.0, 0.5, 1e-3)
    # configs/egrasp.yaml says precision: auto; the checkpoint records what it resolved to here
    expected = resolve_training_precision("auto", "auto", cpu_info(), cuda_info())
    assert (hp.precision, hp.precision_reason) == (expected.value, expected.reason)
    batch = next(iter(GraspDataModule([str(frames)], input_size=(32, 32), num_workers=0).test_dataloader()))
    with torch.no_grad():
        logits, box = module(batch["image"])
        out = module.predict_step(batch, 0)
    assert logits.shape == (len(batch["image"]), 3) and box.shape == (len(batch["image"]), 4)
    assert out["box"].min() >= 0 and out["box"].max() <= 1 and out["class_id"].max() < 3


def test_test_writes_json_and_validate_runs(trained):
    work, frames = trained
    ckpt = work / "runs/egrasp/version_0/checkpoints/best.ckpt"
    out = work / "metrics" / "test.json"
    proc = run_cli("test", "--config", CONFIG, "--data.frames", frames, "--ckpt_path", ckpt,
                   "--data.num_workers", "0", "--metrics_json", out, "--quiet", cwd=work)
    assert proc.returncode == 0, proc.stderr
    assert "callbacks used to create the checkpoint" not in proc.stderr  # dropped on purpose
    metrics = json.loads(out.read_text())
    keys = ["test/acc", "test/precision", "test/recall", "test/f1", "test/miou", "test/le",
            "test/jacc@0.25", "test/jacc@0.30", "test/jacc@0.35", "test/jacc@0.40", "test/loss"]
    for key in keys:
        assert 0.0 <= metrics[key] <= (10.0 if key == "test/loss" else 1.0), (key, metrics)
    assert abs(metrics["test/le"] - (1 - metrics["test/miou"])) < 1e-6
    assert metrics["n_test_frames"] == 6
    assert (metrics["split"], metrics["test_on"]) == ("image", "test")
    assert metrics["protocol"].startswith("image-wise")
    # a checkpoint on a whole new file: every labelled frame, and the metrics file says so
    new = work / "new.h5"
    write_toy_frames(new, n_frames=9, classes=("cup", "pen", "box"), seed=7)
    whole = work / "metrics" / "new.json"
    proc = run_cli("test", "--config", CONFIG, "--data.frames", new, "--ckpt_path", ckpt,
                   "--data.split", "all", "--data.num_workers", "0", "--metrics_json", whole,
                   "--quiet", cwd=work)
    assert proc.returncode == 0, proc.stderr
    on_new = json.loads(whole.read_text())
    assert on_new["n_test_frames"] == 9 and on_new["protocol"].startswith("every labelled frame")
    # without --metrics_json the file goes next to the checkpoint
    proc = run_cli("test", "--config", CONFIG, "--data.frames", frames, "--ckpt_path", ckpt,
                   "--data.num_workers", "0", "--quiet", cwd=work)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(ckpt.with_suffix(".metrics.json").read_text())["test/acc"] == metrics["test/acc"]
    proc = run_cli("validate", "--config", CONFIG, "--data.frames", frames, "--ckpt_path", ckpt,
                   "--data.num_workers", "0", cwd=work)
    assert proc.returncode == 0, proc.stderr
    assert "val/miou" in proc.stdout


def test_bad_input_is_one_line(trained, tmp_path):
    work, frames = trained
    ckpt = work / "runs/egrasp/version_0/checkpoints/best.ckpt"
    base = ["--config", CONFIG, "--data.frames", frames, "--quiet"]
    assert_clean_error(run_cli("fit", *base, "--model.lamda_cls", "1"), "model.lamda_cls")
    assert_clean_error(run_cli("test", *base, "--ckpt_path", tmp_path / "no.ckpt"), "no.ckpt",
                       "no such checkpoint")
    unlabelled = tmp_path / "unl.h5"
    write_toy_frames(unlabelled, n_frames=0, n_unlabelled=3)
    assert_clean_error(run_cli("fit", "--config", CONFIG, "--data.frames", unlabelled), "unl.h5",
                       "no labelled frames")
    other = tmp_path / "other.h5"
    write_toy_frames(other, n_frames=6, classes=("cup", "pen", "mug"))
    assert_clean_error(run_cli("test", "--config", CONFIG, "--data.frames", other, "--ckpt_path", ckpt),
                       "other.h5", "do not match")
    assert_clean_error(run_cli("fit", *base, "--stage", "nope"), "--stage")


def test_resume_from_last_checkpoint(trained):
    work, frames = trained
    last = work / "runs/egrasp/version_0/checkpoints/last.ckpt"
    proc = run_cli("fit", "--config", CONFIG, "--data.frames", frames, *FAST, "--trainer.max_epochs", "3",
                   "--ckpt_path", last, "--stage", "source", cwd=work)
    assert proc.returncode == 0, proc.stderr
    resumed = sorted((work / "runs/egrasp").glob("version_*/checkpoints/last.ckpt"))[-1]
    assert torch.load(resumed, map_location="cpu", weights_only=True)["epoch"] == 2


def test_last_checkpoint_follows_every_epoch(trained, tmp_path):
    """With lr 0 val/loss never improves after epoch 0: best.ckpt stays at epoch 0, but
    last.ckpt must still hold the latest epoch, or a resumed run would repeat epochs."""
    _, frames = trained
    proc = run_cli("fit", "--config", CONFIG, "--data.frames", frames, *FAST, "--model.lr", "0",
                   "--trainer.max_epochs", "3", "--checkpoint.dirpath", tmp_path / "ck", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    epoch = {name: torch.load(tmp_path / "ck" / f"{name}.ckpt", map_location="cpu",
                              weights_only=True)["epoch"] for name in ("best", "last")}
    assert epoch == {"best": 0, "last": 2}


def test_ddp_two_processes_on_cpu(tmp_path):
    frames = tmp_path / "toy.h5"
    write_toy_frames(frames, n_frames=32, classes=("cup", "pen"))
    proc = run_cli("fit", "--config", CONFIG, "--data.frames", frames, *FAST, "--trainer.max_epochs", "1",
                   "--trainer.accelerator", "cpu", "--trainer.devices", "2", "--trainer.strategy", "ddp",
                   cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    run = tmp_path / "runs" / "egrasp" / "version_0"
    assert (run / "checkpoints" / "best.ckpt").is_file()
    rows = (run / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert "val/acc" in header and len(rows) >= 2
    assert not Path(tmp_path / "runs" / "egrasp" / "version_1").exists()  # rank 1 logs nothing


@pytest.fixture(scope="module")
def takes(tmp_path_factory):
    """A frames file of 9 recordings, one class each, 3 per class: configs/demo.yaml splits it
    recording-wise."""
    frames = tmp_path_factory.mktemp("takes") / "takes.h5"
    write_toy_frames(frames, n_frames=54, classes=("cup", "pen", "box"), n_recordings=9,
                     class_per_recording=True, n_unlabelled=0)
    return frames


def test_demo_config_trains_from_memory_with_fused_adam(takes, tmp_path):
    """configs/demo.yaml stacked on the paper's config: cached frames, fused Adam, cosine lr."""
    frames = takes
    demo = ROOT / "configs" / "demo.yaml"
    proc = run_cli("fit", "--config", CONFIG, "--config", demo, "--data.frames", frames,
                   "--model.input_size", "[32, 32]", "--trainer.max_epochs", "1",
                   "--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1",
                   "--trainer.precision", "32-true", "--checkpoint.dirpath", tmp_path / "ckpt",
                   "--trainer.logger", "false", "--quiet", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "LeafSpec" not in proc.stderr and "will be overridden" not in proc.stderr, proc.stderr
    ckpt = torch.load(tmp_path / "ckpt" / "last.ckpt", map_location="cpu", weights_only=False)
    group = ckpt["optimizer_states"][0]["param_groups"][0]
    assert group["fused"] is True and group["lr"] < 1e-3  # one cosine step down from 1e-3
    import yaml

    cfg = yaml.safe_load(demo.read_text())  # the schedule spans the demo's epochs
    assert ckpt["lr_schedulers"][0]["T_max"] == cfg["trainer"]["max_epochs"]


def _budget_config(tmp_path: Path, minutes: float) -> Path:
    cfg = tmp_path / f"budget_{minutes}.yaml"
    cfg.write_text("trainer:\n  callbacks:\n    - class_path: evgrasp.training.callbacks.TimeBudget\n"
                   f"      init_args: {{minutes: {minutes}}}\n")
    return cfg


@pytest.mark.parametrize(("minutes", "epochs"), [(0.0001, 3), (60.0, 5)])
def test_time_budget_fits_the_cosine_schedule(takes, tmp_path, minutes, epochs):
    """A budget too small for the configured 5 epochs: the epoch time is measured on epoch 1,
    and at the start of epoch 2 the plan becomes 3 epochs with a cosine schedule over 3 (the
    smallest plan: the epoch under way is finished). A big budget changes nothing. A resumed
    run keeps the plan and trains no further."""
    frames = takes
    demo = ROOT / "configs" / "demo.yaml"
    args = ["--config", CONFIG, "--config", demo, "--config", _budget_config(tmp_path, minutes),
            "--data.frames", frames, "--model.input_size", "[32, 32]", "--trainer.max_epochs", "5",
            "--lr_scheduler.init_args.T_max", "5", "--trainer.limit_train_batches", "2",
            "--data.batch_size", "4",
            "--trainer.limit_val_batches", "1", "--checkpoint.dirpath", tmp_path / "ckpt",
            "--trainer.logger", "false"]
    proc = run_cli("fit", *args, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    last = tmp_path / "ckpt" / "last.ckpt"
    ckpt = torch.load(last, map_location="cpu", weights_only=False)
    assert ckpt["epoch"] == epochs - 1
    assert ckpt["lr_schedulers"][0]["T_max"] == epochs
    (plan,) = [s["plan"] for s in ckpt["callbacks"].values() if "plan" in s]
    assert plan["epochs"] == epochs and plan["configured_epochs"] == 5 and plan["epoch_s"] > 0
    assert f"time budget {minutes:g} min" in proc.stderr, proc.stderr
    proc = run_cli("fit", *args, "--ckpt_path", last, "--quiet", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    resumed = torch.load(last, map_location="cpu", weights_only=False)
    assert resumed["global_step"] == ckpt["global_step"] == 2 * epochs  # no step more
