"""The paper's metrics and the multi-task loss on hand-computed boxes and labels."""

from __future__ import annotations

import math
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from evgrasp import geometry
from evgrasp.inference import predictor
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


# (a, b, IoU): the values both former implementations (training's torch box_iou and
# inference's NumPy box_iou) gave
IOU_CASES = {
    "no overlap": ([0, 0, 1, 1], [2, 2, 3, 3], 0.0),
    "touching edges": ([0, 0, 1, 1], [1, 0, 2, 1], 0.0),
    "identical": ([0, 0, 2, 2], [0, 0, 2, 2], 1.0),
    "partial": ([0, 0, 2, 2], [1, 1, 3, 3], 1 / 7),
    "contained": ([0, 0, 4, 4], [1, 1, 2, 3], 2 / 16),
    "contains": ([1, 1, 2, 3], [0, 0, 4, 4], 2 / 16),
    "half": ([0, 0, 2, 2], [0, 0, 2, 1], 0.5),
    "zero width inside": ([1, 0, 1, 2], [0, 0, 2, 2], 0.0),
    "zero-area twins": ([1, 1, 1, 1], [1, 1, 1, 1], 0.0),
    "inverted": ([2, 2, 0, 0], [0, 0, 2, 2], 0.0),
    "sensor pixels": ([10, 20, 110, 70], [60, 45, 160, 95], 1250 / 8750),
    "normalised": ([0.1, 0.2, 0.5, 0.6], [0.3, 0.4, 0.7, 0.8], 0.04 / 0.28),
}


@pytest.mark.parametrize("kind", ["numpy64", "numpy32", "torch32", "torch64"])
@pytest.mark.parametrize("case", list(IOU_CASES))
def test_one_iou_on_numpy_and_torch(case, kind):
    a, b, want = IOU_CASES[case]
    lib, bits = kind[:-2], kind[-2:]
    if lib == "numpy":
        a, b = np.array(a, f"float{bits}"), np.array(b, f"float{bits}")
    else:
        a, b = (torch.tensor(v, dtype=getattr(torch, f"float{bits}")) for v in (a, b))
    got = geometry.iou(a, b)
    assert type(got) is (torch.Tensor if lib == "torch" else np.ndarray) or np.isscalar(got)
    assert got.dtype == a.dtype
    assert float(got) == pytest.approx(want, rel=1e-6, abs=1e-7)
    assert float(geometry.iou(b, a)) == pytest.approx(want, rel=1e-6, abs=1e-7)  # symmetric
    # the two callers: training's (B, K) torch IoU and inference's best IoU of one box
    ta, tb = torch.as_tensor(np.asarray(a, np.float32)), torch.as_tensor(np.asarray(b, np.float32))
    assert box_iou(ta[None], tb[None, None]).item() == pytest.approx(want, rel=1e-6, abs=1e-7)
    tol = 1e-12 if kind == "numpy64" else 1e-6  # inference computes in float64
    assert predictor.box_iou(np.asarray(a), [np.asarray(b)]) == pytest.approx(want, rel=tol,
                                                                             abs=tol / 10)


def test_one_iou_broadcasts_and_keeps_gradients():
    a = np.array([[0, 0, 2, 2], [0, 0, 1, 1]], np.float64)
    b = np.array([[[1, 1, 3, 3]], [[0, 0, 1, 1]]], np.float64)
    np.testing.assert_allclose(geometry.iou(a[:, None], b), [[1 / 7], [1.0]])
    assert geometry.iou(a[0], [[5, 5, 6, 6], [0, 0, 2, 1]]).tolist() == [0.0, 0.5]  # lists too
    # a NaN coordinate gives 0 (the padding rule, NaN, is training's box_iou's)
    assert geometry.iou(a[0], [np.nan, 0, 1, 1]) == 0.0
    assert box_iou(torch.tensor([[np.nan, 0, 1, 1]]), torch.tensor([[[0.0, 0, 1, 1]]])).item() == 0.0
    # zero unions give a zero gradient, not NaN
    pred = torch.tensor([[0.0, 0.0, 0.5, 0.5], [1.0, 1.0, 1.0, 1.0]], requires_grad=True)
    geometry.iou(pred, torch.tensor([[0.0, 0.0, 0.5, 0.4], [1.0, 1.0, 1.0, 1.0]])).sum().backward()
    assert torch.isfinite(pred.grad).all() and pred.grad[1].abs().sum() == 0


def test_inference_iou_needs_no_torch():
    code = ("import sys; sys.modules['torch'] = None\n"
            "from evgrasp.inference.predictor import box_iou\n"
            "print(round(box_iou([0, 0, 2, 2], [[1, 1, 3, 3]]), 6))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == str(round(1 / 7, 6))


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


def reference_class_metrics(pred, target, num_classes: int) -> dict[str, float]:
    """The former confusion-matrix ClassMetrics, in float64: the oracle of the torchmetrics one."""
    keep = target >= 0
    cm = np.zeros((num_classes, num_classes))
    np.add.at(cm, (target[keep], pred[keep]), 1)
    tp, true_n, pred_n = cm.diagonal(), cm.sum(axis=1), cm.sum(axis=0)
    present = (true_n + pred_n) > 0
    precision = np.where(pred_n > 0, tp / np.maximum(pred_n, 1), 0.0)
    recall = np.where(true_n > 0, tp / np.maximum(true_n, 1), 0.0)
    denom = precision + recall
    f1 = np.where(denom > 0, 2 * precision * recall / np.maximum(denom, 1e-12), 0.0)
    k = max(present.sum(), 1)
    return {"acc": tp.sum() / max(cm.sum(), 1), "precision": precision[present].sum() / k,
            "recall": recall[present].sum() / k, "f1": f1[present].sum() / k}


@pytest.mark.parametrize("seed", range(6))
def test_class_metrics_equal_the_confusion_matrix_reference(seed):
    rng = np.random.default_rng(seed)
    num_classes = int(rng.integers(2, 12))
    used = rng.choice(num_classes, size=max(1, num_classes // 2), replace=False)  # others absent
    m = ClassMetrics(num_classes)
    preds, targets = [], []
    for _ in range(int(rng.integers(1, 5))):
        n = int(rng.integers(0, 40))  # empty batches too
        target = rng.choice(np.r_[used, -1, -3], n)  # negative ids: skipped
        pred = np.where(rng.random(n) < 0.6, target, rng.choice(used, n)).clip(0)
        logits = torch.randn(n, num_classes)
        logits[torch.arange(n), torch.as_tensor(pred)] += 100.0
        m.update(logits if seed % 2 else torch.as_tensor(pred), torch.as_tensor(target))
        preds.append(pred)
        targets.append(target)
    want = reference_class_metrics(np.concatenate(preds).astype(int),
                                   np.concatenate(targets).astype(int), num_classes)
    out = m.compute()
    assert list(out) == ["acc", "precision", "recall", "f1"]
    for key, value in want.items():
        assert out[key].dtype == torch.float32
        assert out[key].item() == pytest.approx(value, rel=1e-6, abs=1e-7), key


def test_class_true_but_never_predicted_has_zero_precision_and_ignored_ids_are_skipped():
    m = ClassMetrics(num_classes=3)
    # class 2 is true once, never predicted; the -1 / -5 frames are not counted
    m.update(torch.tensor([0, 0, 1, 2, 0]), torch.tensor([0, 2, -1, -5, 0]))
    out = m.compute()
    # class 0: P 2/3, R 1, F1 4/5; class 2: P 0, R 0, F1 0; class 1 absent (only an ignored
    # frame predicted it)
    assert math.isclose(out["acc"].item(), 2 / 3, rel_tol=1e-6)
    assert math.isclose(out["precision"].item(), 1 / 3, rel_tol=1e-6)
    assert math.isclose(out["recall"].item(), 1 / 2, rel_tol=1e-6)
    assert math.isclose(out["f1"].item(), 2 / 5, rel_tol=1e-6)


def test_class_metrics_of_an_empty_epoch_are_zero():
    m = ClassMetrics(num_classes=3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = m.compute()  # never updated: torchmetrics' one warning, values 0
    assert len(caught) == 1 and "before the ``update``" in str(caught[0].message)
    assert {k: v.item() for k, v in out.items()} == {"acc": 0, "precision": 0, "recall": 0, "f1": 0}
    m.update(torch.zeros(0, 3), torch.zeros(0, dtype=torch.long))  # an empty batch
    m.update(torch.tensor([1, 2]), torch.tensor([-1, -1]))  # only unlabelled frames
    assert m.update_count == 2 and m.update_called
    assert all(v.item() == 0 for v in m.compute().values())


def test_class_metrics_forward_gives_the_batch_and_accumulates():
    m = ClassMetrics(num_classes=2)
    batch = m(torch.tensor([0, 1]), torch.tensor([0, 0]))
    assert list(batch) == ["acc", "precision", "recall", "f1"] and batch["acc"].item() == 0.5
    assert m(torch.tensor([1]), torch.tensor([1]))["acc"].item() == 1.0
    m.update(torch.tensor([1]), torch.tensor([1]))
    assert m.update_count == 3
    out = m.compute()
    assert math.isclose(out["acc"].item(), 3 / 4, rel_tol=1e-6)
    assert math.isclose(out["precision"].item(), (1 + 2 / 3) / 2, rel_tol=1e-6)
    m.reset()
    assert m.update_count == 0 and not m.update_called
    assert m.state_dict() == {}  # nothing in checkpoints, as before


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
