"""`tools/demo_grasp.py` (what `make demo-grasp` runs) end to end at a tiny size: synth, encode,
GR-ConvNet on event frames recording-wise, Cornell cross-validation when the sample is there."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import ROOT

pytestmark = pytest.mark.slow

CORNELL = ROOT.parent / "shared" / "data" / "cornell"
TINY = ["--own-frames", "--classes", "3", "--recordings-per-class", "4", "--seconds", "0.1",
        "--epochs", "1", "--folds", "2", "--jobs", "2"]


def test_demo_grasp_writes_both_steps_and_the_report(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "demo_grasp.py"), "--out",
                           str(out), *TINY], capture_output=True, text=True, timeout=1200,
                          cwd=ROOT, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    metrics = json.loads((out / "metrics.json").read_text())
    events = metrics["events"]
    assert 0 <= events["test/grasp_acc@0.25"] <= 1 and events["n_test_frames"] > 0
    assert events["protocol"].startswith("recording-wise")
    # what the run did, from its checkpoint and merged config: the shipped plan augments
    assert events["augment"] is True and events["epochs"] == 1
    assert events["precision"] in ("32-true", "bf16-mixed") and events["precision_reason"]
    report = (out / "report.md").read_text()
    assert "GR-ConvNet on event frames" in report
    assert f"precision {events['precision']}" in report and "augmented: True" in report
    if CORNELL.is_dir():
        cornell = metrics["cornell"]
        assert cornell["folds"] == 2 and len(cornell["per_fold"]) == 2
        assert sum(cornell["n_test_frames"]) == 20  # every scene tested once
        assert "Cornell sample" in report
    else:
        assert metrics["cornell"] is None
    # run again: every step is done, nothing is retrained, the figures stay, the time adds up
    ckpt = out / "events" / "checkpoints" / "best.ckpt"
    mtime = ckpt.stat().st_mtime_ns
    again = subprocess.run([sys.executable, str(ROOT / "tools" / "demo_grasp.py"), "--out",
                            str(out), *TINY], capture_output=True, text=True, timeout=600,
                           cwd=ROOT, stdin=subprocess.DEVNULL)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    second = json.loads((out / "metrics.json").read_text())
    assert ckpt.stat().st_mtime_ns == mtime and "$ evgrasp fit" not in again.stdout
    assert second["events"]["test/grasp_acc@0.25"] == events["test/grasp_acc@0.25"]
    assert second["wall_s"] >= metrics["wall_s"]
