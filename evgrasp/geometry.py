"""Axis-aligned box geometry shared by training (torch) and inference (NumPy, no torch needed).

Boxes are ``(x_min, y_min, x_max, y_max)`` in any one unit (sensor pixels at inference,
normalised to [0, 1] in training); only ratios are computed, so the unit does not matter.
"""

from __future__ import annotations

import sys

import numpy as np


def _namespace(a, b):
    """torch for tensors (imported by whoever made them: this module never imports torch), else
    NumPy with both converted to arrays."""
    torch = sys.modules.get("torch")
    if torch is not None and (isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor)):
        return torch, a, b
    return np, np.asarray(a), np.asarray(b)


def iou(a, b):
    """Intersection over union of boxes ``a`` (..., 4) and ``b`` (..., 4), broadcast: (...).

    Works on NumPy arrays and on torch tensors alike, in their dtype (and differentiable for
    tensors). A box with x_max < x_min (or y) has zero area; boxes whose union has no area,
    and boxes with a NaN coordinate, have IoU 0 (NaN fails ``union > 0``). Touching edges do
    not overlap.
    """
    xp, a, b = _namespace(a, b)
    iw = (xp.minimum(a[..., 2], b[..., 2]) - xp.maximum(a[..., 0], b[..., 0])).clip(0)
    ih = (xp.minimum(a[..., 3], b[..., 3]) - xp.maximum(a[..., 1], b[..., 1])).clip(0)
    inter = iw * ih
    area_a = (a[..., 2] - a[..., 0]).clip(0) * (a[..., 3] - a[..., 1]).clip(0)
    area_b = (b[..., 2] - b[..., 0]).clip(0) * (b[..., 3] - b[..., 1]).clip(0)
    union = area_a + area_b - inter
    positive = union > 0
    # the masked denominator keeps 0/0 out of both the values and torch's gradients
    return xp.where(positive, inter / xp.where(positive, union, 1), 0.0)
