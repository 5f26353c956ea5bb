"""The baseline networks of Tables VIII/IX (timm backbones with CSA-AIncepNet's heads).

They need timm, which needs a torchvision built for the installed torch: `make test` runs this
file a second time in the environment of `make setup-baselines`, where they are built, trained
and transferred; in the main environment (no timm) only the refusal is tested.
"""

from __future__ import annotations

import json

import pytest
import torch
from conftest import assert_clean_error, run_cli

from evgrasp.errors import EvgraspError
from evgrasp.experiments import build_plan, paper
from evgrasp.models import baselines
from evgrasp.models.registry import MODELS, build_model

NAMES = sorted(baselines.BASELINES)
needs_timm = pytest.mark.skipif(not baselines.available(),
                                reason="timm (and a torchvision for this torch) not installed: "
                                       "run in the environment of `make setup-baselines`")
without_timm = pytest.mark.skipif(baselines.available(), reason="timm is installed here")


def n_params(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_the_baselines_are_registered_and_in_the_experiment():
    assert set(NAMES) == {"convnext", "darknet", "densenet", "vgg16"} <= set(MODELS)
    plan = build_plan("baselines", "smoke")
    fits = {(s.row["model"], s.row["setting"]) for s in plan.steps if s.kind == "fit"}
    assert fits == {(m, st) for m in (*NAMES, "m1") for st in ("egrasp", "neuro_transfer")}
    transfer = [s for s in plan.steps if s.kind == "fit" and s.row["setting"] == "neuro_transfer"]
    assert all("--stage" in s.argv and f"runs/{s.row['model']}/egrasp/seed0/fit" in s.needs
               for s in transfer)


@without_timm
@pytest.mark.parametrize("name", NAMES)
def test_without_timm_building_one_is_a_clear_error(name):
    with pytest.raises(EvgraspError, match=r"need timm .*make setup-baselines"):
        build_model(name, 5, 3, (64, 64))


@without_timm
def test_without_timm_the_experiment_is_refused_before_it_starts(tmp_path):
    out = tmp_path / "exp"
    result = run_cli("experiment", "baselines", "--scale", "smoke", "--out", str(out))
    assert_clean_error(result, "need timm")
    assert not out.exists()


@needs_timm
@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize(("size", "channels"), [((64, 64), 3), ((224, 224), 3), ((64, 48), 1)])
def test_each_baseline_builds_and_runs_forward_and_backward(name, size, channels):
    model = build_model(name, 5, channels, size)
    logits, box = model(torch.rand(2, channels, *size))
    assert logits.shape == (2, 5) and box.shape == (2, 4)
    assert torch.isfinite(logits).all() and torch.isfinite(box).all()
    (logits.square().mean() + box.square().mean()).backward()
    grads = [p.grad for p in model.backbone.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


@needs_timm
@pytest.mark.parametrize("name", NAMES)
def test_parameter_count_within_ten_percent_of_table_ix(name):
    """For 91 classes at 224 x 224, the convention of Table I's count."""
    model = build_model(name, 91, 3, (224, 224))
    ours, theirs = n_params(model) / 1e6, paper.TABLE_IX[name]["params_m"]
    assert abs(ours - theirs) / theirs <= 0.10, (name, ours, theirs)
    # the counts the docstring's table gives (a change of timm's definitions shows here)
    assert round(ours, 2) == {"convnext": 15.07, "darknet": 14.98, "densenet": 15.72,
                              "vgg16": 14.81}[name]


@needs_timm
@pytest.mark.parametrize("name", NAMES)
def test_the_backbone_is_the_shared_part_and_heads_are_table_one(name):
    model = build_model(name, 7, 3, (64, 64))
    assert [m.out_features for m in model.cls_head if isinstance(m, torch.nn.Linear)] == [128, 7]
    assert [m.out_features for m in model.box_head if isinstance(m, torch.nn.Linear)] == [32, 32, 4]
    assert n_params(model) == (n_params(model.backbone) + n_params(model.cls_head)
                               + n_params(model.box_head))
    # nothing was downloaded: two builds with the same seed are the same random network
    torch.manual_seed(0)
    a = build_model(name, 7, 3, (64, 64)).state_dict()
    torch.manual_seed(0)
    b = build_model(name, 7, 3, (64, 64)).state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


@needs_timm
@pytest.mark.parametrize("name", NAMES)
def test_an_input_smaller_than_the_stride_is_a_clear_error(name):
    stride = baselines.BASELINES[name].stride
    with pytest.raises(EvgraspError, match=f"at least {stride}x{stride}"):
        build_model(name, 3, 3, (stride - 1, 64))


@needs_timm
@pytest.mark.slow
def test_the_baselines_experiment_at_smoke_scale_through_the_cli(tmp_path):
    """The whole Tables VIII/IX plan, real runs: every baseline fitted on E-Grasp, transferred
    to Neuro-Grasp (backbone frozen) and tested under both protocols; the report has both
    tables with the paper's figures."""
    out = tmp_path / "exp"
    result = run_cli("experiment", "baselines", "--scale", "smoke", "--out", str(out),
                     "--quiet", timeout=1800)
    assert result.returncode == 0, result.stderr[-3000:]
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 1 + 5 * 2 * 2  # 5 models x 2 settings x 2 protocols
    report = (out / "report.md").read_text()
    assert "Table VIII (E-Grasp)" in report and "Table IX" in report
    assert "| VGG16 |" in report and "(0.9813)" in report  # the paper's VGG16 accuracy beside
    for model in NAMES:
        metrics = json.loads((out / f"runs/{model}/neuro_transfer/seed0/test_recording.json")
                             .read_text())
        assert 0.0 <= metrics["test/acc"] <= 1.0
        hp = (out / f"runs/{model}/neuro_transfer/seed0/logs/version_0/hparams.yaml").read_text()
        assert model in hp


@needs_timm
def test_building_leaves_batchnorm_untouched_and_takes_the_smallest_input():
    """The heads' input size is probed in eval mode: no running statistic moves, and an input
    of exactly the stride (a 1 x 1 last feature map) builds."""
    model = build_model("densenet", 3, 3, (32, 32))
    norms = [m for m in model.backbone.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert norms and all(int(m.num_batches_tracked) == 0 for m in norms)
    assert all(torch.all(m.running_mean == 0) for m in norms)
    assert model.training
