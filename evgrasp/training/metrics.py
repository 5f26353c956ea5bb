"""The paper's metrics (seed 004, section III-A) as torchmetrics ``Metric``s, synced across processes.

Boxes are (x_min, y_min, x_max, y_max). A frame may have several ground-truth boxes, padded with
NaN rows to a common K; the prediction is scored against its best-matching box (highest IoU, the
first one on ties), as docs/metrics.md says.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch
from torchmetrics import Metric, MetricCollection
from torchmetrics.classification import (
    MulticlassAccuracy,
    MulticlassF1Score,
    MulticlassPrecision,
    MulticlassRecall,
)

from evgrasp import geometry

#: Jaccard thresholds of the paper (section III-A, Eq. 21)
PAPER_THRESHOLDS = (0.25, 0.30, 0.35, 0.40)
#: what :class:`ClassMetrics` maps negative target ids (frames without a class) to, and skips
IGNORE_INDEX = -1
#: the values of :class:`ClassMetrics`, in this order
CLASS_METRICS = ("acc", "precision", "recall", "f1")


def box_iou(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """IoU of each prediction (B, 4) with each of its ground-truth boxes (B, K, 4) -> (B, K).

    :func:`evgrasp.geometry.iou` in float32 (the definition inference uses too). A box with
    x_max < x_min (or y) has zero area; NaN ground-truth rows (padding) give NaN.
    """
    gt = gt.float()
    iou = geometry.iou(pred.float().unsqueeze(1), gt)
    return torch.where(torch.isnan(gt).any(dim=-1), torch.full_like(iou, float("nan")), iou)


def best_match(pred: torch.Tensor, gt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For each frame the ground-truth box that overlaps the prediction most.

    ``gt`` (B, K, 4) with NaN padding rows. Returns ``(iou (B,), box (B, 4), valid (B,) bool)``;
    ``valid`` is False for a frame without any ground-truth box (its iou is 0, its box NaN).
    """
    if gt.dim() == 2:
        gt = gt.unsqueeze(1)
    iou = box_iou(pred, gt)
    valid_box = ~torch.isnan(iou)
    # -1 for padding so that a real box with IoU 0 still wins; argmax takes the first maximum
    idx = torch.where(valid_box, iou, torch.full_like(iou, -1.0)).argmax(dim=1)
    rows = torch.arange(gt.shape[0], device=gt.device)
    valid = valid_box.any(dim=1)
    best_iou = torch.where(valid, iou[rows, idx], torch.zeros_like(iou[:, 0]))
    return best_iou, gt[rows, idx], valid


def threshold_key(theta: float) -> str:
    """Log name of a Jaccard threshold: 0.25 -> 'jacc@0.25'."""
    return f"jacc@{theta:.2f}"


class BoxMetrics(Metric):
    """Mean IoU, localisation error (1 - mean IoU) and Jaccard accuracy at each threshold.

    Jaccard accuracy at theta is the share of frames with IoU >= theta (Eq. 21). The threshold
    list is free, so an IoU-threshold curve (e.g. 0.05 steps) is one instance of this metric.
    Frames without a ground-truth box are not counted.
    """

    full_state_update = False
    higher_is_better = True

    def __init__(self, thresholds: Sequence[float] = PAPER_THRESHOLDS, **kwargs):
        super().__init__(**kwargs)
        self.thresholds = [float(t) for t in thresholds]
        self.add_state("iou_sum", torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.tensor(0, dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("hits", torch.zeros(len(self.thresholds), dtype=torch.long), dist_reduce_fx="sum")

    def update(self, pred_box: torch.Tensor, gt_boxes: torch.Tensor) -> None:
        """``pred_box`` (B, 4); ``gt_boxes`` (B, K, 4) NaN-padded (or (B, 4) for one box each)."""
        iou, _, valid = best_match(pred_box.detach(), gt_boxes)
        iou = iou[valid].double()
        self.iou_sum += iou.sum()
        self.count += iou.numel()
        th = torch.tensor(self.thresholds, dtype=torch.float64, device=iou.device)
        self.hits += (iou.unsqueeze(1) >= th).sum(dim=0)

    def compute(self) -> dict[str, torch.Tensor]:
        n = self.count.clamp(min=1).double()
        miou = (self.iou_sum / n).float()
        out = {"miou": miou, "le": 1.0 - miou}
        for theta, hit in zip(self.thresholds, self.hits, strict=True):
            out[threshold_key(theta)] = (hit.double() / n).float()
        return out


class ClassMetrics(Metric):
    """Accuracy and macro precision, recall and F1: torchmetrics' multiclass metrics, together.

    Accuracy is micro (correct frames / frames). Macro averages run over the classes present in
    the targets or the predictions of the whole epoch; a class absent from both has no defined
    precision or recall and is left out (with all classes always counted, a 91-class model
    evaluated on 10 objects would be capped at 10/91). A class that is predicted but never true
    has recall 0/0 := 0; one that is true but never predicted has precision 0/0 := 0
    (scikit-learn's ``zero_division=0``). Macro F1 is the mean of the per-class F1 scores (not
    the F1 of macro precision and recall). Frames with a negative target id are skipped; an
    epoch without frames gives 0 everywhere. These are torchmetrics' ``average="micro"`` /
    ``"macro"`` definitions (its macro weights leave out classes with tp + fp + fn = 0).

    The four torchmetrics metrics hold (and sync) the state; this metric forwards
    ``update``, ``forward``, ``compute`` and ``reset`` to them and counts their updates.
    """

    full_state_update = False
    higher_is_better = True

    def __init__(self, num_classes: int, **kwargs):
        super().__init__(compute_with_cache=False)  # the four metrics cache and sync
        self.num_classes = int(num_classes)
        # validate_args=False: no per-batch torch.unique (a device sync); ids are trusted
        common = {"num_classes": self.num_classes, "ignore_index": IGNORE_INDEX,
                  "validate_args": False, **kwargs}
        self.scores = MetricCollection({
            "acc": MulticlassAccuracy(average="micro", **common),
            "precision": MulticlassPrecision(average="macro", **common),
            "recall": MulticlassRecall(average="macro", **common),
            "f1": MulticlassF1Score(average="macro", **common)}, compute_groups=False)

    @staticmethod
    def _ids(logits_or_pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Predicted and target ids as one (1, N) row each (an empty batch stays valid), every
        negative target id mapped to :data:`IGNORE_INDEX`."""
        pred = logits_or_pred.argmax(dim=1) if logits_or_pred.dim() == 2 else logits_or_pred
        return (pred.long().reshape(1, -1),
                target.long().reshape(1, -1).clamp(min=IGNORE_INDEX))

    def update(self, logits_or_pred: torch.Tensor, target: torch.Tensor) -> None:
        """Logits (B, C) or predicted class ids (B,); target ids (B,) (negative ids are skipped)."""
        self.scores.update(*self._ids(logits_or_pred, target))

    def forward(self, logits_or_pred: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
        """The batch's values; the batch is accumulated too (as ``Metric.forward`` does)."""
        return self._in_order(self.scores(*self._ids(logits_or_pred, target)))

    def compute(self) -> dict[str, torch.Tensor]:
        with warnings.catch_warnings():  # an empty epoch: this metric has warned already
            warnings.filterwarnings("ignore", "The ``compute`` method of metric", UserWarning)
            return self._in_order(self.scores.compute())

    @staticmethod
    def _in_order(values: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """acc, precision, recall, f1 (a MetricCollection sorts its names)."""
        return {name: values[name] for name in CLASS_METRICS}

    def reset(self) -> None:
        super().reset()
        self.scores.reset()

    @property
    def update_count(self) -> int:
        """Batches accumulated since the last reset, by ``update`` or ``forward``."""
        return self.scores["acc"].update_count

    @property
    def update_called(self) -> bool:
        return self.update_count > 0

    @property
    def metric_state(self) -> dict[str, torch.Tensor]:
        """The four metrics' states, as ``{"acc.tp": ..., "precision.tp": ...}``."""
        return {f"{name}.{key}": value for name, state in self.scores.metric_state.items()
                for key, value in state.items()}
