"""The ablation models M1-M5 (seed 004, Table II) and the single-task models (Table VII).

How Table II is read here. Its columns are the layer groups of Table I: "Layer 1" = Conv1 +
MaxPool1, "Layer 2" = Conv2 + MaxPool2, "Layer 3" = adaptive inception module 1 with its channel
sharpening attention, "Layer 4" = adaptive inception module 2 with its attention, and "Layer 3
and 4 with SA" = both inception modules with spatial attention in place of channel attention.
Every variant ends in MaxPool3 + flatten and the two heads of Table I. The names the text gives
the variants (section III-B) agree with this reading:

- M1 (layers 1-4): CSA-AIncepNet itself.
- M2 (layers 1-3), "One-CSA and One-Inception": the stem and inception module 1 + CSA.
- M3 (layers 1, 2, inception modules with SA), "Spatial Attention-Inception": both inception
  modules, each followed by spatial attention (:class:`SpatialAttention`) instead of CSA.
- M4 (layer 3 only), "Inception Network": inception module 1 + CSA without the stem's
  convolutions. Applied at full resolution the flatten would feed 3.2 M features to the dense
  layer (411 M weights), so the stem's /8 downsampling is kept as three parameter-free 3x3/2
  max-pools (the strides of Conv1, MaxPool1 and MaxPool2); the module sees the same 28 x 28 grid.
- M5 (layers 1, 2), "Multi-CNN Network": the convolutional stem alone.

Table VII's single-task models share M1's backbone with one head each: ``csa_aincepnet_cls``
(object recognition) and ``csa_aincepnet_box`` (grasping position).
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

from evgrasp.models.blocks import SpatialAttention, max_pool
from evgrasp.models.csa_aincepnet import TASKS, CSAAIncepNet, GraspNet, csa_backbone, stem


def m1(num_classes: int, in_channels: int = 3, input_size: Sequence[int] = (224, 224)) -> GraspNet:
    """M1: the full CSA-AIncepNet."""
    return CSAAIncepNet(num_classes, in_channels, input_size)


def m2(num_classes: int, in_channels: int = 3, input_size: Sequence[int] = (224, 224)) -> GraspNet:
    """M2: stem + one adaptive inception module + one CSA."""
    return GraspNet(csa_backbone(in_channels, n_modules=1), num_classes, in_channels, input_size)


def m3(num_classes: int, in_channels: int = 3, input_size: Sequence[int] = (224, 224)) -> GraspNet:
    """M3: stem + two adaptive inception modules, each with spatial attention."""
    return GraspNet(csa_backbone(in_channels, attention=SpatialAttention), num_classes, in_channels,
                    input_size)


def m4(num_classes: int, in_channels: int = 3, input_size: Sequence[int] = (224, 224)) -> GraspNet:
    """M4: one adaptive inception module + CSA on the input max-pooled to 1/8 (no stem convs)."""
    body = csa_backbone(in_channels, n_modules=1, with_stem=False)
    backbone = nn.Sequential(max_pool(2), max_pool(2), max_pool(2), *body)
    return GraspNet(backbone, num_classes, in_channels, input_size)


def m5(num_classes: int, in_channels: int = 3, input_size: Sequence[int] = (224, 224)) -> GraspNet:
    """M5: the convolutional stem alone (Conv1, MaxPool1, Conv2, MaxPool2), then MaxPool3."""
    backbone = nn.Sequential(*stem(in_channels), max_pool(2), nn.Flatten())
    return GraspNet(backbone, num_classes, in_channels, input_size)


def single_task(task: str):
    """Factory of a Table VII single-task model: M1's backbone with only the ``task`` head."""
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}")

    def build(num_classes: int, in_channels: int = 3, input_size: Sequence[int] = (224, 224)) -> GraspNet:
        return CSAAIncepNet(num_classes, in_channels, input_size, tasks=(task,))

    build.__doc__ = f"CSA-AIncepNet with only the {task!r} head (Table VII)."
    return build
