"""Training: the LightningModule, the paper's metrics and loss."""

from evgrasp.training.losses import box_loss, grasp_loss
from evgrasp.training.metrics import BoxMetrics, ClassMetrics, best_match, box_iou
from evgrasp.training.module import GraspModule

__all__ = ["BoxMetrics", "ClassMetrics", "GraspModule", "best_match", "box_iou", "box_loss",
           "grasp_loss"]
