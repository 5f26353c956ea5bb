"""The multi-task loss of seed 004 (Eq. 3): lambda_cls x cross-entropy + lambda_box x box MSE."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from evgrasp.training.metrics import best_match


def box_loss(pred_box: torch.Tensor, gt_boxes: torch.Tensor) -> torch.Tensor:
    """MSE (mean over the 4 coordinates and the frames, Eq. 2) against each frame's ground-truth
    box that best matches the prediction (highest IoU, first on ties; chosen without gradient).

    ``gt_boxes`` (B, K, 4) NaN-padded. Frames without a box are left out; none at all gives 0.
    """
    with torch.no_grad():
        _, target, valid = best_match(pred_box.float(), gt_boxes)
    if not bool(valid.any()):
        return pred_box.sum() * 0.0
    return F.mse_loss(pred_box[valid].float(), target[valid].float())


def grasp_loss(logits: torch.Tensor, pred_box: torch.Tensor, class_id: torch.Tensor,
               gt_boxes: torch.Tensor, lambda_cls: float = 2.0, lambda_box: float = 0.5,
               tasks: tuple[str, ...] = ("cls", "box")) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(total, cross_entropy, box_mse)``; a task the model lacks contributes 0."""
    zero = pred_box.new_zeros(()) if "box" in tasks else logits.new_zeros(())
    ce = F.cross_entropy(logits.float(), class_id.long()) if "cls" in tasks else zero
    mse = box_loss(pred_box, gt_boxes) if "box" in tasks else zero
    return lambda_cls * ce + lambda_box * mse, ce, mse
