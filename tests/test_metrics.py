"""The paper's metrics and the multi-task loss on hand-computed boxes and labels."""

from __future__ import annotations

import math

import pytest
import torch

from evgrasp.training import BoxMetrics, ClassMetrics, best_match, box_iou, box_loss, grasp_loss

NAN = float("nan")


def t(x):
    return torch.tensor(x, dtype=torch.float32)


def test_iou_of_known_rectangles():
    pred = t([[0, 0, 2, 2], [0, 0, 2, 2], [0, 0, 1, 1], [0, 0, 4, 4]])
    gt = t([[[1, 1, 3, 3]], [[0, 0, 2, 2]], [[2, 2, 3, 3]], [[1, 1, 2, 3]]])
    iou = box_iou(pred, gt)[:, 0]
    # 1/(4+4-1); identical; disjoint; gt inside pred: 2/16
    assert torch.allclose(iou, t([1 / 7, 1.0, 0.0, 2 / 16]))
    # touching edges have zero overlap; an inverted prediction has zero area
    assert box_iou(t([[0, 0, 1, 1]]), t([[[1, 0, 2, 1]]])).item() == 0.0
    assert box_iou(t([[2, 2, 0, 0]]), t([[[0, 0, 2, 2]]])).item() == 0.0


def test_best_match_with_one_and_three_boxes():
    pred = t([[0, 0, 2, 2]])
    one = t([[[1, 1, 3, 3]]])
    iou, box, valid = best_match(pred, one)
    assert math.isclose(iou.item(), 1 / 7, rel_tol=1e-6) and valid.item()
    three = t([[[5, 5, 6, 6], [0, 0, 2, 1], [1, 1, 3, 3]]])  # IoU 0, 1/2, 1/7
    iou, box, valid = best_match(pred, three)
    assert math.isclose(iou.item(), 0.5, rel_tol=1e-6)
    assert box.tolist() == [[0, 0, 2, 1]]
    # NaN padding is never chosen, even over a real box with IoU 0
    padded = t([[[NAN] * 4, [5, 5, 6, 6], [NAN] * 4]])
    iou, box, valid = best_match(pred, padded)
    assert iou.item() == 0.0 and box.tolist() == [[5, 5, 6, 6]] and valid.item()
    # ties go to the first box
    tie = t([[[0, 0, 2, 1], [0, 1, 2, 2]]])
    assert best_match(pred, tie)[1].tolist() == [[0, 0, 2, 1]]
    # a frame without boxes is invalid
    assert not best_match(pred, t([[[NAN] * 4]]))[2].item()


def test_jaccard_thresholds_at_the_boundary():
    m = BoxMetrics(thresholds=[0.25, 0.30, 0.35, 0.40])
    # IoU exactly 0.25 (area 1 inside area 4), exactly 0.5, and 0.0
    pred = t([[0, 0, 1, 1], [0, 0, 1, 1], [3, 3, 4, 4]])
    gt = t([[[0, 0, 2, 2]], [[0, 0, 1, 2]], [[0, 0, 1, 1]]])
    m.update(pred, gt)
    out = m.compute()
    assert math.isclose(out["jacc@0.25"].item(), 2 / 3, rel_tol=1e-6)  # >= is inclusive
    assert math.isclose(out["jacc@0.30"].item(), 1 / 3, rel_tol=1e-6)
    assert math.isclose(out["jacc@0.40"].item(), 1 / 3, rel_tol=1e-6)
    assert math.isclose(out["miou"].item(), 0.25, rel_tol=1e-6)
    assert math.isclose(out["le"].item(), 0.75, rel_tol=1e-6)


def test_box_metrics_accumulate_and_skip_frames_without_boxes():
    m = BoxMetrics(thresholds=[round(0.05 * i, 2) for i in range(1, 20)])  # a full curve
    m.update(t([[0, 0, 2, 2]]), t([[[0, 0, 2, 2]]]))
    m.update(t([[0, 0, 2, 2], [0, 0, 1, 1]]), t([[[1, 1, 3, 3]], [[NAN] * 4]]))
    out = m.compute()
    assert math.isclose(out["miou"].item(), (1 + 1 / 7) / 2, rel_tol=1e-6)
    assert len([k for k in out if k.startswith("jacc@")]) == 19
    assert out["jacc@0.10"].item() == 1.0 and out["jacc@0.15"].item() == 0.5


def test_macro_f1_with_a_missing_class():
    # 4 classes; class 3 never occurs in target or prediction -> left out of the macro average
    m = ClassMetrics(num_classes=4)
    target = torch.tensor([0, 0, 1, 1, 2, 2])
    pred = torch.tensor([0, 1, 1, 1, 2, 0])
    m.update(pred, target)
    out = m.compute()
    # per class: P = (1/2, 2/3, 1), R = (1/2, 1, 1/2), F1 = (1/2, 4/5, 2/3)
    assert math.isclose(out["acc"].item(), 4 / 6, rel_tol=1e-6)
    assert math.isclose(out["precision"].item(), (1 / 2 + 2 / 3 + 1) / 3, rel_tol=1e-6)
    assert math.isclose(out["recall"].item(), (1 / 2 + 1 + 1 / 2) / 3, rel_tol=1e-6)
    assert math.isclose(out["f1"].item(), (1 / 2 + 4 / 5 + 2 / 3) / 3, rel_tol=1e-6)


def test_class_predicted_but_never_true_counts_with_zero_recall():
    m = ClassMetrics(num_classes=3)
    m.update(torch.tensor([[0.1, 0.9, 0.0], [0.9, 0.1, 0.0]]), torch.tensor([0, 0]))  # logits
    out = m.compute()
    # class 0: P 1, R 1/2, F1 2/3; class 1: predicted once, never true: P 0, R 0, F1 0
    assert math.isclose(out["acc"].item(), 0.5, rel_tol=1e-6)
    assert math.isclose(out["precision"].item(), 0.5, rel_tol=1e-6)
    assert math.isclose(out["recall"].item(), 0.25, rel_tol=1e-6)
    assert math.isclose(out["f1"].item(), 1 / 3, rel_tol=1e-6)


def test_box_loss_uses_the_best_matching_box():
    pred = t([[0.0, 0.0, 0.5, 0.5]]).requires_grad_()
    gts = t([[[0.5, 0.5, 1.0, 1.0], [0.0, 0.0, 0.5, 0.4], [NAN] * 4]])
    loss = box_loss(pred, gts)
    assert math.isclose(loss.item(), 0.1 ** 2 / 4, rel_tol=1e-5)  # only y_max differs, by 0.1
    loss.backward()
    assert pred.grad is not None and pred.grad[0, 3].item() > 0
    # frames without any box are left out; none at all gives 0
    assert box_loss(pred, t([[[NAN] * 4]])).item() == 0.0


def test_grasp_loss_weights():
    logits = t([[2.0, 0.0]])
    pred, gt = t([[0, 0, 0.5, 0.5]]), t([[[0, 0, 0.5, 0.7]]])
    total, ce, mse = grasp_loss(logits, pred, torch.tensor([1]), gt, lambda_cls=2.0, lambda_box=0.5)
    expect_ce = -torch.log_softmax(logits, 1)[0, 1].item()
    assert math.isclose(ce.item(), expect_ce, rel_tol=1e-5)
    assert math.isclose(mse.item(), 0.04 / 4, rel_tol=1e-5)
    assert math.isclose(total.item(), 2.0 * expect_ce + 0.5 * 0.01, rel_tol=1e-5)
    only_box, ce0, _ = grasp_loss(logits * NAN, pred, torch.tensor([1]), gt, tasks=("box",))
    assert ce0.item() == 0.0 and math.isclose(only_box.item(), 0.5 * 0.01, rel_tol=1e-5)


@pytest.mark.parametrize("metric", [BoxMetrics(), ClassMetrics(3)])
def test_metrics_reset(metric):
    if isinstance(metric, BoxMetrics):
        metric.update(t([[0, 0, 1, 1]]), t([[[0, 0, 1, 1]]]))
    else:
        metric.update(torch.tensor([1]), torch.tensor([1]))
    metric.reset()
    assert all(v.sum().item() == 0 for v in metric.metric_state.values())
