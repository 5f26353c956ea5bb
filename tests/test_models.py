"""CSA-AIncepNet (seed 004, Table I), its blocks, the ablation variants and the registry."""

from __future__ import annotations

import pytest
import torch

from evgrasp.errors import EvgraspError
from evgrasp.models import (
    MODELS,
    AdaptiveInception,
    ChannelSharpeningAttention,
    CSAAIncepNet,
    SpatialAttention,
    build_model,
)
from evgrasp.models.baselines import BASELINES
from evgrasp.models.blocks import INCEPTION_1, INCEPTION_2


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_parameter_count_matches_table_1():
    """Table I says "Total Parameters 15.7M" for 91 classes at 224 x 224; the model has
    16,331,183, 631,183 (4.0 %) more.

    The two channel sharpening attention blocks are where the difference seems to come from:
    their 1x1 convolutions from 2C to C channels (weights and biases) hold 131,328 (C = 256) +
    461,280 (C = 480) = 592,608 parameters, and without them the model has 15,738,575, which
    is what "15.7M" rounds. Table I gives those convolutions as "Same as input" filters (so C,
    as built here); why the paper's total leaves them out is not said, so the count is pinned
    to this implementation of Table I's layers, not to the paper's figure.
    """
    model = CSAAIncepNet(91)
    assert n_params(model) == 16_331_183
    csa = [m for m in model.backbone if isinstance(m, ChannelSharpeningAttention)]
    assert [n_params(m) for m in csa] == [131_328, 461_280]
    assert round((n_params(model) - 131_328 - 461_280) / 1e6, 1) == 15.7
    # almost all of it in the two dense layers after the flatten (480 x 14 x 14 features)
    assert model.num_features == 480 * 14 * 14
    dense = model.cls_head[0].weight.numel() + model.box_head[0].weight.numel()
    assert dense / n_params(model) > 0.9


def test_full_model_output_shapes():
    model = CSAAIncepNet(91).eval()
    logits, box = model(torch.rand(2, 3, 224, 224))
    assert logits.shape == (2, 91) and box.shape == (2, 4)


@pytest.mark.parametrize("spec, out", [(INCEPTION_1, 256), (INCEPTION_2, 480)])
def test_adaptive_inception_shape(spec, out):
    block = AdaptiveInception(192, *spec)
    y = block(torch.rand(2, 192, 28, 28))
    assert block.out_channels == out
    assert y.shape == (2, out, 28, 28)  # "same" padding keeps the grid


def test_channel_sharpening_attention_reweights_channels():
    csa = ChannelSharpeningAttention(8)
    x = torch.rand(2, 8, 5, 7)
    y = csa(x)
    assert y.shape == x.shape
    # 1x1 conv from 2C (avg + max) to C channels
    assert csa.conv.in_channels == 16 and csa.conv.out_channels == 8
    # a per-channel gate in (0, 1): the ratio y/x is constant over each channel's pixels
    ratio = y / x
    assert torch.allclose(ratio, ratio[:, :, :1, :1].expand_as(ratio), atol=1e-5)
    assert bool(((ratio > 0) & (ratio < 1)).all())


def test_spatial_attention_is_a_per_pixel_gate():
    sa = SpatialAttention()
    x = torch.rand(1, 6, 9, 9) + 0.1
    ratio = sa(x) / x
    assert torch.allclose(ratio, ratio[:, :1].expand_as(ratio), atol=1e-5)


@pytest.mark.parametrize("size", [(64, 48), (64, 64), (224, 224)])
@pytest.mark.parametrize("name", sorted(set(MODELS) - set(BASELINES)))  # those: test_baselines
def test_every_variant_builds_and_runs(name, size):
    model = build_model(name, num_classes=5, in_channels=3, input_size=size)
    logits, box = model(torch.rand(2, 3, *size))
    assert logits.shape == (2, 5) and box.shape == (2, 4)
    # backward: every parameter of the heads that exist, and the backbone, get a finite gradient
    (torch.nan_to_num(logits).square().mean() + torch.nan_to_num(box).square().mean()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    if name == "csa_aincepnet_cls":
        assert model.tasks == ("cls",) and torch.isnan(box).all() and not torch.isnan(logits).any()
    elif name == "csa_aincepnet_box":
        assert model.tasks == ("box",) and torch.isnan(logits).all() and not torch.isnan(box).any()
    else:
        assert model.tasks == ("cls", "box") and torch.isfinite(logits).all() and torch.isfinite(box).all()


def test_variants_differ_as_table_2_says():
    m = {n: build_model(n, 10, input_size=(64, 64)) for n in ("m1", "m2", "m3", "m4", "m5")}
    kinds = {n: {type(x).__name__ for x in mod.backbone.modules()} for n, mod in m.items()}
    count = {n: sum(isinstance(x, AdaptiveInception) for x in mod.backbone.modules()) for n, mod in m.items()}
    assert count == {"m1": 2, "m2": 1, "m3": 2, "m4": 1, "m5": 0}
    assert "ChannelSharpeningAttention" in kinds["m1"] and "SpatialAttention" not in kinds["m1"]
    assert "SpatialAttention" in kinds["m3"] and "ChannelSharpeningAttention" not in kinds["m3"]
    assert not any(isinstance(x, torch.nn.Conv2d) and x.kernel_size == (7, 7) for x in m["m4"].backbone.modules())
    # the single-task models are M1's backbone with one head each (Table VII)
    cls, box = build_model("csa_aincepnet_cls", 10), build_model("csa_aincepnet_box", 10)
    assert cls.box_head is None and box.cls_head is None
    assert n_params(cls.backbone) == n_params(box.backbone) == n_params(CSAAIncepNet(10).backbone)


def test_registry_rejects_unknown_name_and_bad_sizes():
    with pytest.raises(EvgraspError, match="unknown model 'resnet'"):
        build_model("resnet", 3)
    with pytest.raises(EvgraspError, match="too small"):
        build_model("m1", 3, input_size=(4, 4))
