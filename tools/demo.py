"""The demo (`make demo`): synthesise -> encode -> train -> test -> report, on 2 CPU cores.

Every step runs the real ``evgrasp`` command. Each step's output is complete or absent, so an
interrupted demo picks up where it stopped when run again (training resumes from ``last.ckpt``).
Outputs: ``runs/demo/metrics.json`` (``recording/test/...``: the recordings the model never saw;
``test/...``: frames held out of its training recordings, the paper's image-wise protocol;
``other_seed/test/...``: new recordings of the same classes made with another seed),
``runs/demo/report.md`` with the Table VIII layout for all three, ``runs/demo/curves.png``,
``runs/demo/predictions.png`` and, after the short transfer step,
``runs/demo/transfer/metrics.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tools"))

from demo_report import write_report  # noqa: E402

from evgrasp.utils import atomic_output  # noqa: E402

EVGRASP = str(Path(sys.executable).with_name("evgrasp"))
#: recordings per class of the other-seed test set
OTHER_SEED_RECORDINGS = 8


def run(*args: str | Path) -> None:
    """Run one evgrasp command, echoing it; stop the demo if it fails."""
    cmd = [EVGRASP, *map(str, args)]
    print("\n$ evgrasp " + " ".join(map(str, args)), flush=True)
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT)
    if proc.returncode != 0:
        sys.exit(f"demo: `evgrasp {args[0]}` failed with status {proc.returncode}")
    print(f"  ({time.perf_counter() - t:.0f} s)", flush=True)


def fit(configs: list[str], frames: Path, ckpt_dir: Path, extra: list[str]) -> Path:
    """Train unless a finished run is there; resume an interrupted one from last.ckpt.

    Returns the last epoch's checkpoint: with the cosine schedule the weights at its end are the
    trained model (the lowest val/loss comes earlier, when the growing confidence of the
    classifier starts to raise the cross-entropy while box IoU still improves); best.ckpt
    (lowest val/loss, the paper's rule) is kept beside it.
    """
    last, done = ckpt_dir / "last.ckpt", ckpt_dir / "fit.done"
    if done.exists() and last.exists():
        print(f"\n(training done before: {last})")
        return last
    args = ["fit", *[a for c in configs for a in ("--config", c)], "--data.frames", str(frames),
            "--checkpoint.dirpath", str(ckpt_dir), *extra]
    if last.exists():
        args += ["--ckpt_path", str(last)]
    run(*args)
    done.write_text("ok\n")
    return last


def loggers(out: Path, config: Path = ROOT / "configs" / "demo.yaml") -> str:
    """``config``'s loggers, writing under ``out`` (``out/version_N``) wherever it is."""
    import yaml

    listed = yaml.safe_load(config.read_text())["trainer"]["logger"]
    return json.dumps([{"class_path": lg["class_path"],
                        "init_args": {**lg.get("init_args", {}), "save_dir": str(out.parent),
                                      "name": out.name}} for lg in listed])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "runs" / "demo")
    p.add_argument("--classes", type=int, default=10)
    p.add_argument("--recordings-per-class", type=int, default=80)
    p.add_argument("--seconds", type=float, default=0.1)
    p.add_argument("--epochs", type=int, default=None, help="override configs/demo.yaml")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--no-transfer", action="store_true", help="skip the short transfer step")
    a = p.parse_args()
    t_start = time.perf_counter()
    out: Path = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    synth, frames = out / "synth", out / "frames.h5"

    run("synth", synth, "--classes", a.classes, "--recordings-per-class", a.recordings_per_class,
        "--seconds", a.seconds, "--seed", 0, "--domain", "egrasp", "--jobs", a.jobs)
    if not frames.exists():
        run("encode", synth, frames, "--jobs", a.jobs)
    configs = ["configs/egrasp.yaml", "configs/demo.yaml"]
    extra = ["--trainer.default_root_dir", str(out), "--trainer.logger", loggers(out), "--quiet"]
    if a.epochs:
        extra += ["--trainer.max_epochs", str(a.epochs),
                  "--lr_scheduler.init_args.T_max", str(a.epochs)]
    model = fit(configs, frames, out / "checkpoints", extra)
    metrics = test_both_protocols(configs, frames, model, out)
    metrics = test_other_seed(model, out, a, metrics)

    transfer_metrics = None
    if not a.no_transfer and (ROOT / "configs" / "demo_transfer.yaml").exists():
        transfer_metrics = transfer_step(out, model, a)

    wall = time.perf_counter() - t_start
    report = write_report(out, frames, model, metrics, wall, transfer_metrics)
    print(f"\ndemo finished in {wall / 60:.1f} min")
    print(f"metrics: {out / 'metrics.json'}")
    print(f"report:  {report}")
    return 0


def test_both_protocols(configs: list[str], frames: Path, model: Path, out: Path) -> dict:
    """Test the model on the recordings it never saw (configs/demo.yaml trains on a recording-wise
    split) and on the frames held out of its training recordings (the paper's image-wise
    protocol); ``out/metrics.json`` gets the image-wise figures under ``test/...`` and the
    recording-wise ones under ``recording/test/...``."""
    results = {}
    for test_on in ("test", "holdout"):
        target = out / f"metrics_{test_on}.json"
        if not target.exists() or target.stat().st_mtime < model.stat().st_mtime:
            run("test", *[x for c in configs for x in ("--config", c)], "--data.frames", frames,
                "--ckpt_path", model, "--data.test_on", test_on, "--metrics_json", target,
                "--trainer.logger", "false", "--trainer.default_root_dir", out, "--quiet")
        results[test_on] = json.loads(target.read_text())
    image, recording = results["holdout"], results["test"]
    merged = {k: v for k, v in image.items() if k.startswith("test/")}
    merged.update({f"recording/{k}": v for k, v in recording.items() if k.startswith("test/")})
    merged.update({"checkpoint": str(model), "frames": image["frames"],
                   "n_test_frames": image["n_test_frames"],
                   "recording/n_test_frames": recording["n_test_frames"],
                   "protocols": {"test/": image["protocol"], "recording/test/": recording["protocol"]}})
    with atomic_output(out / "metrics.json", force=True) as tmp:
        tmp.write_text(json.dumps(merged, indent=2) + "\n")
    return merged


def test_other_seed(model: Path, out: Path, a: argparse.Namespace, metrics: dict) -> dict:
    """Test on new recordings of the same classes made with another seed (new trajectories,
    light, tables, tilts, distractors, sensor noise): ``other_seed/test/...`` in metrics.json."""
    odir = out / "other_seed"
    synth, frames, target = odir / "synth", odir / "frames.h5", odir / "metrics.json"
    run("synth", synth, "--classes", a.classes, "--recordings-per-class", OTHER_SEED_RECORDINGS,
        "--seconds", a.seconds, "--seed", 1, "--class-seed", 0, "--domain", "egrasp",
        "--jobs", a.jobs)
    if not frames.exists():
        run("encode", synth, frames, "--jobs", a.jobs)
    if not target.exists() or target.stat().st_mtime < model.stat().st_mtime:
        run("test", "--data.frames", frames, "--data.split", "all", "--ckpt_path", model,
            "--metrics_json", target, "--trainer.logger", "false",
            "--trainer.default_root_dir", odir, "--quiet")
    other = json.loads(target.read_text())
    merged = dict(metrics)
    merged.update({f"other_seed/{k}": v for k, v in other.items() if k.startswith("test/")})
    merged["other_seed/n_test_frames"] = other["n_test_frames"]
    merged["protocols"] = {**metrics["protocols"], "other_seed/test/":
                           "new recordings of the same classes, another generator seed"}
    with atomic_output(out / "metrics.json", force=True) as tmp:
        tmp.write_text(json.dumps(merged, indent=2) + "\n")
    return merged


def transfer_step(out: Path, source_ckpt: Path, a: argparse.Namespace) -> dict:
    """A short transfer: the egrasp model's shared layers, frozen, fine-tuned on the neuro domain."""
    tdir = out / "transfer"
    synth, frames = tdir / "synth", tdir / "frames.h5"
    run("synth", synth, "--classes", 5, "--recordings-per-class", 3, "--seconds", 1.0,
        "--seed", 1, "--domain", "neuro", "--jobs", a.jobs)
    if not frames.exists():
        run("encode", synth, frames, "--jobs", a.jobs)
    configs = ["configs/transfer.yaml", "configs/demo_transfer.yaml"]
    extra = ["--trainer.default_root_dir", str(tdir), "--trainer.logger", loggers(tdir, ROOT / configs[-1]),
             "--quiet", "--stage", "transfer",
             "--transfer.source", str(source_ckpt)]
    model = fit(configs, frames, tdir / "checkpoints", extra)
    metrics = tdir / "metrics.json"
    run("test", "--data.frames", frames, "--ckpt_path", model, "--metrics_json", metrics,
        "--trainer.logger", "false", "--trainer.default_root_dir", tdir, "--quiet")
    return json.loads(metrics.read_text())


if __name__ == "__main__":
    sys.exit(main())
