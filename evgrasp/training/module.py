"""GraspModule: the LightningModule that trains any registry model on frames files.

The checkpoint contract (docs/architecture.md): plain-typed hyperparameters, so
``GraspModule.load_from_checkpoint(path)`` needs nothing else; ``module(x)`` takes float frames
in [0, 1] (B, C, H, W) at ``input_size`` and returns ``(logits, box)``, box normalised to [0, 1].
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import pytorch_lightning as pl
import torch
from torch import nn

from evgrasp.errors import EvgraspError
from evgrasp.models import build_model
from evgrasp.training.losses import grasp_loss
from evgrasp.training.metrics import PAPER_THRESHOLDS, BoxMetrics, ClassMetrics

SPLITS = ("train", "val", "test")


class SplitMetrics(nn.Module):
    """The classification and box metrics of one split."""

    def __init__(self, num_classes: int, thresholds: Sequence[float], tasks: Sequence[str]):
        super().__init__()
        self.cls = ClassMetrics(num_classes) if "cls" in tasks else None
        self.box = BoxMetrics(thresholds) if "box" in tasks else None

    def update(self, logits: torch.Tensor, box: torch.Tensor, batch: dict[str, torch.Tensor]) -> None:
        if self.cls is not None:
            self.cls.update(logits.detach(), batch["class_id"])
        if self.box is not None:
            self.box.update(box.detach().float(), batch["boxes"])

    def compute_and_reset(self) -> dict[str, torch.Tensor]:
        out: dict[str, torch.Tensor] = {}
        for m in (self.cls, self.box):
            if m is not None and m.update_count:
                out.update(m.compute())  # synced across processes by torchmetrics
            if m is not None:
                m.reset()
        return out


def adam(params, lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel: one pass over all parameters instead of ~10 small ops per
    tensor (on a 2-core CPU the default per-tensor loop took a fifth of each training step)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


class GraspModule(pl.LightningModule):
    """Multi-task training: ``lambda_cls`` x cross-entropy + ``lambda_box`` x box MSE, Adam.

    ``num_classes``, ``class_names``, ``in_channels``, ``sensor_size`` and ``encoder`` come from
    the frames file (the CLI links them from the data module). ``channels_last`` keeps the
    convolutions in NHWC memory layout (faster on some CPUs; see BENCHMARKS.md).
    ``precision`` and ``precision_reason`` are a record, not a setting: at fit/test start they
    are replaced by what the :class:`~evgrasp.training.trainer.EvgraspTrainer` resolved (e.g.
    ``32-true``, "auto: ... has no bf16 units"), so the checkpoint says how it was trained.
    """

    def __init__(self, model: str = "csa_aincepnet", num_classes: int = 1,
                 class_names: list[str] | None = None, in_channels: int = 3,
                 input_size: tuple[int, int] = (224, 224), sensor_size: tuple[int, int] = (346, 260),
                 encoder: dict[str, Any] | None = None, lambda_cls: float = 2.0,
                 lambda_box: float = 0.5, lr: float = 1e-3, channels_last: bool = False,
                 jaccard_thresholds: list[float] | None = None, precision: str | None = None,
                 precision_reason: str | None = None):
        super().__init__()
        class_names = [str(c) for c in class_names] if class_names else [str(i) for i in range(num_classes)]
        if len(class_names) != int(num_classes):
            raise EvgraspError(f"{len(class_names)} class names for num_classes={num_classes}")
        thresholds = [float(t) for t in (jaccard_thresholds or PAPER_THRESHOLDS)]
        self.save_hyperparameters({
            "model": str(model), "num_classes": int(num_classes), "class_names": class_names,
            "in_channels": int(in_channels), "input_size": [int(v) for v in input_size],
            "sensor_size": [int(v) for v in sensor_size], "encoder": dict(encoder or {}),
            "lambda_cls": float(lambda_cls), "lambda_box": float(lambda_box), "lr": float(lr),
            "channels_last": bool(channels_last), "jaccard_thresholds": thresholds,
            "precision": precision, "precision_reason": precision_reason})
        self.net = build_model(model, int(num_classes), int(in_channels), self.hparams.input_size)
        self.tasks = self.net.tasks
        self.class_names = class_names
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        if channels_last:
            self.net = self.net.to(memory_format=torch.channels_last)
        self.split_metrics = nn.ModuleDict({f"{s}_metrics": SplitMetrics(int(num_classes), thresholds, self.tasks)
                                            for s in SPLITS})

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Float frames in [0, 1] (B, C, H, W) -> (logits (B, num_classes), box (B, 4) in [0, 1])."""
        return self.net(x.contiguous(memory_format=self.memory_format))

    def setup(self, stage: str) -> None:
        choice = getattr(self.trainer, "precision_choice", None)
        if choice is not None and stage == "fit":
            self.hparams["precision"] = choice.value
            self.hparams["precision_reason"] = choice.reason

    def _step(self, batch: dict[str, torch.Tensor], split: str) -> torch.Tensor:
        logits, box = self(batch["image"])
        loss, ce, mse = grasp_loss(logits, box, batch["class_id"], batch["boxes"],
                                   self.hparams.lambda_cls, self.hparams.lambda_box, self.tasks)
        n = batch["image"].shape[0]
        on_step = split == "train"
        self.log(f"{split}/loss", loss, on_step=on_step, on_epoch=True, prog_bar=True, batch_size=n,
                 sync_dist=not on_step)
        self.log_dict({f"{split}/loss_cls": ce, f"{split}/loss_box": mse}, on_step=False,
                      on_epoch=True, batch_size=n, sync_dist=True)
        self.split_metrics[f"{split}_metrics"].update(logits, box, batch)
        return loss

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        return self._step(batch, "train")

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        return self._step(batch, "val")

    def test_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        return self._step(batch, "test")

    def predict_step(self, batch: Any, batch_idx: int) -> dict[str, torch.Tensor]:
        """Class ids, softmax scores and boxes clipped to [0, 1] of a batch (dict or tensor)."""
        x = batch["image"] if isinstance(batch, dict) else batch
        logits, box = self(x)
        probs = logits.float().softmax(dim=1)
        return {"class_id": probs.argmax(dim=1), "score": probs.max(dim=1).values,
                "box": box.float().clamp(0.0, 1.0)}

    def _log_epoch(self, split: str) -> None:
        values = self.split_metrics[f"{split}_metrics"].compute_and_reset()
        if values:
            self.log_dict({f"{split}/{k}": v for k, v in values.items()}, sync_dist=True)

    def on_train_epoch_start(self) -> None:
        # under DDP Lightning wraps the data module's sampler and sets the epoch of its wrapper
        # only: the augmentation's seed needs it too (a no-op without augmentation)
        datamodule = getattr(self.trainer, "datamodule", None)
        if hasattr(datamodule, "set_epoch"):
            datamodule.set_epoch(self.current_epoch)

    def on_train_epoch_end(self) -> None:
        self._log_epoch("train")

    def on_validation_epoch_end(self) -> None:
        self._log_epoch("val")

    def on_test_epoch_end(self) -> None:
        self._log_epoch("test")

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return adam(self.parameters(), self.hparams.lr)
