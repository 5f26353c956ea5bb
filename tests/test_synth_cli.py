"""`evgrasp synth` through the real console script: files, determinism, resume, errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import assert_clean_error, run_cli

from evgrasp.io._aedat4_read import read_header
from evgrasp.labels import read_labels_csv
from evgrasp.synth import GENERATOR, SYNTH_VERSION, SynthOptions, plan

pytestmark = pytest.mark.slow  # every test runs `evgrasp synth` (and encode) subprocesses

TINY = ("--classes", "2", "--recordings-per-class", "1", "--seconds", "0.2", "--quiet")


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "out"
    run_cli("synth", out, *TINY, check=True)
    return out


def _files(d):
    return {p.name: p.read_bytes() for p in sorted(d.iterdir()) if p.is_file()}


def test_writes_aedat4_labels_classes_and_manifest(tiny_dataset):
    dv = pytest.importorskip("dv_processing")
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    assert manifest["complete"] is True and manifest["seed"] == 0
    assert manifest["options"] == {"classes": 2, "recordings_per_class": 1, "seconds": 0.2,
                                   "seed": 0, "light": "bright", "domain": "egrasp",
                                   "class_seed": None}
    assert manifest["generator_version"] == SYNTH_VERSION and manifest["class_seed"] == 0
    classes = (tiny_dataset / "classes.txt").read_text().splitlines()
    assert classes == manifest["classes"] and len(classes) == 2
    assert len(manifest["recordings"]) == 2
    for rec in manifest["recordings"]:
        path = tiny_dataset / rec["events_file"]
        assert rec["events_file"] == rec["name"] + ".aedat4" and rec["class"] in classes
        reader = dv.io.MonoCameraRecording(str(path))
        assert tuple(reader.getEventResolution()) == (346, 260)
        assert reader.getCameraName().startswith("DAVIS346_SYNTH")
        # each file names the generator and its version
        assert read_header(path).module == GENERATOR == f"evgrasp.synth {SYNTH_VERSION}"
        assert set(rec["look"]) == {"illumination", "speed", "tilt_deg", "table", "distractors"}
        ts, xs, ys = [], [], []
        while reader.isRunning():
            batch = reader.getNextEventBatch()
            if batch is None:
                break
            a = batch.numpy()
            ts.append(a["timestamp"])
            xs.append(a["x"])
            ys.append(a["y"])
        t, x, y = np.concatenate(ts), np.concatenate(xs), np.concatenate(ys)
        assert len(t) == rec["events"] > 10_000
        assert np.all(np.diff(t) >= 0)
        assert x.min() >= 0 and x.max() < 346 and y.min() >= 0 and y.max() < 260
        labels = read_labels_csv(tiny_dataset / rec["labels_file"], sensor_size=(346, 260))
        assert set(labels.class_names) == {rec["class"]}
        assert np.array_equal(np.unique(labels.t_us), np.arange(0, 200_001, 1000))


def test_same_seed_identical_files_for_any_jobs(tiny_dataset, tmp_path):
    out = tmp_path / "again"
    run_cli("synth", out, *TINY, "--jobs", "2", check=True)
    assert _files(out) == _files(tiny_dataset)
    other = tmp_path / "seed1"
    run_cli("synth", other, *TINY, "--seed", "1", check=True)
    assert _files(other) != _files(out)


def test_rerun_skips_complete_recordings_resumes_and_force_regenerates(tmp_path):
    out = tmp_path / "out"
    run_cli("synth", out, *TINY, check=True)
    first = _files(out)
    names = json.loads((out / "manifest.json").read_text())["recordings"]
    kept = out / names[0]["events_file"]
    lost = out / names[1]["events_file"]
    mtime = kept.stat().st_mtime_ns
    lost.unlink()  # as if interrupted: the rerun makes just this one again
    run_cli("synth", out, *TINY, check=True)
    assert kept.stat().st_mtime_ns == mtime
    assert _files(out) == first
    run_cli("synth", out, *TINY, "--force", check=True)
    assert kept.stat().st_mtime_ns != mtime and _files(out) == first
    # other options into the same directory: refused, nothing changed
    proc = run_cli("synth", out, *TINY[:-1], "--seed", "3")
    assert_clean_error(proc, str(out), "other options")
    assert _files(out) == first
    assert not [p for p in out.iterdir() if p.name.endswith(".partial")]


def test_bad_input_is_one_line_error(tmp_path):
    assert_clean_error(run_cli("synth", tmp_path / "a", "--classes", "0"), "--classes")
    assert_clean_error(run_cli("synth", tmp_path / "a", "--classes", "201"), "1..200")
    assert_clean_error(run_cli("synth", tmp_path / "a", "--seconds", "0"), "--seconds")
    assert_clean_error(run_cli("synth", tmp_path / "a", "--light", "dark"), "--light")
    assert_clean_error(run_cli("synth", tmp_path / "a", "--jobs", "0"), "--jobs")
    assert_clean_error(run_cli("synth", tmp_path / "a", "--class-seed", "-1"), "--class-seed")
    not_dir = tmp_path / "file"
    not_dir.write_text("x")
    assert_clean_error(run_cli("synth", not_dir, *TINY), str(not_dir), "not a directory")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "manifest.json").write_text("{not json")
    assert_clean_error(run_cli("synth", broken, *TINY), "manifest.json", "--force")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    first = foreign / (plan(SynthOptions(classes=2, recordings_per_class=1))[0].name + ".aedat4")
    first.write_text("mine")
    proc = run_cli("synth", foreign, *TINY)
    assert_clean_error(proc, "already exists")
    assert first.read_text() == "mine"
