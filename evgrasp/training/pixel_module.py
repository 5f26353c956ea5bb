"""PixelGraspModule: trains a pixel-wise grasp detector on grasp-map targets.

The checkpoint holds everything decoding needs (``max_width_px``, the decode settings, the
input channels and size, the sensor size and encoder of the frames), so
``PixelGraspModule.load_from_checkpoint(path)`` and ``evgrasp predict`` need nothing else.
Validation and test decode the top grasp of every image and score it with the rectangle
metric at every IoU and angle threshold (:mod:`evgrasp.grasp.metric`): ``val/grasp_acc@0.25``
(IoU > 0.25, angle < 30 degrees) is what the checkpoint keeps the best of.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

import numpy as np
import pytorch_lightning as pl
import torch
import torch.nn.functional as F
from torchmetrics import Metric

from evgrasp.errors import EvgraspError
from evgrasp.grasp.maps import DecodeConfig, decode_maps, grasps_to_corners
from evgrasp.grasp.metric import ANGLE_THRESHOLDS_DEG, IOU_THRESHOLDS, correct_table, metric_key
from evgrasp.models.grasp import build_pixel_model, check_input_size
from evgrasp.training.module import adam

MAPS = ("q", "cos", "sin", "width")
LOSSES = {"smooth_l1": F.smooth_l1_loss, "mse": F.mse_loss, "l1": F.l1_loss}
#: ``checkpoint["evgrasp_task"]`` of a pixel-wise checkpoint (kept out of the hyperparameters,
#: which Lightning merges into the config of ``--ckpt_path``)
TASK_KEY, TASK = "evgrasp_task", "pixel-grasp"


class GraspAccuracy(Metric):
    """Share of images whose top grasp is correct by the rectangle metric, per IoU x angle
    threshold: summed counts, synced across processes by torchmetrics."""

    full_state_update = False

    def __init__(self, iou_thresholds: Sequence[float], angle_thresholds_deg: Sequence[float]):
        super().__init__()
        self.iou_thresholds = tuple(float(t) for t in iou_thresholds)
        self.angle_thresholds = tuple(float(a) for a in angle_thresholds_deg)
        shape = (len(self.iou_thresholds), len(self.angle_thresholds))
        self.add_state("correct", torch.zeros(shape, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("total", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred_corners: Sequence[np.ndarray | None], gt: Sequence[np.ndarray]) -> None:
        """``pred_corners[b]`` the (4, 2) top grasp of image b (None: no grasp found);
        ``gt[b]`` its (K, 4, 2) ground-truth rectangles."""
        for p, g in zip(pred_corners, gt, strict=True):
            table = correct_table(p, g, self.iou_thresholds, self.angle_thresholds)
            self.correct += torch.as_tensor(table, dtype=torch.long, device=self.correct.device)
            self.total += 1

    def compute(self) -> dict[str, torch.Tensor]:
        acc = self.correct.float() / self.total.clamp(min=1)
        return {metric_key(t, a): acc[i, j] for i, t in enumerate(self.iou_thresholds)
                for j, a in enumerate(self.angle_thresholds)}


class PixelGraspModule(pl.LightningModule):
    """Loss: ``loss`` (SmoothL1 by default, GR-ConvNet's) of each map against its target,
    weighted by ``loss_weights`` (Q, cos, sin, width), plus ``aux_weight`` x the loss of an
    ``aux`` Q output where a network has one (training only). Adam at ``lr``.
    ``grasp_pixel_weight`` w > 0 weighs the angle and width losses of the pixels inside a grasp
    (target Q > 0) 1 + w times the background's (a weighted mean); 0, the references' plain mean
    over all pixels, where grasp pixels are ~1 % of an image and the background's cos 2θ = 1
    dominates what the network learns to say there.

    ``in_channels``, ``channels``, ``input_size``, ``sensor_size``, ``encoder`` and
    ``max_width_px`` come from the data module (the CLI links them); ``decode`` holds the
    :class:`~evgrasp.grasp.maps.DecodeConfig` fields used for the metric and by inference.
    ``channels_last`` keeps the network's weights and inputs in the NHWC layout, which oneDNN's
    CPU convolutions run faster (the same maps; BENCHMARKS.md, "Training throughput").
    """

    def __init__(self, model: str = "grconvnet", in_channels: int = 4,
                 channels: list[str] | None = None, input_size: int = 224,
                 sensor_size: tuple[int, int] = (640, 480), encoder: dict[str, Any] | None = None,
                 max_width_px: float = 112.0, q_fill: str = "third",
                 model_options: dict[str, Any] | None = None, loss: str = "smooth_l1",
                 loss_weights: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0),
                 aux_weight: float = 1.0, grasp_pixel_weight: float = 0.0, lr: float = 1e-3,
                 decode: dict[str, Any] | None = None,
                 iou_thresholds: list[float] | None = None,
                 angle_thresholds_deg: list[float] | None = None, channels_last: bool = False,
                 precision: str | None = None, precision_reason: str | None = None):
        super().__init__()
        if loss not in LOSSES:
            raise EvgraspError(f"unknown loss {loss!r} (choose from {', '.join(LOSSES)})")
        if not grasp_pixel_weight >= 0:
            raise EvgraspError(f"grasp_pixel_weight must be >= 0, not {grasp_pixel_weight}")
        if len(loss_weights) != 4:
            raise EvgraspError(f"loss_weights needs 4 values (q, cos, sin, width), not {loss_weights}")
        size = int(input_size[0] if isinstance(input_size, (list, tuple)) else input_size)
        try:
            check_input_size(model, (size, size))
            decode_cfg = DecodeConfig(**(decode or {}))
            net = build_pixel_model(model, int(in_channels), **dict(model_options or {}))
        except (ValueError, TypeError) as exc:
            raise EvgraspError(str(exc)) from None
        self.save_hyperparameters({
            "model": str(model), "in_channels": int(in_channels),
            "channels": [str(c) for c in channels] if channels else None, "input_size": size,
            "sensor_size": [int(v) for v in sensor_size], "encoder": dict(encoder or {}),
            "max_width_px": float(max_width_px), "q_fill": str(q_fill),
            "model_options": dict(model_options or {}), "loss": loss,
            "loss_weights": [float(w) for w in loss_weights], "aux_weight": float(aux_weight),
            "grasp_pixel_weight": float(grasp_pixel_weight),
            "lr": float(lr), "decode": asdict(decode_cfg),
            "iou_thresholds": [float(t) for t in (iou_thresholds or IOU_THRESHOLDS)],
            "angle_thresholds_deg": [float(a) for a in (angle_thresholds_deg or ANGLE_THRESHOLDS_DEG)],
            "channels_last": bool(channels_last), "precision": precision, "precision_reason": precision_reason})
        self.memory_format = torch.channels_last if channels_last else torch.contiguous_format
        self.net = net.to(memory_format=self.memory_format)
        self.decode_cfg = decode_cfg
        self.accuracy = torch.nn.ModuleDict({
            s: GraspAccuracy(self.hparams.iou_thresholds, self.hparams.angle_thresholds_deg)
            for s in ("val", "test")})

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Inputs (B, C, S, S) -> the maps ``{"q", "cos", "sin", "width"}`` (B, 1, S, S)."""
        return self.net(x.contiguous(memory_format=self.memory_format))

    def setup(self, stage: str) -> None:
        choice = getattr(self.trainer, "precision_choice", None)
        if choice is not None and stage == "fit":
            self.hparams["precision"] = choice.value
            self.hparams["precision_reason"] = choice.reason

    def losses(self, out: dict[str, torch.Tensor], maps: torch.Tensor) -> dict[str, torch.Tensor]:
        """The weighted total and each map's loss (``loss_q``, ...; ``loss_aux``)."""
        fn = LOSSES[self.hparams.loss]
        parts = {"loss_q": fn(out["q"].float(), maps[:, :1])}
        w = self.hparams.grasp_pixel_weight
        weight = 1.0 + w * (maps[:, :1] > 0).float() if w > 0 else None
        for j, k in enumerate(MAPS[1:], start=1):
            if weight is None:
                parts[f"loss_{k}"] = fn(out[k].float(), maps[:, j:j + 1])
            else:  # a weighted mean: the grasp pixels count 1 + w times
                each = fn(out[k].float(), maps[:, j:j + 1], reduction="none")
                parts[f"loss_{k}"] = (each * weight).sum() / weight.sum()
        total = sum(w * parts[f"loss_{k}"] for w, k in zip(self.hparams.loss_weights, MAPS,
                                                          strict=True))
        if "aux" in out:
            parts["loss_aux"] = fn(out["aux"].float(), maps[:, :1])
            total = total + self.hparams.aux_weight * parts["loss_aux"]
        parts["loss"] = total
        return parts

    def decode(self, out: dict[str, torch.Tensor]) -> list[np.ndarray]:
        """The grasps (k, 6) ``(q, cx, cy, theta, opening, jaw)`` of each image of a batch, in
        input pixels, best first."""
        stacked = torch.cat([out[k].detach().float() for k in MAPS], dim=1).cpu().numpy()
        return [decode_maps(m, self.hparams.max_width_px, **asdict(self.decode_cfg))
                for m in stacked]

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        out = self(batch["image"])
        parts = self.losses(out, batch["maps"])
        n = batch["image"].shape[0]
        loss = parts.pop("loss")
        self.log("train/loss", loss, on_step=True, on_epoch=True, prog_bar=True, batch_size=n)
        self.log_dict({f"train/{k}": v for k, v in parts.items()}, on_step=False, on_epoch=True,
                      batch_size=n)
        return loss

    def _eval_step(self, batch: dict[str, torch.Tensor], split: str) -> torch.Tensor:
        out = self(batch["image"])
        parts = self.losses(out, batch["maps"])
        n = batch["image"].shape[0]
        loss = parts.pop("loss")
        self.log(f"{split}/loss", loss, on_epoch=True, prog_bar=True, batch_size=n, sync_dist=True)
        self.log_dict({f"{split}/{k}": v for k, v in parts.items()}, on_epoch=True, batch_size=n,
                      sync_dist=True)
        grasps = self.decode(out)
        preds = [grasps_to_corners(g[:1])[0] if len(g) else None for g in grasps]
        rects = batch["rects"].cpu().numpy()
        counts = batch["n_rects"].cpu().numpy()
        self.accuracy[split].update(preds, [r[:k] for r, k in zip(rects, counts, strict=True)])
        return loss

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        return self._eval_step(batch, "val")

    def test_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        return self._eval_step(batch, "test")

    def _log_accuracy(self, split: str) -> None:
        metric = self.accuracy[split]
        if int(metric.total) == 0:
            return
        headline = metric_key(0.25, 30.0)
        for k, v in metric.compute().items():
            self.log(f"{split}/{k}", v, prog_bar=k == headline, sync_dist=True)
        metric.reset()

    def on_train_epoch_start(self) -> None:
        datamodule = getattr(self.trainer, "datamodule", None)
        if hasattr(datamodule, "set_epoch"):
            datamodule.set_epoch(self.current_epoch)

    def on_validation_epoch_end(self) -> None:
        self._log_accuracy("val")

    def on_test_epoch_end(self) -> None:
        self._log_accuracy("test")

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint[TASK_KEY] = TASK

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return adam(self.parameters(), self.hparams.lr)
