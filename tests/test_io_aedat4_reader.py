"""Our own AEDAT 4.0 reader, checked event for event against dv-processing (the oracle)."""

from __future__ import annotations

import struct
import warnings
from pathlib import Path

import dv_processing as dv
import lz4.frame
import numpy as np
import pytest
from conftest import assert_clean_error, read_or_refuse, run_cli

from evgrasp.errors import FormatError
from evgrasp.events import Events
from evgrasp.io import RecoveryWarning, open_recording, read_events, write_recording
from evgrasp.io import _aedat4_format as fmt
from evgrasp.io.aedat4 import PACKET_EVENTS, Aedat4Recording, _decompressor

SIZE = (346, 260)
HEADER_END = 3126  # davis346_aestream.aedat4: magic line, int32 size, 3108-byte IOHeader


def dv_events(path: Path) -> np.ndarray:
    """All events of the file's event stream as dv-processing reads them."""
    rec = dv.io.MonoCameraRecording(str(path))
    parts = []
    while (batch := rec.getNextEventBatch()) is not None:
        parts.append(batch.numpy().copy())
    return np.concatenate(parts)


def assert_same(ours: Events, theirs: np.ndarray) -> None:
    assert len(ours) == len(theirs)
    np.testing.assert_array_equal(ours.t, theirs["timestamp"])
    np.testing.assert_array_equal(ours.x, theirs["x"])
    np.testing.assert_array_equal(ours.y, theirs["y"])
    np.testing.assert_array_equal(ours.p, theirs["polarity"].astype(np.uint8))


def packets(data: bytes) -> list[tuple[int, int, int]]:
    """(offset, stream id, size) of each packet, walked by hand up to the data table."""
    start = 18 + struct.unpack_from("<I", data, 14)[0]
    table = struct.unpack_from("<q", data, 18 + 24 + 12)[0]  # root at 24, field at 12 (both files)
    out, pos = [], start
    while pos < table:
        stream, size = struct.unpack_from("<ii", data, pos)
        out.append((pos, stream, size))
        pos += 8 + size
    return out


def make_events(n: int, seed: int = 0, size: tuple[int, int] = SIZE) -> Events:
    rng = np.random.default_rng(seed)
    t = 1_700_000_000_000_000 + np.cumsum(rng.integers(0, 30, n))
    return Events(t, rng.integers(0, size[0], n), rng.integers(0, size[1], n),
                  rng.integers(0, 2, n), size, "cam")


def craft(path: Path, blocks: list[tuple[int, Events | bytes]], compression: int = 1,
          table: bool = True) -> list[int]:
    """An AEDAT 4.0 file made packet by packet (stream id, events or raw body); the packet
    offsets. Used for what our writer refuses to write (steps back in time, other streams)."""
    info = fmt.info_xml(SIZE, "cam", "test")
    out = bytearray(fmt.MAGIC_LINE + fmt.io_header(info, -1, compression))
    offsets = []
    for stream, block in blocks:
        if isinstance(block, Events):
            records = np.zeros(len(block), fmt.EVENT_STRUCT)
            records["t"], records["x"], records["y"], records["p"] = \
                block.t, block.x, block.y, block.p
            block = fmt.event_packet_head(len(records)) + records.tobytes()
            block = lz4.frame.compress(block) if compression else block
        offsets.append(len(out))
        out += struct.pack("<ii", stream, len(block)) + block
    if table:
        position = len(out)
        out += lz4.frame.compress(fmt.data_table([]))
        header = fmt.io_header(info, position, compression)  # same length as the -1 one
        out[len(fmt.MAGIC_LINE):len(fmt.MAGIC_LINE) + len(header)] = header
    path.write_bytes(bytes(out))
    return offsets


@pytest.fixture(params=["one_packet", "default"])
def group_bytes(request, monkeypatch):
    """Packets are decoded in groups of about GROUP_BYTES compressed bytes per thread; with
    ``one_packet`` every packet is a group of its own, so steps and errors cross groups."""
    from evgrasp.io import aedat4

    if request.param == "one_packet":
        monkeypatch.setattr(aedat4, "GROUP_BYTES", 1)
    return request.param


# event for event against dv-processing -------------------------------------------------

@pytest.mark.parametrize("threads", [1, 3])
def test_real_files_equal_dv_processing(davis346_aedat4, dvxplorer_aedat4, threads, group_bytes):
    for path, n_other in ((davis346_aedat4, 27), (dvxplorer_aedat4, 59)):
        theirs = dv_events(path)
        rec = Aedat4Recording(path, threads=threads)
        for max_events in (7, 1000, 10**12):
            chunks = list(rec.chunks(max_events))
            assert all(0 < len(c) <= max_events for c in chunks)
            assert_same(Events.concat(chunks), theirs)
            assert rec.stats["events"] == len(theirs) and rec.stats["backwards_steps"] == 0
        # frames, IMU and trigger packets are skipped unread
        other = [p for p in packets(path.read_bytes()) if p[1] != 0]
        assert rec.stats["skipped_other_streams"] == len(other) == n_other


def test_our_writers_files(tmp_path):
    ev = make_events(2 * PACKET_EVENTS + 777, seed=1)
    path = tmp_path / "w.aedat4"
    write_recording(path, ev, SIZE, "cam")
    assert_same(read_events(path), dv_events(path))
    assert read_events(path).equals(ev)


@pytest.mark.parametrize("compression", ["LZ4", "LZ4_HIGH", "NONE", "ZSTD"])
def test_dv_processing_writer_with_frames_imu_and_triggers(tmp_path, compression):
    config = dv.io.MonoCameraWriter.DAVISConfig("DAVIS346_TEST", SIZE)
    config.compression = getattr(dv.CompressionType, compression)
    path = tmp_path / f"davis_{compression}.aedat4"
    writer = dv.io.MonoCameraWriter(str(path), config)
    ev = make_events(3000, seed=2)
    for k in range(6):  # interleaved packets of every stream
        part = ev[500 * k:500 * (k + 1)]
        store = dv.EventStore()
        for e in zip(part.t.tolist(), part.x.tolist(), part.y.tolist(), (part.p != 0).tolist(),
                     strict=True):
            store.push_back(e)
        writer.writeEvents(store)
        t = int(part.t[-1])
        writer.writeFrame(dv.Frame(t, np.full((SIZE[1], SIZE[0]), 10 * k, np.uint8)))
        writer.writeImu(dv.IMU(t, 25.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        writer.writeTrigger(dv.Trigger(t, dv.TriggerType.EXTERNAL_SIGNAL_RISING_EDGE))
    del writer
    rec = open_recording(path)
    assert (rec.camera, rec.sensor_size, rec.compression) == ("DAVIS346_TEST", SIZE, compression)
    got = Events.concat(rec.chunks(max_events=999))
    assert_same(got, dv_events(path))
    assert got.equals(ev)
    if _decompressor(rec.header.compression) is not None:  # ZSTD: only with zstandard
        assert rec.stats["skipped_other_streams"] >= 6


def test_chunking_does_not_change_the_events(tmp_path, group_bytes):
    ev = make_events(300, seed=3)
    path = tmp_path / "c.aedat4"
    craft(path, [(0, ev[:100]), (1, b"other stream"), (0, ev[100:101]), (0, ev[101:])])
    rec = open_recording(path)
    for max_events in (1, 7, 1000, 10**12):
        sizes = [len(c) for c in rec.chunks(max_events)]
        assert sum(sizes) == 300 and 0 < min(sizes) and max(sizes) <= max_events
        if group_bytes == "default":  # one group: chunks of exactly max_events but the last
            assert sizes[:-1] == [max_events] * (len(sizes) - 1)
        assert Events.concat(rec.chunks(max_events)).equals(ev)
        assert rec.stats["events"] == 300 and rec.stats["skipped_other_streams"] == 1


# time order and coordinates -------------------------------------------------------------

def test_backwards_steps_counted_within_and_across_packets(tmp_path, group_bytes):
    t = np.array([100, 200, 150, 300, 290, 400, 395, 500])
    ev = Events(t, [1] * 8, [2] * 8, [1, 0] * 4, SIZE)
    path = tmp_path / "b.aedat4"
    craft(path, [(0, ev[:4]), (0, ev[4:6]), (0, ev[6:])])  # 300 -> 290 and 400 -> 395 cross
    for threads in (1, 2):
        rec = Aedat4Recording(path, threads=threads)
        for max_events in (1, 3, 100):
            assert Events.concat(rec.chunks(max_events)).equals(ev)
            assert rec.stats["backwards_steps"] == 3 and rec.stats["max_backwards_us"] == 50
    big = Events(np.array([5_000_000, 6_000_000, 1_000]), [1] * 3, [1] * 3, [0] * 3, SIZE)
    offsets = craft(path, [(0, big[:2]), (0, big[2:])])
    with pytest.raises(FormatError, match="goes back by 5999000 us") as info:
        read_events(path)
    assert info.value.offset == offsets[1]


def test_coordinate_outside_the_sensor_names_the_packet(tmp_path, group_bytes):
    ev = make_events(50, seed=4)
    bad = Events(ev.t, np.where(np.arange(50) == 17, 346, ev.x), ev.y, ev.p, SIZE)
    for compression in (0, 1):
        path = tmp_path / f"o{compression}.aedat4"
        offsets = craft(path, [(0, ev), (0, bad)], compression=compression)
        with pytest.raises(FormatError, match=r"\(346, \d+\) is outside the 346x260 sensor "
                                              r"\(event 17 of the packet\)") as info:
            read_events(path)
        assert info.value.offset == offsets[1]


# damaged files ----------------------------------------------------------------------------

@pytest.mark.timeout(30)
def test_the_flip_that_hangs_dv_processing_is_one_clear_error(tmp_path, davis346_aedat4):
    data = bytearray(davis346_aedat4.read_bytes())
    data[4430] ^= 0xFF  # inside the first event packet (bytes 3226..80227)
    path = tmp_path / "flip.aedat4"
    path.write_bytes(bytes(data))
    with pytest.raises(FormatError, match="corrupt LZ4 event packet") as info:
        read_events(path)
    assert info.value.offset == 3226 and len(str(info.value).splitlines()) == 1


def test_truncated_at_several_points(tmp_path, group_bytes, davis346_aedat4):
    data = davis346_aedat4.read_bytes()
    full = read_events(davis346_aedat4)
    walk = packets(data)
    table = struct.unpack_from("<q", data, 18 + 24 + 12)[0]
    counts = {pos: struct.unpack_from("<I", lz4.frame.decompress(data[pos + 8:pos + 8 + size]),
                                      28)[0] for pos, stream, size in walk if stream == 0}
    ends = {pos: pos + 8 + size for pos, _, size in walk}
    for cut in (HEADER_END, HEADER_END + 5, 4430, 300_000, 700_001, table - 1, table):
        path = tmp_path / f"t{cut}.aedat4"
        path.write_bytes(data[:cut])
        rec = open_recording(path)
        with pytest.warns(RecoveryWarning) as caught:
            got = list(rec.chunks(50_000))
        want = sum(n for pos, n in counts.items() if ends[pos] <= cut)
        assert sum(map(len, got)) == want
        if got:
            assert Events.concat(got).equals(full[:want])
        assert len(caught) == 1
        message = str(caught[0].message)
        assert f"{path} (byte " in message
        if cut in ends or cut == table:  # whole packets: only the data table is gone
            assert "before its data table" in message and rec.stats["dropped_bytes"] == 0
        else:
            assert "ends inside a packet" in message and rec.stats["dropped_bytes"] > 0


@pytest.mark.parametrize("threads", [1, 2])
def test_the_first_damage_in_file_order_is_reported(tmp_path, group_bytes, threads):
    """A corrupt packet body and, two packets later, a damaged packet header: the packets are
    read ahead, but the error is the first one in the file, after the events before it."""
    ev = make_events(400, seed=8)
    path = tmp_path / "two.aedat4"
    offsets = craft(path, [(0, ev[k * 100:(k + 1) * 100]) for k in range(4)])
    data = bytearray(path.read_bytes())
    data[offsets[1] + 8 + 12] ^= 0xFF  # inside packet 1's LZ4 frame (after its header)
    struct.pack_into("<i", data, offsets[3] + 4, -5)  # packet 3's size
    path.write_bytes(bytes(data))
    got = []
    with pytest.raises(FormatError) as info:
        for chunk in Aedat4Recording(path, threads=threads).chunks(100):
            got.append(chunk)
    assert info.value.offset == offsets[1], str(info.value)
    assert Events.concat(got).equals(ev[:100])


def test_no_data_table_reads_to_the_end(tmp_path):
    ev = make_events(120, seed=5)
    path = tmp_path / "n.aedat4"
    craft(path, [(0, ev[:60]), (0, ev[60:])], table=False)  # as a DV recording still open
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_events(path).equals(ev)


def test_packet_running_into_the_data_table(tmp_path):
    path = tmp_path / "r.aedat4"
    craft(path, [(0, make_events(10))])
    data = bytearray(path.read_bytes())
    struct.pack_into("<i", data, 18 + struct.unpack_from("<I", data, 14)[0] + 4, 10_000)
    path.write_bytes(bytes(data))
    with pytest.raises(FormatError, match="runs past the data table"):
        read_events(path)


def test_damaged_header(tmp_path):
    path = tmp_path / "h.aedat4"
    write_recording(path, make_events(10), SIZE, "cam")
    data = path.read_bytes()

    def patch(at: int, kind: str, value: int) -> bytes:
        out = bytearray(data)
        struct.pack_into(kind, out, at, value)
        return bytes(out)

    text = data.index(b"<dv")
    # our writer's IOHeader (at byte 18): root table at 24, vtable at 14, infoNode at 48
    damaged = {
        "does not fit": patch(14, "<I", 1 << 30),
        "IOHeader table at byte": patch(18, "<I", 5000),
        "vtable of IOHeader table has a bad size 3": patch(18 + 14, "<H", 3),
        "unknown compression type 9": patch(18 + 24 + 4, "<i", 9),
        "infoNode of": patch(18 + 48, "<I", 1 << 20),
        "not valid XML": data[:text] + b"<dv\0\0\0" + data[text + 6:],
        "no event stream": data.replace(b">EVTS<", b">FRME<"),
        "does not give the sensor size": data.replace(b'key="sizeX"', b'key="sizeZ"'),
        "bad sensor size 0x260": data.replace(b'"int">346<', b'"int">0  <'),
    }
    for problem, bad in damaged.items():
        assert len(bad) == len(data) and bad != data, problem
        path.write_bytes(bad)
        with pytest.raises(FormatError, match=problem) as info:
            open_recording(path)
        assert len(str(info.value).splitlines()) == 1


def test_every_error_is_ours_never_a_crash(tmp_path, davis346_aedat4):
    # random flips over the whole first event packet, each one read to the end or refused
    data = davis346_aedat4.read_bytes()[:90_000]
    rng = np.random.default_rng(6)
    path = tmp_path / "x.aedat4"
    for at in rng.integers(HEADER_END, 90_000, 40):
        damaged = bytearray(data)
        damaged[int(at)] ^= 0xFF
        read_or_refuse(path, bytes(damaged))


def test_stopping_early_and_reading_again(tmp_path):
    ev = make_events(5 * PACKET_EVENTS, seed=7)
    path = tmp_path / "s.aedat4"
    write_recording(path, ev, SIZE, "cam")
    rec = Aedat4Recording(path, threads=2)
    first = next(iter(rec.chunks(1000)))  # the pool and its read-ahead are left behind
    assert first.equals(ev[:1000])
    chunks = rec.chunks(PACKET_EVENTS // 3)
    next(chunks)
    chunks.close()  # shuts the pool down
    assert Events.concat(rec.chunks(PACKET_EVENTS + 1)).equals(ev)
    assert Aedat4Recording(path, threads=1).threads == 1
    assert rec.stats["events"] == len(ev)


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_cli_one_line_for_the_flip_and_a_warning_for_a_cut(tmp_path, davis346_aedat4):
    data = bytearray(davis346_aedat4.read_bytes())
    cut = tmp_path / "cut.aedat4"
    cut.write_bytes(bytes(data[:700_001]))
    proc = run_cli("info", "--json", cut, check=True, timeout=120)
    assert proc.stderr.startswith("evgrasp: warning:") and "ends inside a packet" in proc.stderr
    data[4430] ^= 0xFF
    flip = tmp_path / "flip.aedat4"
    flip.write_bytes(bytes(data))
    assert_clean_error(run_cli("info", flip, timeout=120), str(flip), "(byte 3226)",
                       "corrupt LZ4 event packet")


def test_event_structs_anywhere_in_memory_and_empty_packets():
    from evgrasp.io._aedat4_read import event_packet, event_words
    from evgrasp.io._kernels import decode_events_aedat4

    ev = make_events(9, seed=8)
    records = np.zeros(9, fmt.EVENT_STRUCT)
    records["t"], records["x"], records["y"], records["p"] = ev.t, ev.x, ev.y, ev.p * 7
    for pad in range(8):  # not 8-byte aligned unless pad == 0: copied first
        data = bytes(pad) + fmt.event_packet_head(9) + records.tobytes()
        start, n = event_packet("mem", data[pad:], 0)
        words = event_words(data, pad + start, n)
        assert (n, len(words)) == (9, 18)
        np.testing.assert_array_equal(words[0::2], ev.t)
        np.testing.assert_array_equal(words[1::2] & 0xFFFF, ev.x)
        out = [np.zeros(9, np.int64), np.zeros(9, np.int16), np.zeros(9, np.int16),
               np.zeros(9, np.uint8)]
        assert decode_events_aedat4(words, *SIZE, 0, False, *out, 0)[:2] == (-1, 0)
        assert Events(*out, SIZE).equals(ev)  # polarity byte 7 reads as ON
    # a packet without an elements vector (vtable of 4 bytes) holds no events
    body = struct.pack("<I4sHHi", 12, b"EVTS", 4, 4, 4)
    assert event_packet("mem", struct.pack("<I", len(body)) + body, 0)[1] == 0
