"""The transfer experiment of seed 004 (Tables III and IX), end to end on synthetic data.

Synthesises an ``egrasp``-domain dataset (the source task) and a ``neuro``-domain dataset (the
target: other objects, several grasps per frame), encodes both, trains on egrasp, then on neuro
with transfer (``evgrasp fit --stage transfer``) and from scratch for the same number of
epochs, tests the best checkpoint (val/loss) of each run and writes into ``--out``:
``report.md`` (Table III and Table IX layouts, convergence), ``learning_curves.png`` (both
target runs on one plot), ``summary.json`` (``{"with_transfer": {...}, "from_scratch": {...}}``
with the test metrics under their logged names and ``epochs``) and every run's logs.
Every step goes through the real ``evgrasp`` console script; finished steps are skipped on a
rerun with the same ``--out`` (delete it to start again).

    .venv/bin/python tools/transfer_experiment.py   # ~30 min on 2 shared cores (bench_transfer.md)
    .venv/bin/python tools/transfer_experiment.py --source-classes 4 --target-classes 4 \\
        --seconds 0.6 --source-epochs 3 --epochs 4 --input-size 48  # a few minutes
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
EVGRASP = Path(sys.executable).with_name("evgrasp")
RUNS = ("with_transfer", "from_scratch")
CLS_KEYS = ("acc", "precision", "recall", "f1")
JACC_KEYS = ("jacc@0.25", "jacc@0.30", "jacc@0.35", "jacc@0.40")


def evgrasp(*args: object, log: Path) -> float:
    """Run the real console script (output to ``log``; a failure stops the experiment); seconds."""
    cmd = [str(EVGRASP), *map(str, args)]
    t0 = time.monotonic()
    print(f"$ {' '.join(cmd)}", file=sys.stderr, flush=True)
    with open(log, "a") as fh:
        proc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT,
                              stdin=subprocess.DEVNULL)
    seconds = time.monotonic() - t0
    print(f"  ({seconds:.0f} s)", file=sys.stderr, flush=True)
    if proc.returncode != 0:
        sys.exit(f"transfer_experiment: `{' '.join(cmd)}` failed ({proc.returncode}), see {log}")
    return seconds


def csv_logger(save_dir: Path, name: str) -> str:
    return json.dumps({"class_path": "pytorch_lightning.loggers.CSVLogger",
                       "init_args": {"save_dir": str(save_dir), "name": name, "version": 0}})


def iou_curve(dirpath: Path) -> str:
    return json.dumps([{"class_path": "evgrasp.training.curves.IoUCurve",
                        "init_args": {"dirpath": str(dirpath)}}])


def make_data(args: argparse.Namespace, out: Path, log: Path) -> dict[str, Path]:
    """Synthesise and encode both domains (skipped when the frames file exists)."""
    frames = {}
    for domain, classes, recs, seed in (("egrasp", args.source_classes, args.source_recordings, 1),
                                        ("neuro", args.target_classes, args.target_recordings, 2)):
        h5 = out / "data" / f"{domain}.h5"
        if not h5.is_file():
            rec_dir = out / "data" / domain
            evgrasp("synth", rec_dir, "--domain", domain, "--classes", classes,
                    "--recordings-per-class", recs, "--seconds", args.seconds, "--seed", seed,
                    "--jobs", args.jobs, "--quiet", log=log)
            evgrasp("encode", rec_dir, h5, "--window-ms", args.window_ms, "--jobs", args.jobs,
                    "--force", "--quiet", log=log)
        frames[domain] = h5
    return frames


def train_and_test(name: str, frames: Path, epochs: int, args: argparse.Namespace, out: Path,
                   log: Path, source: Path | None = None, stage: str = "source") -> dict:
    """Fit one run (skipped when its checkpoint exists), test its best checkpoint; the metrics."""
    run_dir = out / name
    ckpt = run_dir / "checkpoints" / "best.ckpt"
    common = ["--data.frames", frames, "--data.batch_size", args.batch_size,
              "--data.num_workers", args.num_workers, "--quiet"]
    if not ckpt.is_file():
        config = ROOT / "configs" / ("transfer.yaml" if stage == "transfer" else "egrasp.yaml")
        extra = ["--stage", "transfer", "--transfer.source", source,
                 "--iou_curve.dirpath", run_dir / "curves"] if stage == "transfer" else \
            ["--trainer.callbacks", iou_curve(run_dir / "curves")]
        seconds = evgrasp("fit", "--config", config, *extra, *common,
                "--model.input_size", f"[{args.input_size},{args.input_size}]",
                "--model.lr", args.lr, "--trainer.max_epochs", epochs,
                "--trainer.default_root_dir", run_dir, "--trainer.logger", csv_logger(out, name),
                "--checkpoint.dirpath", run_dir / "checkpoints", log=log)
        (run_dir / "fit_seconds.txt").write_text(f"{seconds:.1f}\n")
    metrics_json = run_dir / "test_metrics.json"
    if not metrics_json.is_file():
        evgrasp("test", "--ckpt_path", ckpt, *common, "--metrics_json", metrics_json,
                "--trainer.logger", "false", "--trainer.callbacks", iou_curve(run_dir / "curves"),
                log=log)
    fit_seconds = run_dir / "fit_seconds.txt"
    return {**json.loads(metrics_json.read_text()),
            "fit_seconds": float(fit_seconds.read_text()) if fit_seconds.is_file() else None}


def learning_curve(out: Path, name: str) -> dict[str, list[float]]:
    """Per-epoch val/acc, val/loss and train/loss of a run, from its CSVLogger metrics.csv."""
    rows = list(csv.DictReader(open(out / name / "version_0" / "metrics.csv")))
    curves: dict[str, dict[int, float]] = {k: {} for k in ("val/acc", "val/loss", "train/loss_epoch",
                                                           "val/miou")}
    for row in rows:
        for key, series in curves.items():
            if row.get(key) not in (None, ""):
                series[int(row["epoch"])] = float(row[key])
    return {k: [v[e] for e in sorted(v)] for k, v in curves.items()}


def epochs_to(curve: list[float], target: float) -> int | None:
    """1-based epoch at which ``curve`` first reaches ``target`` (None: never)."""
    return next((i + 1 for i, v in enumerate(curve) if v >= target), None)


def plot_curves(path: Path, curves: dict[str, dict[str, list[float]]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_acc, ax_loss) = plt.subplots(1, 2, figsize=(10, 3.8))
    for run, style, color in zip(RUNS, ("-o", "--s"), ("C0", "C1"), strict=True):
        c = curves[run]
        label = run.replace("_", " ")
        ax_acc.plot(range(1, len(c["val/acc"]) + 1), c["val/acc"], style, color=color, ms=3,
                    label=label)
        ax_loss.plot(range(1, len(c["val/loss"]) + 1), c["val/loss"], style, color=color, ms=3,
                     label=f"{label} (val)")
        ax_loss.plot(range(1, len(c["train/loss_epoch"]) + 1), c["train/loss_epoch"], style,
                     color=color, ms=2, alpha=0.4, label=f"{label} (train)")
    ax_acc.set(xlabel="epoch", ylabel="val accuracy", ylim=(0, 1.02), title="neuro domain: accuracy")
    ax_loss.set(xlabel="epoch", ylabel="loss", yscale="log", title="neuro domain: loss")
    for ax in (ax_acc, ax_loss):
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fmt(value: float | None) -> str:
    return "n/a" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.4f}"


def write_report(out: Path, args: argparse.Namespace, source: dict, results: dict[str, dict],
                 curves: dict, convergence: dict, target_acc: float, seconds: float) -> None:
    def row(label: str, m: dict) -> str:
        return f"| {label} | M-1 | " + " | ".join(fmt(m.get(f"test/{k}")) for k in (*CLS_KEYS, "miou")) + " |"

    lines = [
        "# Transfer experiment (synthetic data)", "",
        f"Source: `egrasp` domain, {args.source_classes} classes x {args.source_recordings} "
        f"recordings x {args.seconds} s; target: `neuro` domain, {args.target_classes} classes x "
        f"{args.target_recordings} recordings x {args.seconds} s; {args.window_ms} ms windows, "
        f"input {args.input_size} x {args.input_size}, batch {args.batch_size}, Adam lr {args.lr}. "
        f"Source trained {args.source_epochs} epochs; both target runs {args.epochs} epochs; "
        f"metrics of each run's best checkpoint (val/loss) on its test split. "
        f"This invocation took {seconds / 60:.1f} min (a rerun skips finished steps).", "",
        "## Table III layout", "",
        "| Dataset | Model | Accuracy | Precision | Recall | F1-Score | Mean IoU |",
        "|---|---|---|---|---|---|---|",
        row("E-Grasp (synthetic egrasp)", source),
        row("Neuro-Grasp (No Transfer Learning)", results["from_scratch"]),
        row("Neuro-Grasp (Transfer Learning)", results["with_transfer"]), "",
        "## Table IX layout (neuro domain)", "",
        "| Run | Accuracy | Precision | Recall | F1-Score | Mean IoU | LE | 25% | 30% | 35% | 40% |",
        "|---|---|---|---|---|---|---|---|---|---|---|"]
    for run in RUNS:
        m = results[run]
        keys = (*CLS_KEYS, "miou", "le", *JACC_KEYS)
        lines.append(f"| {run.replace('_', ' ')} | " + " | ".join(fmt(m.get(f"test/{k}")) for k in keys) + " |")
    gain = results["with_transfer"]["test/acc"] - results["from_scratch"]["test/acc"]
    lines += ["", "## Convergence", "",
              f"Epochs until val accuracy first reaches {target_acc:.3f} (90 % of the best val "
              f"accuracy of either run): with transfer {convergence['with_transfer'] or 'never'}, "
              f"from scratch {convergence['from_scratch'] or 'never'}. Test accuracy gain of "
              f"transfer: {100 * gain:+.1f} points. Fit wall time (incl. start-up): with transfer "
              f"{results['with_transfer']['fit_seconds'] or 0:.0f} s, from scratch "
              f"{results['from_scratch']['fit_seconds'] or 0:.0f} s, source "
              f"{source['fit_seconds'] or 0:.0f} s.", "",
              "| epoch | " + " | ".join(f"{r.replace('_', ' ')} val acc" for r in RUNS) + " |",
              "|---|---|---|"]
    for e in range(max(len(curves[r]["val/acc"]) for r in RUNS)):
        vals = [curves[r]["val/acc"][e] if e < len(curves[r]["val/acc"]) else None for r in RUNS]
        lines.append(f"| {e + 1} | " + " | ".join(fmt(v) for v in vals) + " |")
    lines += ["", "![learning curves](learning_curves.png)", "",
              "IoU-threshold curves (0.05 steps): `*/curves/iou_curve_<split>.png|json`.", ""]
    (out / "report.md").write_text("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "transfer_experiment")
    p.add_argument("--source-classes", type=int, default=10)
    p.add_argument("--source-recordings", type=int, default=3, help="per class (default 3)")
    p.add_argument("--target-classes", type=int, default=10)
    p.add_argument("--target-recordings", type=int, default=2, help="per class (default 2)")
    p.add_argument("--seconds", type=float, default=1.0, help="per recording (default 1.0)")
    p.add_argument("--window-ms", type=float, default=20)
    p.add_argument("--input-size", type=int, default=64)
    p.add_argument("--source-epochs", type=int, default=8)
    p.add_argument("--epochs", type=int, default=5, help="of each target run (default 5)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--jobs", type=int, default=2, help="synth/encode processes (default 2)")
    p.add_argument("--num-workers", type=int, default=0, help="DataLoader workers (default 0)")
    args = p.parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    log = out / "commands.log"
    t0 = time.monotonic()
    frames = make_data(args, out, log)
    source = train_and_test("source", frames["egrasp"], args.source_epochs, args, out, log)
    src_ckpt = out / "source" / "checkpoints" / "best.ckpt"
    results = {
        "with_transfer": train_and_test("with_transfer", frames["neuro"], args.epochs, args, out,
                                        log, source=src_ckpt, stage="transfer"),
        "from_scratch": train_and_test("from_scratch", frames["neuro"], args.epochs, args, out, log)}
    curves = {run: learning_curve(out, run) for run in RUNS}
    target_acc = 0.9 * max(max(curves[r]["val/acc"], default=0.0) for r in RUNS)
    convergence = {run: epochs_to(curves[run]["val/acc"], target_acc) for run in RUNS}
    plot_curves(out / "learning_curves.png", curves)
    write_report(out, args, source, results, curves, convergence, target_acc, time.monotonic() - t0)
    keys = [f"test/{k}" for k in (*CLS_KEYS, "miou", "le", *JACC_KEYS, "loss")]
    summary = {run: {**{k: results[run].get(k) for k in keys}, "epochs": args.epochs,
                     "fit_seconds": results[run]["fit_seconds"],
                     "epochs_to_target_val_acc": convergence[run],
                     "val_acc_per_epoch": curves[run]["val/acc"]} for run in RUNS}
    summary["source"] = {**{k: source.get(k) for k in keys}, "epochs": args.source_epochs,
                         "fit_seconds": source["fit_seconds"]}
    summary["target_val_acc"] = target_acc
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print((out / "report.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
