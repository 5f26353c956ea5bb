"""The paper's metrics (seed 004, section III-A) as torchmetrics ``Metric``s, synced across processes.

Boxes are (x_min, y_min, x_max, y_max). A frame may have several ground-truth boxes, padded with
NaN rows to a common K; the prediction is scored against its best-matching box (highest IoU, the
first one on ties), as REFERENCE section 6 says.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchmetrics import Metric

#: Jaccard thresholds of the paper (section III-A, Eq. 21)
PAPER_THRESHOLDS = (0.25, 0.30, 0.35, 0.40)


def box_iou(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """IoU of each prediction (B, 4) with each of its ground-truth boxes (B, K, 4) -> (B, K).

    A box with x_max < x_min (or y) has zero area; NaN ground-truth rows give NaN.
    """
    pred = pred.float().unsqueeze(1)
    gt = gt.float()
    iw = (torch.minimum(pred[..., 2], gt[..., 2]) - torch.maximum(pred[..., 0], gt[..., 0])).clamp(min=0)
    ih = (torch.minimum(pred[..., 3], gt[..., 3]) - torch.maximum(pred[..., 1], gt[..., 1])).clamp(min=0)
    inter = iw * ih

    def area(b: torch.Tensor) -> torch.Tensor:
        return (b[..., 2] - b[..., 0]).clamp(min=0) * (b[..., 3] - b[..., 1]).clamp(min=0)

    union = area(pred) + area(gt) - inter
    iou = torch.where(union > 0, inter / union.clamp(min=torch.finfo(torch.float32).tiny),
                      torch.zeros_like(inter))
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
    """Accuracy and macro precision, recall and F1 from a confusion matrix.

    Macro averages run over the classes present in the targets or the predictions of the whole
    epoch; a class absent from both has no defined precision or recall and is left out (with
    all classes always counted, a 91-class model evaluated on 10 objects would be capped at
    10/91). A class that is predicted but never true has recall 0/0 := 0; one that is true but
    never predicted has precision 0/0 := 0 (scikit-learn's ``zero_division=0``). Macro F1 is the
    mean of the per-class F1 scores (not the F1 of macro precision and recall).
    """

    full_state_update = False
    higher_is_better = True

    def __init__(self, num_classes: int, **kwargs):
        super().__init__(**kwargs)
        self.num_classes = int(num_classes)
        self.add_state("confusion", torch.zeros(self.num_classes, self.num_classes, dtype=torch.long),
                       dist_reduce_fx="sum")

    def update(self, logits_or_pred: torch.Tensor, target: torch.Tensor) -> None:
        """Logits (B, C) or predicted class ids (B,); target ids (B,) (negative ids are skipped)."""
        pred = logits_or_pred.argmax(dim=1) if logits_or_pred.dim() == 2 else logits_or_pred
        pred, target = pred.long().flatten(), target.long().flatten()
        keep = target >= 0
        idx = target[keep] * self.num_classes + pred[keep]
        self.confusion += torch.bincount(idx, minlength=self.num_classes ** 2).view_as(self.confusion)

    def compute(self) -> dict[str, torch.Tensor]:
        cm = self.confusion.double()
        tp = cm.diag()
        true_n, pred_n = cm.sum(dim=1), cm.sum(dim=0)
        present = (true_n + pred_n) > 0
        precision = torch.where(pred_n > 0, tp / pred_n.clamp(min=1), torch.zeros_like(tp))
        recall = torch.where(true_n > 0, tp / true_n.clamp(min=1), torch.zeros_like(tp))
        denom = precision + recall
        f1 = torch.where(denom > 0, 2 * precision * recall / denom.clamp(min=1e-12), torch.zeros_like(tp))
        k = present.sum().clamp(min=1)
        total = cm.sum().clamp(min=1)
        return {"acc": (tp.sum() / total).float(),
                "precision": (precision[present].sum() / k).float(),
                "recall": (recall[present].sum() / k).float(),
                "f1": (f1[present].sum() / k).float()}
