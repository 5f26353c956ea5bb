"""CSA-AIncepNet (seed 004, Table I): a shared backbone and two heads.

``GraspNet`` is the generic two-head network every model of the registry is: ``backbone``
(the "shared layers" that transfer learning reuses), ``cls_head`` and ``box_head``.
``forward(x)`` returns ``(logits (B, num_classes), box (B, 4))``; the box is
(x_min, y_min, x_max, y_max) normalised to [0, 1] (the head is linear, as in Table I).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from evgrasp.models.blocks import (
    INCEPTION_1,
    INCEPTION_2,
    AdaptiveInception,
    ChannelSharpeningAttention,
    conv_relu,
    max_pool,
)

TASKS = ("cls", "box")


def classification_head(in_features: int, num_classes: int) -> nn.Sequential:
    """Dense 128 ReLU, dropout 0.5, dense num_classes (logits; the softmax is in the loss)."""
    return nn.Sequential(nn.Linear(in_features, 128), nn.ReLU(inplace=True), nn.Dropout(0.5),
                         nn.Linear(128, num_classes))


def box_head(in_features: int) -> nn.Sequential:
    """Dense 32 ReLU, dense 32 ReLU, dense 4 linear."""
    return nn.Sequential(nn.Linear(in_features, 32), nn.ReLU(inplace=True), nn.Linear(32, 32),
                         nn.ReLU(inplace=True), nn.Linear(32, 4))


def stem(in_channels: int) -> list[nn.Module]:
    """Layers 1 and 2 of Table I: conv 64 7x7/2, max-pool, conv 192 3x3, max-pool (/8 in all)."""
    return [conv_relu(in_channels, 64, 7, 2), max_pool(2), conv_relu(64, 192, 3), max_pool(2)]


class GraspNet(nn.Module):
    """A backbone that ends in a flatten, followed by the classification and box heads.

    ``tasks`` names the heads that exist: a single-task model (Table VII) has one head and
    returns NaN for the other output, so that every model keeps the ``(logits, box)`` contract.
    """

    def __init__(self, backbone: nn.Sequential, num_classes: int, in_channels: int = 3,
                 input_size: Sequence[int] = (224, 224), tasks: Sequence[str] = TASKS):
        super().__init__()
        unknown = set(tasks) - set(TASKS)
        if unknown or not tasks:
            raise ValueError(f"tasks must be a non-empty subset of {TASKS}, got {list(tasks)}")
        self.num_classes = int(num_classes)
        self.in_channels = int(in_channels)
        self.input_size = (int(input_size[0]), int(input_size[1]))
        self.tasks = tuple(t for t in TASKS if t in tasks)
        self.backbone = backbone
        training = backbone.training  # probed in eval mode: BatchNorm's statistics untouched,
        backbone.eval()               # and a 1 x 1 last feature map is fine with one sample
        with torch.no_grad():
            features = backbone(torch.zeros(1, self.in_channels, *self.input_size)).shape[1]
        backbone.train(training)
        self.num_features = int(features)
        self.cls_head = classification_head(features, num_classes) if "cls" in self.tasks else None
        self.box_head = box_head(features) if "box" in self.tasks else None

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = self.backbone(x)
        b = x.shape[0]
        if self.cls_head is not None:
            logits = self.cls_head(features)
        else:
            logits = features.new_full((b, self.num_classes), float("nan"))
        box = self.box_head(features) if self.box_head is not None else features.new_full((b, 4), float("nan"))
        return logits, box


def csa_backbone(in_channels: int, n_modules: int = 2, with_stem: bool = True,
                 attention: type[nn.Module] | None = ChannelSharpeningAttention) -> nn.Sequential:
    """Stem, then ``n_modules`` adaptive inception modules each followed by its attention block
    (none when ``attention`` is None), max-pool 3x3/2 and flatten."""
    layers: list[nn.Module] = stem(in_channels) if with_stem else []
    channels = 192 if with_stem else in_channels
    for spec in (INCEPTION_1, INCEPTION_2)[:n_modules]:
        block = AdaptiveInception(channels, *spec)
        channels = block.out_channels
        layers.append(block)
        if attention is ChannelSharpeningAttention:
            layers.append(ChannelSharpeningAttention(channels))
        elif attention is not None:
            layers.append(attention())
    layers += [max_pool(2), nn.Flatten()]
    return nn.Sequential(*layers)


class CSAAIncepNet(GraspNet):
    """The full model of Table I (ablation M1): about 16.3 M parameters for 91 classes at 224 x 224."""

    def __init__(self, num_classes: int, in_channels: int = 3, input_size: Sequence[int] = (224, 224),
                 tasks: Sequence[str] = TASKS):
        super().__init__(csa_backbone(in_channels), num_classes, in_channels, input_size, tasks)
