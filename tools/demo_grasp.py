"""The oriented-grasp demo (`make demo-grasp`): GR-ConvNet on event frames and on Cornell.

1. Event frames: the demo's (``runs/demo/frames.h5`` when `make demo` made it, otherwise a
   smaller synthetic set made here), GR-ConvNet trained on a recording-wise split
   (``configs/grasp/grconvnet.yaml`` + ``events/grconvnet.yaml`` + ``demo.yaml``, a time
   budget) and tested with the rectangle metric on the recordings it never saw.
2. Cornell: the real RGB-D sample (``--cornell DIR``, by default ``../shared/data/cornell``
   when it exists), imported with a centred crop, 5-fold image-wise cross-validation, each fold
   trained for a short budget and tested at the end of its schedule (a sanity check on 20
   scenes, not a benchmark).

Every step runs the real ``evgrasp`` command, each output is complete or absent, and a run
that was stopped picks up where it stopped. Outputs in ``runs/demo-grasp/``: ``metrics.json``
and ``report.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from demo import fit, loggers, run  # noqa: E402
from demo_report import run_facts  # noqa: E402

from evgrasp.hardware import machine_line  # noqa: E402
from evgrasp.utils import atomic_output  # noqa: E402

EVENTS = ["configs/grasp/grconvnet.yaml", "configs/grasp/events/grconvnet.yaml",
          "configs/grasp/demo.yaml"]
CORNELL = ["configs/grasp/grconvnet.yaml", "configs/grasp/demo_cornell.yaml"]
HEADLINE = "test/grasp_acc@0.25"


def event_frames(out: Path, a: argparse.Namespace) -> Path:
    """The demo's frames file, or a smaller synthetic set of the same generator; frames made
    here by an earlier run are kept, so that a run picked up again (after `make demo` made its
    frames) tests and reports the frames it trained on."""
    shared = ROOT / "runs" / "demo" / "frames.h5"
    synth, frames = out / "synth", out / "frames.h5"
    if shared.exists() and not a.own_frames and not frames.exists():
        return shared
    run("synth", synth, "--classes", a.classes, "--recordings-per-class", a.recordings_per_class,
        "--seconds", a.seconds, "--seed", 0, "--domain", "egrasp", "--jobs", a.jobs)
    if not frames.exists():
        run("encode", synth, frames, "--jobs", a.jobs)
    return frames


def test(configs: list[str], frames: Path, ckpt: Path, target: Path, extra: list[str]) -> dict:
    if not target.exists() or target.stat().st_mtime < ckpt.stat().st_mtime:
        run("test", *[x for c in configs for x in ("--config", c)], "--data.frames", frames,
            "--ckpt_path", ckpt, "--metrics_json", target, "--trainer.logger", "false", "--quiet",
            *extra)
    return json.loads(target.read_text())


def trained_epochs(run_dir: Path) -> int | None:
    """Epochs in the CSV log of a run (``run_dir/version_N/metrics.csv``), None without one."""
    logs = sorted(run_dir.glob("version_*/metrics.csv"))
    if not logs:
        return None
    import csv

    epochs = {row["epoch"] for row in csv.DictReader(logs[-1].open()) if row.get("epoch")}
    return len(epochs)


def augmented(run_dir: Path) -> bool | None:
    """``data.augment`` of the run's merged config (``config.yaml``, which the CLI writes), None
    without one."""
    import yaml

    config = run_dir / "config.yaml"
    if not config.exists():
        return None
    return bool(((yaml.safe_load(config.read_text()) or {}).get("data") or {}).get("augment"))


def events_step(out: Path, a: argparse.Namespace) -> dict:
    frames = event_frames(out, a)
    edir = out / "events"
    extra = ["--trainer.default_root_dir", str(edir), "--quiet",
             "--trainer.logger", loggers(edir, ROOT / EVENTS[-1])]
    if a.epochs:
        extra += ["--trainer.max_epochs", str(a.epochs),
                  "--lr_scheduler.init_args.T_max", str(a.epochs)]
    fit(EVENTS, frames, edir / "checkpoints", extra)
    ckpt = edir / "checkpoints" / "best.ckpt"
    metrics = test(EVENTS, frames, ckpt, edir / "metrics.json",
                   ["--trainer.default_root_dir", str(edir)])
    facts = run_facts(ckpt)
    return {**metrics, "frames": str(frames), "epochs": trained_epochs(edir),
            "precision": facts["precision"], "precision_reason": facts["precision_reason"],
            "augment": augmented(edir)}


def cornell_step(out: Path, a: argparse.Namespace) -> dict | None:
    source = a.cornell
    if source is None or not source.is_dir():
        print(f"\n(no Cornell folder at {source}: step skipped)")
        return None
    cdir = out / "cornell"
    cdir.mkdir(parents=True, exist_ok=True)
    frames = cdir / "cornell.h5"
    if not frames.exists():
        run("import", "cornell", source, frames, "--crop", a.cornell_crop, "--quiet")
    folds = []
    for fold in range(a.folds):
        fdir = cdir / f"fold{fold}"
        split = ["--data.split", "image", "--data.folds", str(a.folds), "--data.fold", str(fold)]
        extra = ["--trainer.default_root_dir", str(fdir), "--quiet", "--trainer.logger", "false",
                 *split]
        if a.epochs:
            extra += ["--trainer.max_epochs", str(a.epochs),
                      "--lr_scheduler.init_args.T_max", str(a.epochs)]
        # the end of the cosine schedule: the validation split of 20 scenes holds 2 images,
        # too few to choose an epoch by
        last = fit(CORNELL, frames, fdir / "checkpoints", extra)
        folds.append(test(CORNELL, frames, last,
                          fdir / "metrics.json", ["--trainer.default_root_dir", str(fdir), *split]))
    keys = [k for k in folds[0] if k.startswith("test/grasp_acc")]
    mean = {k: sum(f[k] for f in folds) / len(folds) for k in keys}
    return {"frames": str(frames), "folds": len(folds), "mean": mean,
            "per_fold": [f[HEADLINE] for f in folds],
            "n_test_frames": [f["n_test_frames"] for f in folds]}


def write_report(out: Path, events: dict, cornell: dict | None, wall_s: float) -> Path:
    lines = ["# The oriented-grasp demo", "", machine_line(), "",
             f"Wall time: {wall_s / 60:.1f} min (summed over the runs that finished in this folder).", "",
             "Top-1 grasp per image, rectangle metric: correct when IoU > t with some ground-truth "
             "rectangle and the angle differs by less than the angle threshold.", "",
             "## GR-ConvNet on event frames (recordings never seen in training)", "",
             f"Frames: `{events['frames']}`, {events['n_test_frames']} test frames; protocol: "
             f"{events['protocol']}; {events.get('epochs')} epochs in the time budget of "
             f"configs/grasp/demo.yaml, training frames augmented: {events.get('augment')}; precision "
             f"{events.get('precision')} ({events.get('precision_reason')}).", "", "| IoU > | 30 deg | 20 deg | 10 deg |", "|---|---|---|---|"]
    for t in ("0.25", "0.30", "0.35", "0.40"):
        row = [events.get(f"test/grasp_acc@{t}"), events.get(f"test/grasp_acc@{t}/20deg"),
               events.get(f"test/grasp_acc@{t}/10deg")]
        lines.append(f"| {t} | " + " | ".join(f"{v:.3f}" for v in row) + " |")
    if cornell is not None:
        m = cornell["mean"]
        lines += ["", f"## GR-ConvNet on the Cornell sample ({cornell['folds']}-fold, image-wise)",
                  "", f"Frames: `{cornell['frames']}`; test images per fold "
                      f"{cornell['n_test_frames']}. A sanity check on 20 scenes, not a benchmark "
                      "(the paper trains on 885 images).", "",
                  f"Mean accuracy at IoU > 0.25, 30 deg: **{m[HEADLINE]:.3f}** (per fold: "
                  + ", ".join(f"{v:.2f}" for v in cornell["per_fold"]) + "); at 0.30: "
                  f"{m['test/grasp_acc@0.30']:.3f}, 0.35: {m['test/grasp_acc@0.35']:.3f}, 0.40: "
                  f"{m['test/grasp_acc@0.40']:.3f}."]
    target = out / "report.md"
    with atomic_output(target, force=True) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return target


def earlier_wall_s(metrics: Path) -> float:
    """The wall time of the runs that finished in this folder before (0 without a readable
    ``metrics.json``): a run picked up again reports the time of all of them, not its own."""
    try:
        return float(json.loads(metrics.read_text()).get("wall_s", 0.0))
    except (OSError, ValueError, TypeError, AttributeError):
        return 0.0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "demo-grasp")
    p.add_argument("--cornell", type=Path, default=ROOT.parent / "shared" / "data" / "cornell",
                   help="a Cornell grasp dataset folder (pcdNNNNr.png, d.tiff, cpos.txt)")
    p.add_argument("--cornell-crop", type=int, default=320)
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--own-frames", action="store_true",
                   help="synthesise event frames here even if runs/demo/frames.h5 exists")
    p.add_argument("--classes", type=int, default=10)
    p.add_argument("--recordings-per-class", type=int, default=40)
    p.add_argument("--seconds", type=float, default=0.1)
    p.add_argument("--epochs", type=int, default=None,
                   help="override the epochs of configs/grasp/demo.yaml and demo_cornell.yaml")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--no-cornell", action="store_true")
    a = p.parse_args()
    t0 = time.perf_counter()
    out: Path = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    earlier = earlier_wall_s(out / "metrics.json")
    events = events_step(out, a)
    cornell = None if a.no_cornell else cornell_step(out, a)
    wall = earlier + time.perf_counter() - t0
    metrics = {"events": events, "cornell": cornell, "wall_s": round(wall, 1)}
    with atomic_output(out / "metrics.json", force=True) as tmp:
        tmp.write_text(json.dumps(metrics, indent=2) + "\n")
    report = write_report(out, events, cornell, wall)
    print(f"\ngrasp demo finished in {wall / 60:.1f} min")
    print(f"metrics: {out / 'metrics.json'}")
    print(f"report:  {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
