"""``evgrasp encode`` through the real console script, and ``encode_file`` on real files."""

from __future__ import annotations

import os

import h5py
import numpy as np
import pytest
from conftest import assert_clean_error, run_cli

from evgrasp.encode import EncoderConfig, encode_events
from evgrasp.encode.encode_file import encode_file
from evgrasp.events import Events
from evgrasp.framesfile import read_meta
from evgrasp.io import read_events, write_recording
from evgrasp.labels import write_labels_csv

RECT = np.array([[100, 50], [140, 50], [140, 80], [100, 80]], np.float64)


def make_recording(path, seed: int, n: int = 20_000, span_us: int = 100_000, t_first: int = 0):
    rng = np.random.default_rng(seed)
    ev = Events(np.sort(rng.integers(0, span_us, n)) + t_first, rng.integers(0, 346, n),
                rng.integers(0, 260, n), rng.integers(0, 2, n), (346, 260), "DAVIS346_test")
    write_recording(path, ev, ev.sensor_size, ev.camera)
    return ev


def test_encode_real_davis346_file(tmp_path, davis346_aedat4):
    out = tmp_path / "frames.h5"
    proc = run_cli("encode", davis346_aedat4, out, "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "" and proc.stderr == ""
    meta = read_meta(out)
    assert meta.channels == ["frequency", "sae", "lif"] and meta.sensor_size == (346, 260)
    assert meta.n_frames == 7 and meta.n_labelled == 0
    want = encode_events(read_events(davis346_aedat4), EncoderConfig())
    with h5py.File(out) as f:
        np.testing.assert_array_equal(f["frames"][:], want[0])
        np.testing.assert_array_equal(f["t_start_us"][:], want[1])
        np.testing.assert_array_equal(f["t_end_us"][:], want[2])
        assert f["frames"].chunks == (1, 3, 260, 346) and f["frames"].compression == "lzf"
        assert f["recording"][:].tolist() == [0] * 7
        assert (f["labels/class_id"][:] == -1).all() and np.isnan(f["labels/bbox"][:]).all()
        assert f["labels/grasp_offsets"][:].tolist() == [0] * 8
        a = f.attrs
        assert (a["window_us"], a["stride_us"], a["label_tolerance_us"]) == (20_000, 20_000, 20_000)
        assert (a["lif_leak_per_ms"], a["lif_weight"], a["lif_threshold"], a["lif_reset_radius"]) \
            == (0.02, 1.0, 1.2, 2)
        assert list(a["sources"]) == [os.fspath(davis346_aedat4)]
        assert EncoderConfig.from_attrs(dict(a)) == EncoderConfig()


def test_encode_options_and_labels(tmp_path, davis346_aedat4):
    t_first = int(read_events(davis346_aedat4).t[0])
    csv = tmp_path / "labels.csv"
    # two grasps at +30 ms, one at +90 ms (mug); windows ending within 20 ms after get them
    write_labels_csv(csv, np.array([t_first + 30_000, t_first + 30_000, t_first + 90_000]),
                     ["cup", "cup", "mug"], np.stack([RECT, RECT + 5, RECT + 10]))
    out = tmp_path / "o.h5"
    proc = run_cli("encode", davis346_aedat4, out, "--window-ms", "10", "--stride-ms", "5",
                   "--channels", "lif,frequency", "--lif-threshold", "1.5", "--lif-reset-radius",
                   "1", "--labels", csv, "--label-tolerance-ms", "7.5")
    assert proc.returncode == 0, proc.stderr
    assert "frames" in proc.stdout and "labelled" in proc.stdout
    cfg = EncoderConfig(window_us=10_000, stride_us=5_000, channels=("lif", "frequency"),
                        lif_threshold=1.5, lif_reset_radius=1)
    want = encode_events(read_events(davis346_aedat4), cfg)
    with h5py.File(out) as f:
        np.testing.assert_array_equal(f["frames"][:], want[0])
        assert list(f.attrs["channels"]) == ["lif", "frequency"]
        assert f.attrs["label_tolerance_us"] == 7_500
        te = f["t_end_us"][:] - t_first
        cls = f["labels/class_id"][:]
        classes = list(f.attrs["classes"])
        offsets = f["labels/grasp_offsets"][:]
        for i, end in enumerate(te):
            if 30_000 <= end <= 37_500:
                assert classes[cls[i]] == "cup" and offsets[i + 1] - offsets[i] == 2
                np.testing.assert_allclose(f["labels/bbox"][i], [100, 50, 140, 80])
            elif 90_000 <= end <= 97_500:
                assert classes[cls[i]] == "mug" and offsets[i + 1] - offsets[i] == 1
                np.testing.assert_allclose(f["labels/grasps"][offsets[i]], RECT + 10)
            else:
                assert cls[i] == -1 and offsets[i + 1] == offsets[i]
        assert (cls >= 0).sum() == 4


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_labels_beside_the_recording_are_found(tmp_path):
    rec = tmp_path / "take.npy"
    ev = make_recording(rec, 1)
    write_labels_csv(tmp_path / "take.csv", np.array([ev.t[0] + 50_000]), ["box"], RECT[None])
    out = tmp_path / "o.h5"
    run_cli("encode", rec, out, "--quiet", check=True)
    assert read_meta(out).n_labelled == 1
    run_cli("encode", rec, out, "--quiet", "--no-labels", "--force", check=True)
    assert read_meta(out).n_labelled == 0


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_directory_input_in_parallel_is_identical(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    evs = {}
    for name, seed, fmt in (("b_take", 2, "aedat4"), ("a_take", 3, "npy"), ("c_take", 4, "aedat")):
        evs[name] = make_recording(data / f"{name}.{fmt}", seed, t_first=seed * 10**6)
    (data / "notes.txt").write_text("not a recording")
    (data / "classes.txt").write_text("mug\ncup\n")
    write_labels_csv(data / "c_take.csv", np.array([4 * 10**6 + 40_000]), ["cup"], RECT[None])
    write_labels_csv(data / "a_take.csv", np.array([3 * 10**6 + 20_000]), ["mug"], RECT[None])
    outs = []
    for jobs in (1, 3, None):  # None: the default, one process per usable core
        out = tmp_path / f"o{jobs}.h5"
        run_cli("encode", data, out, *(["--jobs", jobs] if jobs else []), "--quiet", check=True)
        outs.append(out)
    with h5py.File(outs[0]) as f1, h5py.File(outs[1]) as f3, h5py.File(outs[2]) as fd:
        for key in ("frames", "t_start_us", "t_end_us", "recording", "labels/class_id",
                    "labels/bbox", "labels/grasps", "labels/grasp_offsets"):
            np.testing.assert_array_equal(f1[key][:], f3[key][:])
            np.testing.assert_array_equal(f1[key][:], fd[key][:])
        assert [os.path.basename(s) for s in f1.attrs["sources"]] == \
            ["a_take.npy", "b_take.aedat4", "c_take.aedat"]
        assert list(f1.attrs["classes"]) == ["mug", "cup"]
        rec = f1["recording"][:]
        n = [encode_events(evs[k], EncoderConfig())[0].shape[0] for k in ("a_take", "b_take", "c_take")]
        assert np.bincount(rec).tolist() == n
        np.testing.assert_array_equal(f1["frames"][:n[0]], encode_events(evs["a_take"], EncoderConfig())[0])
        cls = f1["labels/class_id"][:]
        assert sorted(set(cls[rec == 0]) - {-1}) == [0] and sorted(set(cls[rec == 2]) - {-1}) == [1]
        assert (cls[rec == 1] == -1).all()
        for i in range(0, len(rec), 5):  # workers' chunks are copied compressed, as stored
            assert f1["frames"].id.read_direct_chunk((i, 0, 0, 0)) == \
                f3["frames"].id.read_direct_chunk((i, 0, 0, 0))


def _datasets(path) -> dict[str, np.ndarray]:
    keys = ("frames", "t_start_us", "t_end_us", "recording", "labels/class_id", "labels/bbox")
    with h5py.File(path) as f:
        return {k: f[k][:] for k in keys} | {"sources": np.array(f.attrs["sources"])}


def _damage(path) -> None:
    """Move the last event of a .npy recording outside the 346 x 260 sensor (an error found
    while encoding, not when the file is opened)."""
    events = np.load(path, mmap_mode="r+")
    events["x"][-1] = 400
    events.flush()


def _resumed(proc) -> int:
    """The count in the summary line's "(N resumed from an interrupted run)", else 0."""
    line = proc.stdout.strip().splitlines()[-1]
    return int(line.split(" resumed from")[0].rsplit("(", 1)[1]) if " resumed from" in line else 0


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
@pytest.mark.parametrize("jobs", ["1", "2"])
def test_an_interrupted_directory_encode_resumes(tmp_path, jobs):
    """A run that stops at a damaged recording keeps the finished ones; the same command run
    again takes them as they are and encodes only the rest, with the output of a clean run."""
    from evgrasp.encode.encode_file import parts_dir

    data = tmp_path / "data"
    data.mkdir()
    for name, seed in (("a", 1), ("b", 2), ("c", 3), ("d", 4)):
        make_recording(data / f"{name}.npy", seed, t_first=seed * 10**6)
    clean = tmp_path / "clean.h5"
    run_cli("encode", data, clean, "--jobs", jobs, check=True)
    assert not parts_dir(clean).exists()

    good = (data / "c.npy").read_bytes()
    _damage(data / "c.npy")
    out = tmp_path / "o.h5"
    assert_clean_error(run_cli("encode", data, out, "--jobs", jobs), "c.npy", "outside")
    assert not out.exists()
    kept = sorted(parts_dir(out).glob("*.h5"))
    assert len(kept) >= 2  # a and b at least (with 2 jobs d may be finished too)

    (data / "c.npy").write_bytes(good)
    again = run_cli("encode", data, out, "--jobs", jobs, check=True)
    assert _resumed(again) == len(kept)
    assert not parts_dir(out).exists()
    got, want = _datasets(out), _datasets(clean)
    for key in want:
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_resumed_parts_must_match_the_recording_and_the_settings(tmp_path):
    from evgrasp.encode.encode_file import parts_dir

    data = tmp_path / "data"
    data.mkdir()
    make_recording(data / "a.npy", 1)
    make_recording(data / "b.npy", 2, t_first=10**6)
    make_recording(data / "z.npy", 3)
    _damage(data / "z.npy")
    out = tmp_path / "o.h5"
    assert_clean_error(run_cli("encode", data, out, "--jobs", "1"), "z.npy")
    assert len(list(parts_dir(out).glob("*.h5"))) == 2
    (data / "z.npy").unlink()
    (data / "z.npy.json").unlink()
    new_a = make_recording(data / "a.npy", 5)  # a changed since its part was made
    again = run_cli("encode", data, out, "--window-ms", "10", "--jobs", "1", check=True)
    assert _resumed(again) == 0  # other settings: no part fits
    with h5py.File(out) as f:
        rec = f["recording"][:]
        np.testing.assert_array_equal(f["frames"][:][rec == 0],
                                      encode_events(new_a, EncoderConfig(window_us=10_000))[0])
    assert not parts_dir(out).exists()


def test_chunk_size_does_not_change_the_output(tmp_path, davis346_aedat4):
    a = encode_file(davis346_aedat4, tmp_path / "a.h5", chunk_events=7_777)
    b = encode_file(davis346_aedat4, tmp_path / "b.h5", chunk_events=1_000_000)
    assert a.n_events == b.n_events == 117_667 and a.n_frames == b.n_frames == 7
    with h5py.File(tmp_path / "a.h5") as fa, h5py.File(tmp_path / "b.h5") as fb:
        np.testing.assert_array_equal(fa["frames"][:], fb["frames"][:])


# ---------------------------------------------------------------- bad input

def test_existing_output_is_refused(tmp_path, davis346_aedat4):
    out = tmp_path / "o.h5"
    out.write_bytes(b"keep me")
    assert_clean_error(run_cli("encode", davis346_aedat4, out), "already exists", "--force")
    assert out.read_bytes() == b"keep me"


@pytest.mark.parametrize(("options", "needle"), [
    (["--window-ms", "0"], "window must be positive"),
    (["--window-ms", "-5"], "window must be positive"),
    (["--stride-ms", "0"], "stride must be positive"),
    (["--window-ms", "0.0001"], "whole number of microseconds"),
    (["--channels", "frequency,edges"], "unknown channel 'edges'"),
    (["--channels", "sae,sae"], "channel given twice"),
    (["--lif-reset-radius", "-1"], "reset radius"),
    (["--jobs", "0"], "--jobs"),
])
def test_bad_options(tmp_path, davis346_aedat4, options, needle):
    out = tmp_path / "o.h5"
    assert_clean_error(run_cli("encode", davis346_aedat4, out, *options), needle)
    assert not out.exists()


@pytest.mark.parametrize(("content", "needle"), [
    ("t,class,x1,y1,x2,y2,x3,y3,x4,y4\n", "row 1: header"),
    ("t_us,class,x1,y1,x2,y2,x3,y3,x4,y4\n5,cup,1,2,3,4,5,6,7,8\n9,cup,1,2,x,4,5,6,7,8\n",
     "row 3: a corner is not a number"),
    ("t_us,class,x1,y1,x2,y2,x3,y3,x4,y4\n5,cup,1,2,3,4,5,6,7,900\n", "row 2: rectangle outside"),
])
def test_bad_labels_csv(tmp_path, davis346_aedat4, content, needle):
    csv = tmp_path / "bad.csv"
    csv.write_text(content)
    out = tmp_path / "o.h5"
    assert_clean_error(run_cli("encode", davis346_aedat4, out, "--labels", csv), "bad.csv", needle)
    assert not out.exists() and not list(tmp_path.glob(".o.h5*"))


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_missing_or_unknown_inputs(tmp_path):
    out = tmp_path / "o.h5"
    assert_clean_error(run_cli("encode", tmp_path / "none.aedat4", out), "none.aedat4", "no such file")
    (tmp_path / "junk.aedat4").write_bytes(b"hello world")
    assert_clean_error(run_cli("encode", tmp_path / "junk.aedat4", out), "junk.aedat4")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_clean_error(run_cli("encode", empty, out), "no recordings")
    assert_clean_error(run_cli("encode", empty, out, "--labels", tmp_path / "x.csv"), "--labels")
    assert not out.exists()


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_directory_with_unlisted_class_or_mixed_sensors(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    make_recording(data / "a.npy", 1)
    (data / "classes.txt").write_text("mug\n")
    write_labels_csv(data / "a.csv", np.array([50_000]), ["cup"], RECT[None])
    out = tmp_path / "o.h5"
    assert_clean_error(run_cli("encode", data, out), "a.csv", "'cup' is not in classes.txt")
    (data / "a.csv").unlink()
    small = Events(np.arange(10), np.zeros(10), np.zeros(10), np.ones(10), (320, 240))
    write_recording(data / "b.npy", small, small.sensor_size)
    assert_clean_error(run_cli("encode", data, out, "--jobs", "2"), "b.npy", "320 x 240")
    assert not out.exists()


def test_prefetch_keeps_order_errors_and_stops_early() -> None:
    """The read-ahead thread behind encode: items in order, the reader's error at its place,
    and a consumer that stops early stops the producer (its cleanup runs)."""
    from evgrasp.errors import EvgraspError
    from evgrasp.utils import prefetch

    assert list(prefetch(iter(range(100)), depth=3)) == list(range(100))

    def failing():
        yield 1
        yield 2
        raise EvgraspError("rec.aedat4: byte 99: corrupt packet")

    got = []
    with pytest.raises(EvgraspError, match="byte 99"):
        for item in prefetch(failing()):
            got.append(item)
    assert got == [1, 2]

    closed = []

    def endless():
        try:
            n = 0
            while True:
                yield n
                n += 1
        finally:
            closed.append(True)

    gen = prefetch(endless(), depth=2)
    assert [next(gen) for _ in range(5)] == [0, 1, 2, 3, 4]
    gen.close()
    assert closed == [True]
