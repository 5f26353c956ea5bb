"""The demo's report: Table VIII layout, learning curves and a grid of test predictions (Fig. 6)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from evgrasp.utils import atomic_output  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TABLE_KEYS = ["acc", "precision", "recall", "f1", "miou", "le",
              "jacc@0.25", "jacc@0.30", "jacc@0.35", "jacc@0.40"]
TABLE_HEAD = ["Accuracy", "Precision", "Recall", "F1-Score", "Mean IoU", "LE",
              "25%", "30%", "35%", "40%"]
#: seed 004, Table VIII (E-Grasp) and Table IX (Neuro-Grasp with transfer), for reference
PAPER_ROWS = {
    "CSA-AIncepNet on E-Grasp (paper, Table VIII)":
        [0.9947, 0.995, 0.9948, 0.9947, 0.937, 0.0629, 0.9996, 0.9991, 0.9988, 0.9978],
    "CSA-AIncepNet on Neuro-Grasp with transfer (paper, Table IX)":
        [0.9858, 0.9855, 0.9857, 0.9855, 0.4897, 0.5103, 0.5644, 0.4956, 0.4123, 0.3705],
}


def _metric(metrics: dict, key: str, prefix: str = "test/") -> float:
    value = metrics.get(f"{prefix}{key}")
    return math.nan if value is None else float(value)


def table(rows: dict[str, tuple[dict, str]]) -> str:
    """Markdown table of test metrics per row (name -> (metrics, key prefix)), in the layout of
    seed 004's Table VIII, the paper's rows below."""
    lines = ["| Model | " + " | ".join(TABLE_HEAD) + " |", "|---" * (len(TABLE_HEAD) + 1) + "|"]
    for name, (metrics, prefix) in rows.items():
        vals = [_metric(metrics, k, prefix) for k in TABLE_KEYS]
        lines.append(f"| {name} | " + " | ".join(f"{v:.4f}" for v in vals) + " |")
    for name, vals in PAPER_ROWS.items():
        lines.append(f"| {name} | " + " | ".join(f"{v:.4f}" for v in vals) + " |")
    return "\n".join(lines)


def read_curves(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Per-epoch values of every logged column of the CSV logs ``run_dir/version_*`` (a resumed
    run continues in a new version; later versions win)."""
    curves: dict[str, dict[int, float]] = {}
    for path in sorted(run_dir.glob("version_*/metrics.csv"), key=lambda p: p.stat().st_mtime):
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                if not row.get("epoch"):
                    continue
                epoch = int(float(row["epoch"]))
                for key, val in row.items():
                    if key in ("epoch", "step") or val in ("", None):
                        continue
                    if key.endswith("_step"):
                        continue
                    curves.setdefault(key.removesuffix("_epoch"), {})[epoch] = float(val)
    return {k: sorted(v.items()) for k, v in curves.items()}


def plot_curves(run_dir: Path, out: Path, title: str = "") -> Path:
    """Loss and accuracy/IoU per epoch for train and val."""
    curves = read_curves(run_dir)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for key, style in (("train/loss", "-"), ("val/loss", "--")):
        if key in curves:
            e, v = zip(*curves[key], strict=True)
            axes[0].plot(np.array(e) + 1, v, style, label=key)
    for key, style in (("train/acc", "-"), ("val/acc", "--"), ("train/miou", "-"), ("val/miou", "--")):
        if key in curves:
            e, v = zip(*curves[key], strict=True)
            axes[1].plot(np.array(e) + 1, v, style, label=key)
    axes[0].set(xlabel="epoch", ylabel="loss", title="loss")
    axes[1].set(xlabel="epoch", ylabel="value", title="accuracy and mean IoU", ylim=(0, 1.02))
    for ax in axes:
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # no curves when the run wrote no CSV log
            ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def plot_predictions(frames: Path, ckpt: Path, out: Path, n: int = 16) -> Path:
    """A grid of test frames with true vs predicted class and box (like seed 004, Fig. 6)."""
    from evgrasp.data import GraspDataModule
    from evgrasp.training import GraspModule

    module = GraspModule.load_from_checkpoint(str(ckpt), map_location="cpu").eval()
    hp = module.hparams
    import yaml  # the demo's split, as configs/demo.yaml (stacked on egrasp.yaml) sets it

    data = {**yaml.safe_load((ROOT / "configs" / "egrasp.yaml").read_text())["data"],
            **yaml.safe_load((ROOT / "configs" / "demo.yaml").read_text())["data"]}
    keys = ("split", "val_fraction", "test_fraction", "seed", "holdout_fraction")
    dm = GraspDataModule([str(frames)], input_size=tuple(hp.input_size), num_workers=0,
                         **{k: data[k] for k in keys if k in data})
    test = dm.dataset("test")
    idx = np.linspace(0, len(test) - 1, min(n, len(test))).astype(int)
    items = [test[int(i)] for i in idx]
    with torch.no_grad():
        logits, box = module(torch.stack([it["image"] for it in items]))
    pred, prob = logits.argmax(1), logits.softmax(1).amax(1)
    cols = 4
    rows = math.ceil(len(items) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 3.0 * rows))
    h, w = hp.input_size
    names = hp.class_names
    for ax, it, p, pr, b in zip(np.atleast_1d(axes).ravel(), items, pred, prob, box, strict=False):
        img = it["image"].numpy().transpose(1, 2, 0)
        ax.imshow(img if img.shape[2] == 3 else img[:, :, 0], cmap="gray")
        gt = it["boxes"][0].numpy()
        for bb, color in ((gt, "lime"), (b.numpy(), "red")):
            x0, y0, x1, y1 = bb * np.array([w, h, w, h])
            ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color=color, lw=1.5))
        t = names[int(it["class_id"])]
        ok = "ok" if int(p) == int(it["class_id"]) else "WRONG"
        ax.set_title(f"true {t}\npred {names[int(p)]} ({float(pr):.2f}) {ok}", fontsize=7)
        ax.axis("off")
    for ax in np.atleast_1d(axes).ravel()[len(items):]:
        ax.axis("off")
    fig.suptitle("test frames: true box green, predicted box red (RGB = frequency, SAE, LIF)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def run_facts(ckpt: Path) -> dict:
    """How the model was trained: precision (and why), epochs done and planned, the CPU."""
    from evgrasp.hardware import machine_line

    state = torch.load(str(ckpt), map_location="cpu", weights_only=False)
    hp = state.get("hyper_parameters", {})
    plan = next((v["plan"] for v in state.get("callbacks", {}).values()
                 if isinstance(v, dict) and v.get("plan")), None)
    return {"machine": machine_line(), "precision": hp.get("precision"),
            "precision_reason": hp.get("precision_reason"),
            "epochs_done": int(state.get("epoch", -1)) + 1, "plan": plan}


def _plan_text(facts: dict) -> str:
    plan = facts["plan"]
    done = facts["epochs_done"]
    if not plan:
        return f"{done} epochs (the time budget had no plan to make)"
    if plan["configured_epochs"] is not None and plan["epochs"] < plan["configured_epochs"]:
        return (f"{done} epochs: an epoch took {plan['epoch_s']:.1f} s here, so the "
                f"{plan['budget_min']:g}-minute budget held {plan['epochs']} of the configured "
                f"{plan['configured_epochs']}, and the cosine schedule was fitted to them "
                "(a faster machine trains more epochs; see BENCHMARKS.md)")
    return f"{done} epochs: all configured epochs fitted into the {plan['budget_min']:g}-minute budget"


def write_report(out: Path, frames: Path, ckpt: Path, metrics: dict, wall_s: float,
                 transfer_metrics: dict | None = None) -> Path:
    """Write ``out/report.md`` with the metrics tables and the two plots; returns its path."""
    curves = plot_curves(out, out / "curves.png", "CSA-AIncepNet on synthetic egrasp")
    grid = plot_predictions(frames, ckpt, out / "predictions.png")
    facts = run_facts(ckpt)
    rows = {"CSA-AIncepNet, synthetic egrasp: recordings never seen (recording-wise)":
            (metrics, "recording/test/"),
            "CSA-AIncepNet, synthetic egrasp: frames held out of the training recordings "
            "(image-wise, the paper's protocol)": (metrics, "test/")}
    if "other_seed/test/acc" in metrics:
        rows["CSA-AIncepNet, synthetic egrasp: new recordings made with another seed "
             "(same classes)"] = (metrics, "other_seed/test/")
    if transfer_metrics:
        rows["CSA-AIncepNet, synthetic neuro with transfer (image-wise)"] = (transfer_metrics,
                                                                             "test/")
    n_rec = metrics.get("recording/n_test_frames", "?")
    n_img = metrics.get("n_test_frames", "?")
    acc, miou = _metric(metrics, "acc", "recording/test/"), _metric(metrics, "miou", "recording/test/")
    text = f"""# evgrasp demo report

Synthetic DAVIS346 `egrasp` recordings -> frequency/SAE/LIF frames (20 ms) -> CSA-AIncepNet
(`configs/egrasp.yaml` + `configs/demo.yaml`), trained on a recording-wise split: whole
recordings of every class are kept out of training for validation and test.

**On recordings it never saw: accuracy {acc:.3f}, mean IoU {miou:.3f}** ({n_rec} frames). This is
the figure to expect on a new recording. The paper's protocol (random frames, neighbours of
training frames, here {n_img} frames held out of the training recordings) gives the second row.

| run | |
|---|---|
| machine | {facts['machine'].removeprefix('Machine: ')} |
| precision | {facts['precision']} ({facts['precision_reason']}) |
| training | {_plan_text(facts)} |
| wall time of the whole demo | {wall_s / 60:.1f} min |

Checkpoint: `{ckpt}`. Frames: `{frames}`.

## Test metrics (layout of seed 004, Table VIII)

{table(rows)}

The paper's rows are its figures on the real datasets (image-wise), for orientation only: the
data differ.

## Learning curves

![curves]({curves.name})

## Test predictions (recordings never seen)

![predictions]({grid.name})
"""
    report = out / "report.md"
    with atomic_output(report, force=True) as tmp:
        tmp.write_text(text)
    return report
