"""Real inputs for the inference tests: a frames file encoded from a real DAVIS346 recording,
labelled, and a checkpoint written by the real training code (GraspModule + Lightning Trainer).

Other test_infer*/test_export*/test_stream* modules import the helpers below; conftest's session
fixtures ``infer_data`` (the checkpoint trained once per session: a few CPU steps at a 32 x 32
input) and ``exported_onnx`` build on them.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from evgrasp.encode import EncoderConfig, StreamEncoder
from evgrasp.framesfile import FramesWriter
from evgrasp.io import read_events
from evgrasp.labels import HEADER

CLASSES = ("cup", "pen")
INPUT_SIZE = (32, 32)
ENCODER = EncoderConfig(window_us=20_000, stride_us=5_000)


def grasp_rect(t_end_us: int, t_mid_us: int) -> tuple[str, np.ndarray]:
    """A label that moves with time: class by half of the recording, one tilted rectangle."""
    cls = CLASSES[int(t_end_us >= t_mid_us)]
    cx, cy = 120 + (t_end_us // 1000) % 80, 110 + (t_end_us // 2000) % 40
    rect = np.array([[cx - 30, cy - 8], [cx + 30, cy + 8], [cx + 26, cy + 22], [cx - 34, cy + 6]],
                    np.float32)
    return cls, rect


def make_frames_file(recording: Path, out: Path) -> Path:
    """Encode a real recording with :data:`ENCODER` and label every window but the first."""
    events = read_events(recording)
    enc = StreamEncoder(ENCODER, events.sensor_size)
    parts = [enc.push(events), enc.flush()]
    frames, t0, t1 = (np.concatenate([p[i] for p in parts]) for i in range(3))
    mid = int((int(events.t[0]) + int(events.t[-1])) // 2)
    names, grasps = [None], [np.zeros((0, 4, 2), np.float32)]
    for t in t1[1:]:
        cls, rect = grasp_rect(int(t), mid)
        names.append(cls)
        grasps.append(rect[None])
    attrs = {**ENCODER.to_attrs(), "label_tolerance_us": 20_000}
    with FramesWriter(out, ENCODER.channels, events.sensor_size, classes=CLASSES, attrs=attrs) as w:
        w.add_source(recording.name)
        w.append(frames, t0, t1, names, grasps)
    return out


def write_labels_csv(recording: Path, out: Path) -> Path:
    """Labels CSV (docs/formats.md) for a recording, one rectangle every 5 ms."""
    events = read_events(recording)
    t_first, t_last = int(events.t[0]), int(events.t[-1])
    mid = (t_first + t_last) // 2
    lines = [",".join(HEADER)]
    for t in range(t_first + 20_000, t_last + 1, 5_000):
        cls, rect = grasp_rect(t, mid)
        lines.append(",".join([str(t), cls, *(f"{v:g}" for v in rect.reshape(-1))]))
    out.write_text("\n".join(lines) + "\n")
    return out


def train_checkpoint(frames: Path, ckpt: Path, steps: int = 3, drop_hparams: tuple[str, ...] = (),
                     lr: float = 1e-3) -> Path:
    """Train GraspModule on ``frames`` for a few steps with a real Trainer; save the checkpoint.

    ``drop_hparams`` removes fields from the module's saved hyperparameters before saving, as a
    run of an older evgrasp that did not have them would.
    """
    import pytorch_lightning as pl

    from evgrasp.data import GraspDataModule
    from evgrasp.training import GraspModule

    torch.manual_seed(0)
    dm = GraspDataModule(str(frames), input_size=INPUT_SIZE, batch_size=8, num_workers=0,
                         val_fraction=0.2, test_fraction=0.0)
    module = GraspModule(model="csa_aincepnet", num_classes=dm.num_classes,
                         class_names=dm.class_names, in_channels=dm.in_channels,
                         input_size=INPUT_SIZE, sensor_size=dm.sensor_size, encoder=dm.encoder,
                         lr=lr)
    for key in drop_hparams:
        del module.hparams[key]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        trainer = pl.Trainer(max_steps=steps, accelerator="cpu", devices=1, logger=False,
                             enable_checkpointing=False, enable_progress_bar=False,
                             enable_model_summary=False, num_sanity_val_steps=0,
                             limit_val_batches=1, default_root_dir=str(ckpt.parent))
        trainer.fit(module, datamodule=dm)
        trainer.save_checkpoint(ckpt)
    return ckpt


def test_fixture_checkpoint_is_a_lightning_checkpoint(infer_data):
    ckpt = torch.load(infer_data["ckpt"], map_location="cpu", weights_only=True)
    assert ckpt["global_step"] == 3
    hp = ckpt["hyper_parameters"]
    assert hp["model"] == "csa_aincepnet" and hp["class_names"] == list(CLASSES)
    assert hp["input_size"] == list(INPUT_SIZE) and hp["sensor_size"] == [346, 260]
    assert hp["encoder"]["stride_us"] == 5_000
