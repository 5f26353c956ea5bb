"""`tools/demo.py` (what `make demo` runs) end to end, at a tiny size: synth, encode, fit, the
three test protocols, the transfer step and the report, through the real console script."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import ROOT

pytestmark = pytest.mark.slow

TINY = ["--classes", "3", "--recordings-per-class", "10", "--seconds", "0.1", "--epochs", "2",
        "--jobs", "2"]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "run"
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "demo.py"), "--out", str(out), *TINY],
                          capture_output=True, text=True, timeout=1200, cwd=ROOT,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out, proc


def test_demo_writes_every_protocol_and_the_report(demo):
    out, _ = demo
    metrics = json.loads((out / "metrics.json").read_text())
    for prefix in ("", "recording/", "other_seed/"):
        for key in ("test/acc", "test/miou", "test/f1"):
            assert 0.0 <= metrics[prefix + key] <= 1.0, (prefix + key, metrics.get(prefix + key))
    assert metrics["recording/n_test_frames"] > 0 and metrics["other_seed/n_test_frames"] > 0
    report = (out / "report.md").read_text()
    assert "On recordings it never saw" in report and "2 epochs" in report
    assert (out / "transfer" / "metrics.json").is_file()
    assert (out / "checkpoints" / "last.ckpt").is_file()


def test_demo_logs_stay_under_out_in_one_version_folder(demo):
    """Both loggers of configs/demo.yaml write into out/version_0, and nothing goes to runs/."""
    out, _ = demo
    run = out / "version_0"
    assert (run / "metrics.csv").is_file() and list(run.glob("events.out.tfevents.*"))
    assert not (out / "version_1").exists()


def test_demo_run_again_continues_instead_of_redoing(demo):
    out, _ = demo
    before = (out / "checkpoints" / "last.ckpt").stat().st_mtime_ns
    proc = subprocess.run([sys.executable, str(ROOT / "tools" / "demo.py"), "--out", str(out), *TINY],
                          capture_output=True, text=True, timeout=1200, cwd=ROOT,
                          stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "checkpoints" / "last.ckpt").stat().st_mtime_ns == before
