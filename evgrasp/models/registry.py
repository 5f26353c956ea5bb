"""Model registry: a config names a model, :func:`build_model` builds it.

The baselines (``convnext``, ``darknet``, ``densenet``, ``vgg16``) need timm; without it their
names stay registered and building one is a one-line error saying how to install it."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from evgrasp.errors import EvgraspError
from evgrasp.models import variants
from evgrasp.models.baselines import BASELINES, baseline
from evgrasp.models.csa_aincepnet import GraspNet

#: registry name -> factory ``(num_classes, in_channels, input_size) -> GraspNet``
MODELS: dict[str, Callable[..., GraspNet]] = {
    "csa_aincepnet": variants.m1,
    "m1": variants.m1,
    "m2": variants.m2,
    "m3": variants.m3,
    "m4": variants.m4,
    "m5": variants.m5,
    "csa_aincepnet_cls": variants.single_task("cls"),
    "csa_aincepnet_box": variants.single_task("box"),
    **{name: baseline(name) for name in BASELINES},
}


def build_model(name: str, num_classes: int, in_channels: int = 3,
                input_size: Sequence[int] = (224, 224)) -> GraspNet:
    """Build the registered model ``name``; an unknown name is an :class:`EvgraspError`."""
    if name not in MODELS:
        raise EvgraspError(f"unknown model {name!r} (choose from {', '.join(MODELS)})")
    if int(num_classes) < 1:
        raise EvgraspError(f"model {name!r} needs at least one class, got {num_classes}")
    h, w = (int(v) for v in input_size)
    if min(h, w) < 8:
        raise EvgraspError(f"input size {h}x{w} is too small (at least 8x8)")
    return MODELS[name](int(num_classes), int(in_channels), (h, w))
