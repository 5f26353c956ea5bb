"""The real recordings of ../shared/data: counts, sizes and timestamps of its README."""

from __future__ import annotations

import numpy as np
import pytest

from evgrasp.events import Events
from evgrasp.io import open_recording, read_events, write_recording


def test_davis346_aedat4_matches_readme(davis346_aedat4):
    rec = open_recording(davis346_aedat4)
    assert rec.format == "aedat4"
    assert rec.camera == "DAVIS346_00000104"
    assert rec.sensor_size == (346, 260)
    events = read_events(davis346_aedat4)
    assert len(events) == 117_667
    assert events.t[0] == 1633953690975950 and events.t[-1] == 1633953691105949
    assert round(100 * events.p.mean(), 1) == 61.5
    assert np.all(np.diff(events.t) >= 0)


def test_dvxplorer_size_comes_from_the_file(dvxplorer_aedat4):
    rec = open_recording(dvxplorer_aedat4)
    assert (rec.format, rec.camera, rec.sensor_size) == ("aedat4", "DVXplorer_DXB00010", (320, 240))
    events = read_events(dvxplorer_aedat4)
    assert len(events) == 111_954
    assert events.t[0] == 1605537493718345 and events.t[-1] == 1605537494308262
    # README says 49.2 %; the exact share is 55,023 / 111,954 = 49.148 %
    assert abs(100 * events.p.mean() - 49.2) < 0.1
    assert events.x.max() < 320 and events.y.max() < 240


def test_header_only_aedat2_reads_zero_events(davis346_header_only):
    rec = open_recording(davis346_header_only)
    assert rec.format == "aedat2" and rec.sensor_size == (346, 260)
    assert rec.camera == "Davis346red"
    assert list(rec.chunks()) == []
    assert len(read_events(davis346_header_only)) == 0
    assert rec.stats["events"] == 0 and rec.stats["dropped_bytes"] == 0


def test_our_aedat4_equals_dv_processing_event_for_event(davis346_aedat4, dvxplorer_aedat4):
    import dv_processing as dv

    for path in (davis346_aedat4, dvxplorer_aedat4):
        reader = dv.io.MonoCameraRecording(str(path))
        parts = []
        while (batch := reader.getNextEventBatch()) is not None:
            parts.append(batch.numpy())
        theirs = np.concatenate(parts)
        ours = read_events(path)
        assert len(ours) == len(theirs)
        assert np.array_equal(ours.t, theirs["timestamp"])
        assert np.array_equal(ours.x, theirs["x"]) and np.array_equal(ours.y, theirs["y"])
        assert np.array_equal(ours.p, theirs["polarity"].astype(np.uint8))


def test_round_trip_4_to_2_to_3_to_4_is_identical(davis346_aedat4, tmp_path):
    original = read_events(davis346_aedat4)
    rec = open_recording(davis346_aedat4)
    chain = [tmp_path / "a.aedat", tmp_path / "b.aedat3", tmp_path / "c.aedat4",
             tmp_path / "d.npy"]
    for target in chain:
        write_recording(target, rec.chunks(max_events=20_000), rec.sensor_size, rec.camera)
        rec = open_recording(target)
        assert rec.camera == "DAVIS346_00000104" and rec.sensor_size == (346, 260)
        assert read_events(target).equals(original), target.name
    assert [open_recording(p).format for p in chain] == ["aedat2", "aedat3", "aedat4", "npy"]


@pytest.mark.parametrize("ext", ["aedat", "aedat3", "aedat4", "npy"])
def test_chunks_are_bounded_and_reiterable(dvxplorer_aedat4, tmp_path, ext):
    original = read_events(dvxplorer_aedat4)
    path = tmp_path / f"rec.{ext}"
    write_recording(path, original, original.sensor_size, "DVXplorer_DXB00010")
    rec = open_recording(path)
    for _ in range(2):  # each call starts from the first event again
        sizes = [len(c) for c in rec.chunks(max_events=7_000)]
        assert max(sizes) <= 7_000 and sum(sizes) == len(original)
        assert rec.stats["events"] == len(original)
    assert Events.concat(rec.chunks(7_000)).equals(original)
