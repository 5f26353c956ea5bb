"""The baselines of seed 004's Tables VIII and IX: ConvNeXt, DarkNet, DenseNet and VGG16.

Each is a standard backbone from `timm <https://github.com/huggingface/pytorch-image-models>`_
(built with ``pretrained=False``: nothing is downloaded, weights start random as every model
of the registry does), followed by global average pooling and the classification and box heads
of CSA-AIncepNet (Table I: dense 128 / dropout / classes and dense 32 / 32 / 4). The pooled
backbone is the ``backbone`` of :class:`~evgrasp.models.csa_aincepnet.GraspNet`: the shared
layers that ``fit --stage transfer`` freezes.

The paper names the families only; the variant (and, where needed, the truncation point) of
each is the one whose total parameter count, for 91 classes at 224 x 224 (the convention of
Table I's count), is within 10 % of Table IX's:

==========  ========================================================  ==========  ========
registry    timm model                                                 ours        Table IX
==========  ========================================================  ==========  ========
convnext    ``convnext_nano`` without its classifier                  15.07 M     14.2 M
darknet     ``darknet53`` up to stage 4 (512 channels, stride 16)     14.98 M     16.4 M
densenet    ``densenet201`` up to dense layer 22 of its 4th block     15.72 M     15.9 M
vgg16       ``vgg16``'s 13 convolutions (no 4096-wide classifier)      14.81 M     13.5 M
==========  ========================================================  ==========  ========

Why these: ConvNeXt-Nano is the smallest ConvNeXt over 10 M (Pico: 8.6 M, Tiny: 28.6 M);
DarkNet-53 ends in four 1024-channel blocks of 21 M parameters, and the full network (40.8 M)
and the DarkNet-21/-17 variants (20.0 / 13.5 M) miss the count, while DarkNet-53 without its
last stage (YOLOv3's stride-16 output) meets it; DenseNet-169 (12.8 M) and -201 (18.4 M) both
miss, and DenseNet-201 ending after 22 of the 32 layers of its last dense block (timm's
``block_config=(6, 12, 48, 22)``) meets it; VGG16's classifier is a 7 x 7 x 512 -> 4096 dense
layer (102 M parameters in timm's convolutional form) that no 13.5 M count can hold, so its
13 convolutions feed the heads (the usual "VGG16 backbone"). Counts are pinned in the tests.

timm needs torchvision, whose builds import only beside the PyTorch they were built with:
``pip install 'evgrasp[baselines]'`` next to a matching pair (docs/models.md#baselines).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import torch
from torch import nn

from evgrasp.errors import EvgraspError


@dataclass(frozen=True)
class TimmBackbone:
    """A timm model as a feature extractor: ``timm_name`` with constructor ``options``; with
    ``stage`` set, cut after that feature stage (timm's ``features_only`` ``out_indices``),
    else the whole network without its classifier. ``stride`` is its total downsampling."""

    timm_name: str
    stride: int
    stage: int | None = None
    options: dict[str, Any] = field(default_factory=dict)

    def build(self, in_channels: int) -> nn.Module:
        timm = import_timm()
        kwargs = dict(self.options, pretrained=False, in_chans=in_channels)
        if self.stage is None:
            return timm.create_model(self.timm_name, num_classes=0, global_pool="avg", **kwargs)
        return LastFeatures(timm.create_model(self.timm_name, features_only=True,
                                              out_indices=(self.stage,), **kwargs))


class LastFeatures(nn.Module):
    """A timm ``features_only`` model's last feature map, average-pooled: (B, C)."""

    def __init__(self, features: nn.Module):
        super().__init__()
        self.features = features

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)[-1].mean(dim=(2, 3))


BASELINES: dict[str, TimmBackbone] = {
    "convnext": TimmBackbone("convnext_nano", stride=32),
    "darknet": TimmBackbone("darknet53", stride=16, stage=4),
    "densenet": TimmBackbone("densenet201", stride=32, options={"block_config": (6, 12, 48, 22)}),
    "vgg16": TimmBackbone("vgg16", stride=16, stage=4),
}


@cache
def import_timm():
    """timm, or an :class:`EvgraspError` saying how to get it (and a torchvision that loads)."""
    try:
        import timm
    except Exception as exc:  # ImportError, or torchvision's operators missing for this torch
        raise EvgraspError(
            f"the baseline networks need timm and a torchvision built for this PyTorch "
            f"({torch.__version__}): pip install 'evgrasp[baselines]' beside a matching "
            f"torch/torchvision pair, or `make setup-baselines` (docs/models.md#baselines); "
            f"importing timm failed: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
        ) from None
    return timm


def available() -> bool:
    """Whether the baselines can be built here (timm imports)."""
    try:
        import_timm()
    except EvgraspError:
        return False
    return True


def baseline(name: str):
    """The registry factory of baseline ``name``: ``(num_classes, in_channels, input_size)``."""
    spec = BASELINES[name]

    def build(num_classes: int, in_channels: int = 3,
              input_size: Sequence[int] = (224, 224)):
        from evgrasp.models.csa_aincepnet import GraspNet

        h, w = (int(v) for v in input_size)
        if min(h, w) < spec.stride:
            raise EvgraspError(f"model {name!r} ({spec.timm_name}) downsamples by {spec.stride}: "
                               f"input size {h}x{w} is too small (at least "
                               f"{spec.stride}x{spec.stride})")
        return GraspNet(spec.build(in_channels), num_classes, in_channels, (h, w))

    build.__doc__ = f"{name}: timm's {spec.timm_name} with CSA-AIncepNet's heads (Table IX)."
    return build
