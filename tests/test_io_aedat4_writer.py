"""Our AEDAT 4.0 writer, checked against the real readers: dv-processing and the aedat package."""

from __future__ import annotations

import struct
import xml.etree.ElementTree as ET
from pathlib import Path

import aedat
import dv_processing as dv
import lz4.frame
import numpy as np
import pytest

from evgrasp.errors import EvgraspError
from evgrasp.events import Events
from evgrasp.io import open_recording, read_events, write_recording
from evgrasp.io.aedat4 import PACKET_EVENTS, write_aedat4

SIZE = (346, 260)
CAMERA = "DAVIS346_00000499"


def make_events(n: int, seed: int = 0, t0: int = 1_633_953_690_975_950) -> Events:
    rng = np.random.default_rng(seed)
    t = t0 + np.cumsum(rng.integers(0, 40, n))  # repeated timestamps included
    return Events(t, rng.integers(0, SIZE[0], n), rng.integers(0, SIZE[1], n),
                  rng.integers(0, 2, n), SIZE, CAMERA)


def dv_read(path: Path) -> tuple[dv.io.MonoCameraRecording, np.ndarray]:
    rec = dv.io.MonoCameraRecording(str(path))
    parts = []
    while (batch := rec.getNextEventBatch()) is not None:
        parts.append(batch.numpy().copy())
    return rec, (np.concatenate(parts) if parts else np.zeros(0, parts_dtype()))


def parts_dtype() -> np.dtype:
    store = dv.EventStore()
    store.push_back(0, 0, 0, True)
    return store.numpy().dtype


def assert_dv_equal(path: Path, ev: Events) -> dv.io.MonoCameraRecording:
    rec, got = dv_read(path)
    assert rec.getEventResolution() == ev.sensor_size
    assert rec.getCameraName() == ev.camera
    assert len(got) == len(ev)
    np.testing.assert_array_equal(got["timestamp"], ev.t)
    np.testing.assert_array_equal(got["x"], ev.x)
    np.testing.assert_array_equal(got["y"], ev.y)
    np.testing.assert_array_equal(got["polarity"].astype(np.uint8), ev.p != 0)
    return rec


def aedat_events(path: Path) -> tuple[dict, list[np.ndarray]]:
    decoder = aedat.Decoder(str(path))
    return decoder.id_to_stream(), [p["events"] for p in decoder if "events" in p]


def dv_reference(path: Path, ev: Events) -> None:
    """The same events written by dv-processing's own MonoCameraWriter (one packet)."""
    config = dv.io.MonoCameraWriter.EventOnlyConfig(ev.camera, ev.sensor_size)
    writer = dv.io.MonoCameraWriter(str(path), config)
    store = dv.EventStore()
    for event in zip(ev.t.tolist(), ev.x.tolist(), ev.y.tolist(), (ev.p != 0).tolist(),
                     strict=True):
        store.push_back(event)
    writer.writeEvents(store)
    del writer


def io_header(path: Path) -> tuple[bytes, int, int, str]:
    """(raw IOHeader, compression, dataTablePosition, infoNode) read by hand."""
    data = path.read_bytes()
    assert data.startswith(b"#!AER-DAT4.0\r\n")
    size = struct.unpack_from("<I", data, 14)[0]
    head = data[18:18 + size]
    assert head[4:8] == b"IOHE"
    root = struct.unpack_from("<I", head, 0)[0]
    vtable = root - struct.unpack_from("<i", head, root)[0]
    f_comp, f_pos, f_info = struct.unpack_from("<3H", head, vtable + 4)
    at = root + f_info
    at += struct.unpack_from("<I", head, at)[0]
    text = head[at + 4:at + 4 + struct.unpack_from("<I", head, at)[0]].decode()
    return (head, struct.unpack_from("<i", head, root + f_comp)[0],
            struct.unpack_from("<q", head, root + f_pos)[0], text)


def first_packet(path: Path) -> bytes:
    data = path.read_bytes()
    start = 18 + struct.unpack_from("<I", data, 14)[0]
    stream, size = struct.unpack_from("<ii", data, start)
    assert stream == 0
    return lz4.frame.decompress(data[start + 8:start + 8 + size])


def test_small_file_matches_dv_processing_layout(tmp_path):
    ev = make_events(5)
    ours, theirs = tmp_path / "ours.aedat4", tmp_path / "dv.aedat4"
    assert write_recording(ours, ev, SIZE, CAMERA) == 5
    dv_reference(theirs, ev)
    rec = assert_dv_equal(ours, ev)
    assert rec.getTimeRange() == dv.io.MonoCameraRecording(str(theirs)).getTimeRange()
    assert rec.getTimeRange() == (int(ev.t[0]), int(ev.t[-1]))
    # the EventPacket flatbuffer is byte for byte the one dv-processing builds
    assert first_packet(ours) == first_packet(theirs)
    head, comp, pos, text = io_header(ours)
    ref_head, ref_comp, ref_pos, ref_text = io_header(theirs)
    assert comp == ref_comp == 1  # LZ4
    assert head[:36] == ref_head[:36]  # same table layout up to dataTablePosition
    assert 0 < pos < ours.stat().st_size
    ours_xml, ref_xml = ET.fromstring(text), ET.fromstring(ref_text)
    assert [(n.tag, n.attrib) for n in ours_xml.iter()] == [(n.tag, n.attrib)
                                                             for n in ref_xml.iter()]
    values = {a.get("key"): a.text for a in ours_xml.iter("attr")}
    ref_values = {a.get("key"): a.text for a in ref_xml.iter("attr")}
    differ = {k for k in values if values[k] != ref_values[k]}
    assert differ <= {"originalModuleName", "typeDescription"}
    assert (values["sizeX"], values["sizeY"], values["source"]) == ("346", "260", CAMERA)


def test_empty_input_gives_a_readable_file(tmp_path):
    path = tmp_path / "empty.aedat4"
    assert write_recording(path, [], SIZE, CAMERA) == 0
    rec = assert_dv_equal(path, Events.empty(SIZE, CAMERA))
    assert rec.getTimeRange()[0] > rec.getTimeRange()[1]  # dv-processing's "no data"
    streams, packets = aedat_events(path)
    assert streams[0]["width"] == 346 and streams[0]["height"] == 260
    assert packets == []
    ours = open_recording(path)
    assert ours.sensor_size == SIZE and ours.camera == CAMERA
    assert len(read_events(path)) == 0


def test_one_event(tmp_path):
    ev = make_events(1)
    path = tmp_path / "one.aedat4"
    assert write_recording(path, ev, SIZE, CAMERA) == 1
    rec = assert_dv_equal(path, ev)
    assert rec.getTimeRange() == (int(ev.t[0]), int(ev.t[0]))


def test_many_packets_seek_and_all_readers(tmp_path):
    n = 3 * PACKET_EVENTS + 1234
    ev = make_events(n, seed=1)
    path = tmp_path / "many.aedat4"
    # chunk sizes that do not line up with the packets
    chunks = [ev[i:i + 10_007] for i in range(0, n, 10_007)]
    assert write_recording(path, chunks, SIZE, CAMERA) == n
    rec = assert_dv_equal(path, ev)
    assert rec.getTimeRange() == (int(ev.t[0]), int(ev.t[-1]))
    # seeking by time goes through the data table
    for a, b in [(ev.t[100], ev.t[40_000]), (ev.t[2 * PACKET_EVENTS + 5], ev.t[-1] + 1),
                 (ev.t[0], ev.t[1])]:
        batch = rec.getEventsTimeRange(int(a), int(b))
        want = ev.slice_time(int(a), int(b))
        got = batch.numpy()
        assert len(got) == len(want)
        np.testing.assert_array_equal(got["timestamp"], want.t)
        np.testing.assert_array_equal(got["x"], want.x)
    streams, packets = aedat_events(path)
    assert streams[0]["type"] == "events"
    assert [len(p) for p in packets] == [PACKET_EVENTS] * 3 + [1234]
    got = np.concatenate(packets)
    np.testing.assert_array_equal(got["t"].astype(np.int64), ev.t)
    np.testing.assert_array_equal(got["x"].astype(np.int16), ev.x)
    np.testing.assert_array_equal(got["y"].astype(np.int16), ev.y)
    np.testing.assert_array_equal(got["on"], ev.p != 0)
    back = read_events(path)
    np.testing.assert_array_equal(back.to_structured(), ev.to_structured())


def test_polarity_on_and_off(tmp_path):
    ev = make_events(2000, seed=2)
    ev = Events(ev.t, ev.x, ev.y, np.where(np.arange(2000) % 3 == 0, 1, 0), SIZE, CAMERA)
    path = tmp_path / "pol.aedat4"
    write_recording(path, ev, SIZE, CAMERA)
    _, got = dv_read(path)
    assert int(got["polarity"].sum()) == int(ev.p.sum()) == 667
    np.testing.assert_array_equal(read_events(path).p, ev.p)


def test_same_events_same_bytes_whatever_the_chunking(tmp_path):
    ev = make_events(PACKET_EVENTS + 77, seed=3)
    a, b = tmp_path / "a.aedat4", tmp_path / "b.aedat4"
    write_recording(a, ev, SIZE, CAMERA)
    write_recording(b, [ev[:1], ev[1:5000], ev[5000:5000], ev[5000:]], SIZE, CAMERA)
    assert a.read_bytes() == b.read_bytes()


def test_camera_name_is_escaped_and_empty_name_defaults(tmp_path):
    ev = make_events(10)
    odd = Events(ev.t, ev.x, ev.y, ev.p, (640, 480), 'cam <"&"> 1')
    path = tmp_path / "odd.aedat4"
    write_recording(path, odd, odd.sensor_size, odd.camera)
    assert_dv_equal(path, odd)
    write_recording(path, ev, SIZE, "")
    assert dv.io.MonoCameraRecording(str(path)).getCameraName() == "evgrasp"


def test_real_davis346_round_trip(davis346_aedat4, tmp_path):
    original = read_events(davis346_aedat4)
    path = tmp_path / "copy.aedat4"
    rec = open_recording(davis346_aedat4)
    assert write_recording(path, rec.chunks(max_events=20_000), rec.sensor_size,
                           rec.camera) == 117_667
    _, ref = dv_read(Path(davis346_aedat4))
    _, got = dv_read(path)
    np.testing.assert_array_equal(got, ref)
    reread = assert_dv_equal(path, original)
    assert reread.getCameraName() == "DAVIS346_00000104"
    assert reread.getTimeRange() == (1633953690975950, 1633953691105949)
    np.testing.assert_array_equal(read_events(path).to_structured(), original.to_structured())


def test_backwards_timestamps_refused_and_nothing_left(tmp_path):
    ev = make_events(100)
    back = Events(ev.t[::-1], ev.x, ev.y, ev.p, SIZE, CAMERA)
    with pytest.raises(EvgraspError, match="non-decreasing"):
        write_recording(tmp_path / "b.aedat4", back, SIZE, CAMERA)
    with pytest.raises(EvgraspError, match="non-decreasing"):  # across chunks
        write_aedat4(tmp_path / "c.aedat4", [ev[50:], ev[:50]], SIZE, CAMERA)
    assert list(tmp_path.iterdir()) == []


def test_interrupted_write_leaves_nothing(tmp_path):
    ev = make_events(2 * PACKET_EVENTS)

    def chunks():
        yield ev[:PACKET_EVENTS + 10]
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        write_aedat4(tmp_path / "i.aedat4", chunks(), SIZE, CAMERA)
    with pytest.raises(KeyboardInterrupt):
        write_recording(tmp_path / "j.aedat4", chunks(), SIZE, CAMERA)
    assert list(tmp_path.iterdir()) == []


def test_dv_processing_seeks_by_our_data_table(tmp_path):
    """Moving one packet's time span in the FileDataTable hides it from a time-range query."""
    ev = make_events(2 * PACKET_EVENTS + 5, seed=4)
    path = tmp_path / "t.aedat4"
    write_recording(path, ev, SIZE, CAMERA)
    _, _, pos, _ = io_header(path)
    data = path.read_bytes()
    table = bytearray(lz4.frame.decompress(data[pos:]))
    assert table[8:12] == b"FTAB"
    n = struct.unpack_from("<I", table, 28)[0]
    starts = [32 + 4 * i + struct.unpack_from("<I", table, 32 + 4 * i)[0] for i in range(n)]
    rows = [struct.unpack_from("<iiiqqqq", table, at) for at in starts]
    assert [r[1:] for r in rows] == [  # stream 0, size, byte offset, events, first/last t
        (0, rows[0][2], 846, PACKET_EVENTS, ev.t[0], ev.t[PACKET_EVENTS - 1]),
        (0, rows[1][2], 846 + rows[0][2] + 8, PACKET_EVENTS, ev.t[PACKET_EVENTS],
         ev.t[2 * PACKET_EVENTS - 1]),
        (0, rows[2][2], 846 + rows[0][2] + rows[1][2] + 16, 5, ev.t[2 * PACKET_EVENTS],
         ev.t[-1])]
    a, b = int(ev.t[PACKET_EVENTS + 100]), int(ev.t[PACKET_EVENTS + 200])
    assert len(dv.io.MonoCameraRecording(str(path)).getEventsTimeRange(a, b).numpy()) == 100
    struct.pack_into("<qq", table, starts[1] + 28, 0, 1)
    moved = tmp_path / "moved.aedat4"
    moved.write_bytes(data[:pos] + lz4.frame.compress(bytes(table)))
    assert len(dv.io.MonoCameraRecording(str(moved)).getEventsTimeRange(a, b).numpy()) == 0
