"""An experiment's results: ``results.csv`` (one row per test), ``report.md`` (the paper's
table layouts, our numbers with the paper's beside them, both protocols) and, for repeats,
Fig. 5's best / worst / mean curves.

Statistics: with several seeds a cell is ``mean ± std`` over the seeds; the report lists, per
table, whether the best row's lead over each other row is larger than the seed-to-seed spread
(the difference of the means exceeds the sum of the two standard deviations). With one seed
the spread is unknown and the report says so.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from evgrasp.experiments import paper
from evgrasp.experiments.plan import BASELINE_MODELS, PROTOCOLS, Plan
from evgrasp.utils import atomic_output

#: the metric columns of results.csv first (any other test metric follows)
METRICS = ("test/acc", "test/precision", "test/recall", "test/f1", "test/miou")
PROTOCOL_TITLES = {"image": "image-wise (the paper's protocol: test frames held out of the "
                            "training recordings)",
                   "recording": "recording-wise (recordings the model never saw)"}
SETTING_TITLES = {"egrasp": "E-Grasp", "neuro": "Neuro-Grasp (No Transfer Learning)",
                  "neuro_transfer": "Neuro-Grasp (Transfer Learning)"}


def collect(plan: Plan, folder: Path) -> list[dict[str, Any]]:
    """One dict per finished test step: its row labels, the parameter count and every metric."""
    rows, params = [], {}  # a run's checkpoint is read once for its tests
    for step in plan.steps:
        path = folder / step.output
        if step.kind != "test" or not path.is_file():
            continue
        metrics = json.loads(path.read_text())
        row = dict(step.row)
        if step.run not in params:
            params[step.run] = parameter_count(folder / (step.run or "") / "checkpoints"
                                               / "best.ckpt")
        row["parameters"] = params[step.run]
        row.update({k: v for k, v in metrics.items() if k.startswith("test/")})
        rows.append(row)
    return rows


def parameter_count(ckpt: Path) -> int | None:
    """Trainable parameters of the network in ``ckpt`` (its state dict less BatchNorm's
    buffers: running statistics and batch counters)."""
    if not ckpt.is_file():
        return None
    from evgrasp.checkpoint_io import load_weights_only

    state = load_weights_only(ckpt).get("state_dict", {})
    buffers = ("running_mean", "running_var", "num_batches_tracked")
    return int(sum(v.numel() for k, v in state.items() if not k.endswith(buffers)))


def write_results_csv(rows: list[dict[str, Any]], path: Path) -> Path:
    labels = [k for k in ("model", "loss", "setting", "protocol", "seed")
              if any(k in r for r in rows)]
    metrics = [m for m in METRICS if any(m in r for r in rows)]
    metrics += sorted({k for r in rows for k in r if k.startswith("test/")} - set(metrics))
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow([*labels, "parameters", *metrics])
    for r in rows:
        w.writerow([r.get(k, "") for k in labels] + [r.get("parameters") or ""]
                   + [_fmt_raw(r.get(m)) for m in metrics])
    with atomic_output(path, force=True) as tmp:
        tmp.write_text(out.getvalue())
    return path


def _fmt_raw(v: Any) -> str:
    return "" if v is None else f"{float(v):.6g}"


# statistics -------------------------------------------------------------------------------

def summarise(values: Sequence[float]) -> dict[str, float]:
    """mean, std (sample, 0 for one value), min, max and n of ``values``."""
    xs = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not xs:
        return {"n": 0}
    mean = sum(xs) / len(xs)
    std = math.sqrt(sum((x - mean) ** 2 for x in xs) / (len(xs) - 1)) if len(xs) > 1 else 0.0
    return {"n": len(xs), "mean": mean, "std": std, "min": min(xs), "max": max(xs)}


def cell(stats: dict[str, float], digits: int = 4) -> str:
    if not stats.get("n"):
        return "–"
    if stats["n"] == 1:
        return f"{stats['mean']:.{digits}f}"
    return f"{stats['mean']:.{digits}f} ± {stats['std']:.{digits}f}"


def beyond_spread(a: dict[str, float], b: dict[str, float]) -> bool | None:
    """Whether means ``a`` and ``b`` differ by more than the seed-to-seed spread (the sum of
    their standard deviations); None with fewer than two seeds on either side."""
    if a.get("n", 0) < 2 or b.get("n", 0) < 2:
        return None
    return abs(a["mean"] - b["mean"]) > a["std"] + b["std"]


def group(rows: list[dict[str, Any]], keys: Sequence[str]) -> dict[tuple, list[dict]]:
    out: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        out[tuple(r.get(k) for k in keys)].append(r)
    return out


def stats_of(rows: list[dict[str, Any]], metric: str) -> dict[str, float]:
    return summarise([r[metric] for r in rows if metric in r])


# tables -----------------------------------------------------------------------------------

def _paper(value: float | None) -> str:
    return "" if value is None else f" ({value:.4f})"


def _name(model: str) -> str:
    return {"m1": "M-1", "m2": "M-2", "m3": "M-3", "m4": "M-4", "m5": "M-5",
            "csa_aincepnet": "Proposed", "csa_aincepnet_cls": "Object Recognition",
            "csa_aincepnet_box": "Grasping Position", "convnext": "ConvNeXt",
            "darknet": "DarkNet", "densenet": "DenseNet", "vgg16": "VGG16"}.get(model, model)


def table_iii(rows: list[dict[str, Any]], protocol: str, models: Sequence[str],
              reference: dict = paper.TABLE_III) -> list[str]:
    """Table III's layout: Dataset | Model | Accuracy | Precision | Recall | F1 | Mean IoU."""
    cols = ("acc", "precision", "recall", "f1", "miou")
    lines = ["| Dataset | Model | Accuracy | Precision | Recall | F1-Score | Mean IoU |",
             "|---|---|---|---|---|---|---|"]
    by = group([r for r in rows if r.get("protocol") == protocol], ("setting", "model"))
    for setting, title in SETTING_TITLES.items():
        first = True
        for model in models:
            mine = by.get((setting, model))
            if not mine:
                continue
            ref = reference.get(setting, {}).get(model, {})
            cells = [cell(stats_of(mine, f"test/{c}")) + _paper(ref.get(c)) for c in cols]
            lines.append(f"| {title if first else ''} | {_name(model)} | " + " | ".join(cells)
                         + " |")
            first = False
    return lines


def table_loss(rows: list[dict[str, Any]], protocol: str, setting: str,
               reference: dict) -> list[str]:
    """Tables V/VI: Model | C-1 Acc | C-1 Mean IoU | ... | C-6 Mean IoU."""
    losses = sorted({r["loss"] for r in rows if "loss" in r})
    head = "| Model | " + " | ".join(f"{c.upper()[0]}-{c[1:]} Acc. | {c.upper()[0]}-{c[1:]} "
                                     "Mean IoU" for c in losses) + " |"
    lines = [head, "|---|" + "---|" * (2 * len(losses))]
    by = group([r for r in rows if r.get("protocol") == protocol and r.get("setting") == setting],
               ("model", "loss"))
    for model in sorted({r["model"] for r in rows}):
        cells = []
        for loss in losses:
            mine = by.get((model, loss), [])
            ref = reference.get(model, {}).get(loss, {})
            cells += [cell(stats_of(mine, "test/acc")) + _paper(ref.get("acc")),
                      cell(stats_of(mine, "test/miou")) + _paper(ref.get("miou"))]
        lines.append(f"| {_name(model)} | " + " | ".join(cells) + " |")
    return lines


def table_vii(rows: list[dict[str, Any]], protocol: str) -> list[str]:
    """Table VII: Dataset | Model | Accuracy | Mean IoU | Parameters."""
    lines = ["| Dataset | Model | Accuracy | Mean IoU | Parameters |", "|---|---|---|---|---|"]
    by = group([r for r in rows if r.get("protocol") == protocol], ("setting", "model"))
    for setting, title in SETTING_TITLES.items():
        first = True
        for model in ("csa_aincepnet", "csa_aincepnet_cls", "csa_aincepnet_box"):
            mine = by.get((setting, model))
            if not mine:
                continue
            ref = paper.TABLE_VII.get(setting, {}).get(model, {})
            params = mine[0].get("parameters")
            acc = "×" if model == "csa_aincepnet_box" else (
                cell(stats_of(mine, "test/acc")) + _paper(ref.get("acc")))
            iou = "×" if model == "csa_aincepnet_cls" else (
                cell(stats_of(mine, "test/miou")) + _paper(ref.get("miou")))
            p = f"{params / 1e6:.2f} M" if params else "–"
            p += f" ({ref['params_m']} M)" if "params_m" in ref else ""
            lines.append(f"| {title if first else ''} | {_name(model)} | {acc} | {iou} | {p} |")
            first = False
    return lines


def table_baselines(rows: list[dict[str, Any]], protocol: str, setting: str,
                    reference: dict) -> list[str]:
    """Tables VIII / IX: Model | Accuracy | Precision | Recall | F1 | Mean IoU | LE | Jaccard
    at 25-40 % | Parameters, for the runs of ``setting``."""
    cols = paper.BASELINE_COLUMNS
    lines = ["| Model | Accuracy | Precision | Recall | F1-Score | Mean IoU | LE | Jaccard 25% | "
             "30% | 35% | 40% | Parameters |", "|---|" + "---|" * (len(cols) + 1)]
    by = group([r for r in rows if r.get("protocol") == protocol
                and r.get("setting") == setting], ("model",))
    for model in BASELINE_MODELS:
        mine = by.get((model,))
        if not mine:
            continue
        ref = reference.get(model, {})
        cells = [cell(stats_of(mine, f"test/{c}")) + _paper(ref.get(c)) for c in cols]
        params = mine[0].get("parameters")
        p = f"{params / 1e6:.2f} M" if params else "–"
        p += f" ({ref['params_m']} M)" if "params_m" in ref else ""
        name = "CSA-AIncepNet (Proposed)" if model == "m1" else _name(model)
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {p} |")
    return lines

GRASP_KEYS = ("test/grasp_acc@0.25", "test/grasp_acc@0.30", "test/grasp_acc@0.35",
              "test/grasp_acc@0.40")


#: the papers' Cornell figure beside each grasp-nets table: the event frames' and the Cornell
#: image-wise tables show the image-wise one, the object-wise table the object-wise one
PAPER_CORNELL = {"recording": ("cornell_iw", "Cornell IW"), "image": ("cornell_iw", "Cornell IW"),
                 "object": ("cornell_ow", "Cornell OW")}
GRASP_NET_NAMES = {"grconvnet": "GR-ConvNet", "tdmagnet": "TDMAG-Net", "lgarnet2": "LGAR-Net2",
                   "odgnet": "ODGNet", "aagdn": "AAGDN"}


def table_grasp_nets(rows: list[dict[str, Any]], protocol: str = "recording",
                     latency: dict[str, dict[str, Any]] | None = None) -> list[str]:
    """Model | Parameters | rectangle-metric accuracy at IoU 0.25-0.40 (angle 30 degrees) |
    [CPU latency at the paper's input, from :func:`~evgrasp.experiments.latency.cached_latencies`]
    | the paper's Cornell figure (image-wise, or object-wise for ``protocol`` ``object``). A
    cell is the mean (± std) over the rows of a model: seeds, and folds on Cornell."""
    key, label = PAPER_CORNELL[protocol]
    ms = " CPU ms, batch 1 (input) |" if latency is not None else ""
    lines = ["| Model | Parameters | acc@0.25 | acc@0.30 | acc@0.35 | acc@0.40 |" + ms
             + f" paper: {label} @0.25 |", "|---|---|---|---|---|---|" + "---|" * (2 if ms else 1)]
    for (model,), mine in group(rows, ("model",)).items():
        ref = paper.GRASP_NETS.get(model, {})
        params = mine[0].get("parameters")
        cells = [cell(stats_of(mine, k)) for k in GRASP_KEYS]
        if latency is not None:
            t = latency.get(model)
            cells.append(f"{t['median_ms']:.0f} ({t['input']} x {t['input']})" if t else "–")
        published = f"{ref[key]:.3f}" if key in ref else "–"
        name = GRASP_NET_NAMES.get(model, model)
        lines.append(f"| {name} | {params:,} | " if params else f"| {name} | – | ")
        lines[-1] += " | ".join(cells) + f" | {published} |"
    return lines


ANGLES = (10, 15, 20, 25, 30)


def table_grasp_angles(rows: list[dict[str, Any]], iou: str = "0.25") -> list[str]:
    """Model | rectangle-metric accuracy at IoU ``iou`` with the angle limit 10-30 degrees (the
    papers' stricter tables)."""
    keys = [f"test/grasp_acc@{iou}" + ("" if a == 30 else f"/{a}deg") for a in ANGLES]
    lines = ["| Model | " + " | ".join(f"{a} deg" for a in ANGLES) + " |",
             "|---|" + "---|" * len(ANGLES)]
    for (model,), mine in group(rows, ("model",)).items():
        lines.append(f"| {GRASP_NET_NAMES.get(model, model)} | "
                     + " | ".join(cell(stats_of(mine, k)) for k in keys) + " |")
    return lines


def spread_notes(rows: list[dict[str, Any]], keys: Sequence[str], metric: str) -> list[str]:
    """Per group of ``keys``, whether the best row's lead is beyond the seed spread."""
    groups = {k: stats_of(v, metric) for k, v in group(rows, keys).items()}
    groups = {k: v for k, v in groups.items() if v.get("n")}
    if len(groups) < 2:
        return []
    best_key = max(groups, key=lambda k: groups[k]["mean"])
    best = groups[best_key]
    lines = []
    for k, s in sorted(groups.items(), key=lambda kv: -kv[1]["mean"]):
        if k == best_key:
            continue
        verdict = beyond_spread(best, s)
        said = ("beyond the seed spread" if verdict else "within the seed spread"
                if verdict is not None else "spread unknown with one seed")
        lines.append(f"- {' / '.join(map(str, best_key))} ahead of {' / '.join(map(str, k))} on "
                     f"{metric}: {best['mean'] - s['mean']:+.4f} ({said})")
    return lines


def cornell_sections(plan: Plan, rows: list[dict[str, Any]]) -> list[str]:
    """grasp-nets' Cornell tables: per protocol, the mean (± std) over the folds."""
    from evgrasp.experiments.plan import CORNELL_FOLDS

    lines: list[str] = []
    for protocol, title in (("image", "image-wise"), ("object", "object-wise")):
        mine = [r for r in rows if r.get("setting") == f"cornell_{protocol}"]
        if not mine:
            continue
        lines += [f"## Cornell, {title} ({CORNELL_FOLDS}-fold cross-validation)", "",
                  f"The RGB-D scenes of `{plan.cornell}`, each network with its own config "
                  f"for {plan.scale.cornell_epochs} epochs per fold, tested on the held-out "
                  "fold with its last epoch; a cell is the mean ± std over the folds. "
                  "A sample of a few scenes is a sanity check, not the papers' benchmark "
                  "(885 images).", "", *table_grasp_nets(mine, protocol), ""]
    return lines


def write_report(plan: Plan, folder: Path, seconds: dict[str, float] | None = None,
                 wall: float | None = None, jobs: int = 1) -> Path:
    """``results.csv``, ``report.md``, ``iou_thresholds.png`` (and the repeats' ``curves.png``)
    from the finished tests in ``folder``; ``seconds`` per step run this time, ``wall`` their
    wall time with ``jobs`` at once."""
    from evgrasp.hardware import machine_line

    rows = collect(plan, folder)
    write_results_csv(rows, folder / "results.csv")
    total = sum(1 for s in plan.steps if s.kind == "test")
    sc = plan.scale
    epochs = (f"{sc.grasp_epochs} epochs" if plan.experiment == "grasp-nets" else
              f"{sc.epochs} epochs ({sc.transfer_epochs} for transfer)")
    lines = [f"# Experiment {plan.experiment} ({plan.scale.name} scale)", "",
             f"{len(rows)} of {total} tests finished; seeds {', '.join(map(str, plan.seeds))}. "
             f"{machine_line()}.", "",
             f"Scale: {plan.scale.classes} source classes, {plan.scale.target_classes} target "
             f"classes, {plan.scale.recordings_per_class} recordings per class of "
             f"{plan.scale.seconds} s, input {plan.scale.input_size} x {plan.scale.input_size}, "
             f"{epochs}. ", ""]
    if plan.experiment == "grasp-nets":
        lines[-2] += ("Every network is trained with its own config on a recording-wise split "
                      "of the event frames (grasp pixels weighted 20 in the angle and width "
                      "losses, for all) and tested on the recordings it never saw. The papers' "
                      "figures are on Cornell RGB-D images: compare orderings, not values.")
    else:
        lines[-2] += ("Every model is trained on a recording-wise split with a share of each "
                      "training recording's frames held out, then tested under both protocols. "
                      "Our figures first, the paper's in brackets (seed 004, on the real "
                      "datasets at 224 x 224, 100 epochs: compare orderings, not values).")
    if seconds:
        took = f"{len(seconds)} steps run this time took {sum(seconds.values()) / 60:.1f} min"
        if wall is not None:
            took += f" of step time in {wall / 60:.1f} min wall, {jobs} at a time"
        lines += [took + ".", ""]
    protocols = ("recording",) if plan.experiment == "grasp-nets" else PROTOCOLS
    for protocol in protocols:
        lines += [f"## {PROTOCOL_TITLES[protocol]}", ""]
        mine = [r for r in rows if r.get("protocol") == protocol]
        if plan.experiment == "ablation":
            lines += ["Table III.", "", *table_iii(rows, protocol, ("m1", "m2", "m3", "m4",
                                                                     "m5")), ""]
            for setting, title in SETTING_TITLES.items():
                notes = spread_notes([r for r in mine if r["setting"] == setting], ("model",),
                                     "test/acc")
                lines += [f"{title}:", "", *notes, ""] if notes else []
        elif plan.experiment == "loss-weights":
            lines += ["Table V (E-Grasp).", "", *table_loss(rows, protocol, "egrasp",
                                                             paper.TABLE_V), "",
                      "Table VI (Neuro-Grasp after transfer).", "",
                      *table_loss(rows, protocol, "neuro_transfer", paper.TABLE_VI), ""]
            for model in sorted({r["model"] for r in mine}):
                notes = spread_notes([r for r in mine if r["model"] == model
                                      and r["setting"] == "egrasp"], ("model", "loss"),
                                     "test/miou")
                lines += [f"{_name(model)} on E-Grasp:", "", *notes, ""] if notes else []
        elif plan.experiment == "baselines":
            lines += ["Table VIII (E-Grasp).", "",
                      *table_baselines(rows, protocol, "egrasp", paper.TABLE_VIII), "",
                      "Table IX (Neuro-Grasp with transfer learning).", "",
                      *table_baselines(rows, protocol, "neuro_transfer", paper.TABLE_IX), ""]
            for setting in ("egrasp", "neuro_transfer"):
                notes = spread_notes([r for r in mine if r["setting"] == setting], ("model",),
                                     "test/acc")
                lines += [f"{SETTING_TITLES[setting]}:", "", *notes, ""] if notes else []
        elif plan.experiment == "single-task":
            lines += ["Table VII.", "", *table_vii(rows, protocol), ""]
        elif plan.experiment == "grasp-nets":
            from evgrasp.experiments.latency import cached_latencies

            latency = cached_latencies(folder, dict.fromkeys(r["model"] for r in mine)) \
                if mine else {}
            lines += ["Oriented grasps on the synthetic E-Grasp event frames (each network with "
                      "its own config), rectangle metric at 30 degrees; CPU latency: one frame "
                      "of 3 channels at the network's paper's input size, PyTorch eager fp32, "
                      "median (latency.json, measured once per folder on the machine it names; "
                      "tools/bench_grasp_nets.py compares runtimes).", "",
                      *table_grasp_nets(mine, latency=latency), "",
                      *spread_notes(mine, ("model",), "test/grasp_acc@0.25"), "",
                      "The same runs at IoU 0.25 with the angle limit 10-30 degrees:", "",
                      *table_grasp_angles(mine), ""]
            lines += cornell_sections(plan, rows)
        elif plan.experiment == "repeats":
            lines += ["Fig. 5's runs: CSA-AIncepNet on E-Grasp, one per seed.", "",
                      "| metric | mean | std | min | max | n |", "|---|---|---|---|---|---|"]
            for m in METRICS:
                s = stats_of(mine, m)
                if s.get("n"):
                    lines.append(f"| {m} | {s['mean']:.4f} | {s['std']:.4f} | {s['min']:.4f} | "
                                 f"{s['max']:.4f} | {s['n']} |")
        lines.append("")
    if plan.experiment == "repeats":
        png = plot_repeats(plan, folder)
        if png is not None:
            lines += [f"![best, worst and mean curves]({png.name})", ""]
    png = plot_iou_thresholds(rows, folder) if plan.experiment != "grasp-nets" else None
    if png is not None:
        lines += ["Box accuracy per IoU threshold (the Jaccard columns), per setting and "
                  "protocol:", "", f"![accuracy per IoU threshold]({png.name})", ""]
    lines += ["Every run's command line is in plan.json and its output in the run's *.log; "
              "every test metric of every run is in results.csv.", ""]
    path = folder / "report.md"
    with atomic_output(path, force=True) as tmp:
        tmp.write_text("\n".join(lines))
    return path


def _pyplot():
    """matplotlib.pyplot on the file-only Agg backend (reports are written without a screen)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save_png(fig, path: Path) -> Path:
    """Write ``fig`` to ``path`` as PNG, whole or not at all, and free it."""
    with atomic_output(path, force=True) as tmp:
        fig.savefig(tmp, format="png", dpi=100, bbox_inches="tight")
    _pyplot().close(fig)
    return path


def epoch_curves(metrics_csv: Path) -> dict[str, list[float]]:
    """``train/loss_epoch`` and ``val/loss`` per epoch from a run's CSVLogger metrics.csv."""
    curves: dict[str, dict[int, float]] = {"train/loss_epoch": {}, "val/loss": {}}
    if not metrics_csv.is_file():
        return {}
    with open(metrics_csv, newline="") as f:
        for rec in csv.DictReader(f):
            for key in curves:
                if rec.get(key) not in (None, "") and rec.get("epoch") not in (None, ""):
                    curves[key][int(float(rec["epoch"]))] = float(rec[key])
    return {k: [v[e] for e in sorted(v)] for k, v in curves.items() if v}


def plot_repeats(plan: Plan, folder: Path) -> Path | None:
    """Fig. 5: per epoch, the best, worst and mean training and validation loss over the
    seeds (best/worst: the runs with the lowest / highest final validation loss)."""
    runs = sorted({s.run for s in plan.steps if s.kind == "fit" and s.run})
    curves = [c for c in (epoch_curves(folder / r / "logs" / "version_0" / "metrics.csv")
                          for r in runs) if "val/loss" in c]
    if not curves:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, key in zip(axes, ("train/loss_epoch", "val/loss"), strict=True):
        series = [c[key] for c in curves if key in c]
        n = min(len(s) for s in series)
        series = [s[:n] for s in series]
        final = [s[-1] for s in series]
        best, worst = series[final.index(min(final))], series[final.index(max(final))]
        mean = [sum(col) / len(col) for col in zip(*series, strict=True)]
        epochs = list(range(1, n + 1))
        ax.plot(epochs, best, label="best")
        ax.plot(epochs, worst, label="worst")
        ax.plot(epochs, mean, label=f"mean of {len(series)}", linestyle="--")
        ax.set_xlabel("epoch")
        ax.set_title(key)
        ax.legend()
    return _save_png(fig, folder / "curves.png")


IOU_THRESHOLDS = (0.25, 0.30, 0.35, 0.40)


def iou_curves(rows: list[dict[str, Any]]) -> dict[tuple[str, str], dict[str, list[float]]]:
    """Per (setting, protocol), per model (and loss weights), the mean Jaccard accuracy at each
    of :data:`IOU_THRESHOLDS`; rows without those metrics are left out."""
    keys = [f"test/jacc@{t:.2f}" for t in IOU_THRESHOLDS]
    out: dict[tuple[str, str], dict[str, list[float]]] = {}
    for (setting, protocol, model, loss), mine in group(rows, ("setting", "protocol", "model",
                                                               "loss")).items():
        means = [stats_of(mine, k).get("mean") for k in keys]
        if any(m is None for m in means):
            continue
        label = _name(model) + (f" {loss.upper()}" if loss else "")
        out.setdefault((setting, protocol), {})[label] = means
    return out


def plot_iou_thresholds(rows: list[dict[str, Any]], folder: Path) -> Path | None:
    """``iou_thresholds.png``: box accuracy against the IoU threshold, one panel per setting
    (columns) and protocol (rows), one line per model."""
    curves = iou_curves(rows)
    if not curves:
        return None
    plt = _pyplot()
    settings = [s for s in SETTING_TITLES if any(k[0] == s for k in curves)]
    protocols = [p for p in PROTOCOLS if any(k[1] == p for k in curves)]
    fig, axes = plt.subplots(len(protocols), len(settings), squeeze=False, layout="constrained",
                             figsize=(4.5 * len(settings), 3.5 * len(protocols)))
    for i, protocol in enumerate(protocols):
        for j, setting in enumerate(settings):
            ax = axes[i][j]
            for label, means in curves.get((setting, protocol), {}).items():
                ax.plot(IOU_THRESHOLDS, means, marker="o", label=label)
            ax.set_title(f"{SETTING_TITLES[setting]}\n{protocol}-wise", fontsize=9)
            ax.set_xlabel("IoU threshold")
            ax.set_xticks(IOU_THRESHOLDS)
            ax.set_ylim(0, 1.02)
            if j == 0:
                ax.set_ylabel("box accuracy")
            ax.legend(fontsize=7)
    return _save_png(fig, folder / "iou_thresholds.png")
