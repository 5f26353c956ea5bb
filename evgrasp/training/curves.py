"""IoU-threshold curves: the share of frames whose best-matching box reaches each IoU threshold.

The paper reports Jaccard accuracy at four thresholds (seed 004, Eq. 21, Tables VIII-IX); the
:class:`IoUCurve` callback computes it at every 0.05 step from 0.05 to 1.00 for each split
(train, val, test) with :class:`~evgrasp.training.metrics.BoxMetrics` (best match among a
frame's ground-truth boxes) and saves ``iou_curve_<split>.json`` (the values) and
``iou_curve_<split>.png`` (the plot) in the run's log directory after each epoch of that split.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytorch_lightning as pl
import torch
from pytorch_lightning.callbacks import Callback

from evgrasp.errors import EvgraspError
from evgrasp.training.metrics import PAPER_THRESHOLDS, BoxMetrics, threshold_key
from evgrasp.utils import atomic_output

SPLITS = ("train", "val", "test")


def curve_thresholds(step: float = 0.05) -> list[float]:
    """Thresholds ``step, 2 step, ..., 1.0`` rounded to 4 decimals (0.05 -> 20 values)."""
    n = int(round(1.0 / step))
    if not (0 < step <= 0.5) or abs(n * step - 1.0) > 1e-9:
        raise EvgraspError(f"IoU curve step must divide 1 (e.g. 0.05), got {step}")
    return [round(i * step, 4) for i in range(1, n + 1)]


def write_curve(out_dir: str | os.PathLike, split: str, values: dict[str, Any]) -> tuple[Path, Path]:
    """Write ``iou_curve_<split>.json`` and ``.png`` (atomically) into ``out_dir``; their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    json_path, png_path = out_dir / f"iou_curve_{split}.json", out_dir / f"iou_curve_{split}.png"
    with atomic_output(json_path, force=True) as tmp:
        tmp.write_text(json.dumps(values, indent=2) + "\n")
    fig, ax = plt.subplots(figsize=(5, 3.6))
    ax.plot(values["thresholds"], values["jaccard"], marker="o", ms=3)
    for theta in PAPER_THRESHOLDS:
        ax.axvline(theta, color="0.85", lw=0.8, zorder=0)
    ax.set(xlim=(0, 1), ylim=(0, 1.02), xlabel="IoU threshold",
           ylabel="share of frames with IoU >= threshold",
           title=f"{split}: mean IoU {values['miou']:.3f}, epoch {values['epoch']}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_output(png_path, force=True) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return json_path, png_path


class IoUCurve(Callback):
    """Jaccard accuracy at every ``step`` of the IoU threshold, per split, saved as JSON + plot.

    The predicted boxes are taken from the module's forward pass (a forward hook), so nothing
    is computed twice.

    Args:
        step: threshold step; the curve runs from ``step`` to 1.0.
        splits: the splits whose curve is written (train, val, test).
        dirpath: where ``iou_curve_<split>.json/.png`` go (default: the trainer's log_dir).
    """

    def __init__(self, step: float = 0.05, splits: Sequence[str] = SPLITS, dirpath: str | None = None):
        self.thresholds = curve_thresholds(step)
        unknown = set(splits) - set(SPLITS)
        if unknown:
            raise EvgraspError(f"unknown IoU curve split(s) {sorted(unknown)} (train, val, test)")
        self.splits = tuple(splits)
        self.dirpath = dirpath
        self.metrics: dict[str, BoxMetrics] = {}
        self.written: dict[str, Path] = {}
        self._last_box: torch.Tensor | None = None
        self._hook = None

    def _capture(self, module: torch.nn.Module, args: Any, output: Any) -> None:
        if isinstance(output, (tuple, list)) and len(output) == 2:
            self._last_box = output[1].detach()

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if self._hook is None:
            self._hook = pl_module.register_forward_hook(self._capture)
        for split in self.splits:
            self.metrics.setdefault(split, BoxMetrics(self.thresholds))

    def teardown(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if self._hook is not None:
            self._hook.remove()
            self._hook = None

    def _update(self, split: str, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any) -> None:
        box, self._last_box = self._last_box, None
        if split not in self.metrics or box is None or trainer.sanity_checking or \
                not isinstance(batch, dict) or "boxes" not in batch:
            return
        metric = self.metrics[split].to(box.device)
        if not torch.isnan(box).all():  # a classification-only model has no boxes
            metric.update(box.float(), batch["boxes"])

    def _finish(self, split: str, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        metric = self.metrics.get(split)
        if metric is None or trainer.sanity_checking or not metric.update_count:
            return
        values = {k: float(v) for k, v in metric.compute().items()}
        n_frames = int(metric.count)
        metric.reset()
        if not trainer.is_global_zero:
            return
        out = {"split": split, "epoch": int(trainer.current_epoch), "n_frames": n_frames,
               "miou": values["miou"], "thresholds": self.thresholds,
               "jaccard": [values[threshold_key(t)] for t in self.thresholds]}
        out_dir = self.dirpath or trainer.log_dir or trainer.default_root_dir
        self.written[split] = write_curve(out_dir, split, out)[0]

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self._update("train", trainer, pl_module, batch)

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx,
                                dataloader_idx=0) -> None:
        self._update("val", trainer, pl_module, batch)

    def on_test_batch_end(self, trainer, pl_module, outputs, batch, batch_idx,
                          dataloader_idx=0) -> None:
        self._update("test", trainer, pl_module, batch)

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._finish("train", trainer, pl_module)

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._finish("val", trainer, pl_module)

    def on_test_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._finish("test", trainer, pl_module)
