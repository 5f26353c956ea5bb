"""AEDAT 2.0 / 3.1 / .npy details, checked on bytes built here by hand from the format facts."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from evgrasp.errors import FormatError
from evgrasp.events import Events
from evgrasp.io import RecoveryWarning, open_recording, read_events, write_recording

DAVIS346 = b"# AEChip: eu.seebetter.ini.chips.davis.Davis346red\r\n"


def jaer(pairs: list[tuple[int, int]], chip: bytes = DAVIS346, extra: bytes = b"") -> bytes:
    """An AEDAT 2.0 file: header lines, then big-endian (address, timestamp) pairs."""
    body = b"".join(struct.pack(">II", a, t & 0xFFFFFFFF) for a, t in pairs)
    return b"#!AER-DAT2.0\r\n# Timestamps tick is 1 us\r\n" + chip + b"#End\r\n" + extra + body


def dvs(raw_x: int, raw_y: int, on: int) -> int:
    """A DAVIS DVS address word (jAER coordinates)."""
    return (raw_y << 22) | (raw_x << 12) | (on << 11)


def test_aedat2_mirroring_to_top_left_and_polarity(tmp_path):
    path = tmp_path / "m.aedat"
    path.write_bytes(jaer([(dvs(0, 0, 1), 10), (dvs(345, 259, 0), 11), (dvs(5, 7, 1), 12)]))
    ev = read_events(path)
    assert ev.sensor_size == (346, 260)
    assert ev.x.tolist() == [345, 0, 340] and ev.y.tolist() == [259, 0, 252]
    assert ev.p.tolist() == [1, 0, 1] and ev.t.tolist() == [10, 11, 12]


def test_aedat2_skips_aps_imu_and_external_events(tmp_path):
    path = tmp_path / "s.aedat"
    pairs = [(dvs(1, 1, 1), 1), (0x80000000 | 12345, 2), (0xC0000000 | 0x800, 3),
             (dvs(2, 2, 0) | 0x400, 4), (dvs(3, 3, 0), 5)]
    path.write_bytes(jaer(pairs))
    rec = open_recording(path)
    ev = Events.concat(rec.chunks())
    assert ev.t.tolist() == [1, 5]
    assert rec.stats["skipped_non_polarity"] == 2 and rec.stats["skipped_external"] == 1


def test_aedat2_unwraps_32_bit_timestamps_across_chunks(tmp_path):
    path = tmp_path / "w.aedat"
    raw_t = [2**31 - 1, 2**31 + 5, 2**32 - 10, 2**32 - 1, 3, 20, 2**32 - 2, 40]
    path.write_bytes(jaer([(dvs(1, 1, 1), t) for t in raw_t]))
    rec = open_recording(path)
    t = np.concatenate([c.t for c in rec.chunks(max_events=3)])
    # the step 20 -> 2**32 - 2 is a small step back across the wrap, not a second wrap
    assert t.tolist() == [2**31 - 1, 2**31 + 5, 2**32 - 10, 2**32 - 1, 2**32 + 3, 2**32 + 20,
                          2**32 - 2, 2**32 + 40]
    assert rec.stats["timestamp_wraps"] == 1
    assert rec.stats["backwards_steps"] == 1 and rec.stats["max_backwards_us"] == 22


@pytest.mark.parametrize("chip,size", [(b"eu.seebetter.ini.chips.davis.DAVIS240C", (240, 180)),
                                       (b"eu.seebetter.ini.chips.davis.davis346B", (346, 260))])
def test_aedat2_sensor_from_aechip_any_case(tmp_path, chip, size):
    path = tmp_path / "c.aedat"
    path.write_bytes(jaer([(dvs(0, 0, 1), 1)], chip=b"# AEChip: " + chip + b"\r\n"))
    ev = read_events(path)
    assert ev.sensor_size == size and (ev.x[0], ev.y[0]) == (size[0] - 1, size[1] - 1)


def test_aedat2_first_event_starting_with_hash_byte_is_data(tmp_path):
    path = tmp_path / "h.aedat"
    addr = dvs(10, 140, 1)  # raw y 140 -> first byte 0x23 '#'
    assert struct.pack(">I", addr)[:1] == b"#"
    path.write_bytes(jaer([(addr, 0), (dvs(1, 1, 0), 1)]))
    ev = read_events(path)
    assert len(ev) == 2 and (ev.x[0], ev.y[0]) == (335, 119)


def test_aedat2_unknown_or_missing_chip_is_an_error(tmp_path):
    path = tmp_path / "u.aedat"
    path.write_bytes(jaer([(1, 1)], chip=b"# AEChip: ch.unizh.ini.jaer.chip.retina.DVS128\r\n"))
    with pytest.raises(FormatError, match="unsupported AEChip"):
        open_recording(path)
    path.write_bytes(jaer([(1, 1)], chip=b""))
    with pytest.raises(FormatError, match="AEChip"):
        open_recording(path)


def polarity_packet(events: list[tuple[int, int, int, int, int]], overflow: int = 0,
                    capacity: int | None = None, source: int = 1) -> bytes:
    """An AEDAT 3.1 polarity packet of (x, y, p, valid, ts) events."""
    capacity = len(events) if capacity is None else capacity
    body = b"".join(struct.pack("<Ii", (x << 17) | (y << 2) | (p << 1) | v, ts)
                    for x, y, p, v, ts in events)
    body += b"\xee" * 8 * (capacity - len(events))
    valid = sum(e[3] for e in events)
    return struct.pack("<hhiiiiii", 1, source, 8, 4, overflow, capacity, len(events), valid) + body


def cAER(packets: list[bytes], source: bytes = b"DAVIS346B") -> bytes:
    head = b"#!AER-DAT3.1\r\n#Format: RAW\r\n#Source 1: " + source + b"\r\n#!END-HEADER\r\n"
    return head + b"".join(packets)


def test_aedat3_decodes_overflow_validity_and_skips_other_packets(tmp_path):
    special = struct.pack("<hhiiiiii", 0, 1, 8, 4, 0, 2, 2, 2) + b"\x00" * 16
    imu = struct.pack("<hhiiiiii", 3, 1, 36, 32, 0, 1, 1, 1) + b"\x00" * 36
    pol = polarity_packet([(3, 4, 1, 1, 100), (5, 6, 0, 0, 101), (345, 259, 0, 1, 2**31 - 1)],
                          overflow=3, capacity=5)
    path = tmp_path / "p.aedat3"
    path.write_bytes(cAER([special, pol, imu]))
    rec = open_recording(path)
    assert (rec.format, rec.sensor_size, rec.camera) == ("aedat3", (346, 260), "DAVIS346B")
    ev = Events.concat(rec.chunks())
    assert ev.x.tolist() == [3, 345] and ev.y.tolist() == [4, 259] and ev.p.tolist() == [1, 0]
    assert ev.t.tolist() == [(3 << 31) | 100, (3 << 31) | (2**31 - 1)]
    assert rec.stats["skipped_invalid"] == 1 and rec.stats["skipped_non_polarity"] == 3


def test_aedat3_writer_cuts_packets_at_the_overflow(tmp_path):
    t = np.array([2**31 - 2, 2**31 - 1, 2**31, 2**32 + 7], dtype=np.int64)
    ev = Events(t, [1, 2, 3, 4], [5, 6, 7, 8], [1, 0, 1, 0], (346, 260), "cam")
    write_recording(tmp_path / "o.aedat3", ev, ev.sensor_size, "cam")
    assert read_events(tmp_path / "o.aedat3").equals(ev)


def test_aedat3_truncated_packet_keeps_whole_events(tmp_path):
    pol = polarity_packet([(1, 1, 1, 1, 1), (2, 2, 1, 1, 2), (3, 3, 1, 1, 3)])
    path = tmp_path / "t.aedat3"
    path.write_bytes(cAER([pol])[:-5])
    rec = open_recording(path)
    with pytest.warns(RecoveryWarning, match="ends inside a packet"):
        ev = Events.concat(rec.chunks())
    assert ev.t.tolist() == [1, 2] and rec.stats["dropped_bytes"] == 3


def test_aedat3_corrupt_packet_header_names_the_offset(tmp_path):
    head_len = len(cAER([]))
    bad = struct.pack("<hhiiiiii", 1, 1, 8, 4, 0, 2, 5, 5) + b"\x00" * 16  # number > capacity
    path = tmp_path / "c.aedat3"
    path.write_bytes(cAER([polarity_packet([(1, 1, 1, 1, 1)]), bad]))
    with pytest.raises(FormatError, match="corrupt packet header") as info:
        read_events(path)
    assert info.value.offset == head_len + 28 + 8


def test_aedat3_unknown_source_and_missing_end_header(tmp_path):
    path = tmp_path / "s.aedat3"
    path.write_bytes(cAER([], source=b"SomeCamera"))
    with pytest.raises(FormatError, match="sensor size"):
        open_recording(path)
    path.write_bytes(b"#!AER-DAT3.1\r\n#Format: RAW\r\n" + b"\x01\x00" * 20)
    with pytest.raises(FormatError, match="END-HEADER"):
        open_recording(path)


def test_npy_sidecar_and_inferred_size(tmp_path):
    ev = Events([1, 2, 3], [0, 9, 4], [0, 2, 5], [1, 0, 1], (346, 260), "cam")
    path = tmp_path / "e.npy"
    write_recording(path, ev, ev.sensor_size, "cam")
    assert np.load(path).dtype.names == ("t", "x", "y", "p")
    rec = open_recording(path)
    assert (rec.sensor_size, rec.camera) == ((346, 260), "cam")
    (tmp_path / "e.npy.json").unlink()
    rec = open_recording(path)
    assert rec.sensor_size == (10, 6) and rec.camera == ""
    assert Events.concat(rec.chunks()).t.tolist() == [1, 2, 3]
    assert rec.stats["sensor_size_inferred"] == 1


def test_npy_written_by_numpy_is_read(tmp_path):
    arr = np.zeros(4, dtype=[("t", "<u4"), ("x", "<u2"), ("y", "<u2"), ("p", "?")])
    arr["t"] = [5, 6, 7, 8]
    arr["x"] = [1, 2, 3, 4]
    np.save(tmp_path / "n.npy", arr)
    ev = read_events(tmp_path / "n.npy")
    assert ev.t.dtype == np.int64 and ev.t.tolist() == [5, 6, 7, 8] and ev.sensor_size == (5, 1)


def test_magic_line_not_name_picks_the_reader(tmp_path, davis346_aedat4):
    ev = read_events(davis346_aedat4)[:500]
    write_recording(tmp_path / "x.aedat3", ev, ev.sensor_size, "cam")
    (tmp_path / "x.aedat3").rename(tmp_path / "misnamed.aedat4")
    rec = open_recording(tmp_path / "misnamed.aedat4")
    assert rec.format == "aedat3" and read_events(rec.path).equals(ev)


def _npy_of(tmp_path, t, x, y, name="par.npy"):
    n = len(t)
    ev = Events(np.asarray(t), np.asarray(x), np.asarray(y), np.arange(n) % 2, (346, 260))
    path = tmp_path / name
    write_recording(path, ev, ev.sensor_size, "")
    return path, ev


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("max_events", [300_000, 1_000_000])
@pytest.mark.parametrize("layout", ["ours", "wide"])
def test_npy_parallel_parts_give_the_sequential_result(tmp_path, threads, max_events, layout):
    """Blocks converted in parts on several threads: same events, same counters, and steps
    back in time counted across part and block boundaries (where the parts chain); for our
    writer's packed records (raw-byte kernel) and other field types (strided views)."""
    from evgrasp.io.npy import NpyRecording, write_sidecar

    rng = np.random.default_rng(threads)
    n = 700_001
    t = np.cumsum(rng.integers(0, 3, n)).astype(np.int64)
    back = [1, n // 3, n // 2, 2 * n // 3, 300_000, n - 1]  # part and block boundaries too
    t[back] -= 40
    path, ev = _npy_of(tmp_path, t, rng.integers(0, 346, n), rng.integers(0, 260, n))
    if layout == "wide":
        wide = np.zeros(n, [("p", "?"), ("t", "<i8"), ("x", "<u4"), ("y", "<i4")])
        for name in "txyp":
            wide[name] = getattr(ev, name)
        np.save(path, wide)
        write_sidecar(path.with_name(path.name + ".json"), ev.sensor_size, "")

    rec = NpyRecording(path, threads=threads)
    got = Events.concat(rec.chunks(max_events=max_events))
    assert got.equals(ev)
    steps = np.diff(t)
    assert rec.stats["backwards_steps"] == int((steps < 0).sum())
    assert rec.stats["max_backwards_us"] == int(-steps.min())


@pytest.mark.parametrize("threads", [1, 2])
def test_npy_parallel_parts_report_the_first_bad_event(tmp_path, threads):
    from evgrasp.events import EVENT_DTYPE
    from evgrasp.io.npy import NpyRecording, write_sidecar

    n = 400_000
    arr = np.zeros(n, EVENT_DTYPE)
    arr["t"], arr["x"], arr["y"] = np.arange(n), 3, 2
    arr["x"][[250_000, 390_000]] = 400  # both in the last part: the first one is reported
    path = tmp_path / "bad.npy"
    np.save(path, arr)  # (our writer refuses such events)
    write_sidecar(path.with_name("bad.npy.json"), (346, 260), "")
    header = path.stat().st_size - n * arr.dtype.itemsize

    with pytest.raises(FormatError, match=r"\(400, 2\) is outside") as info:
        Events.concat(NpyRecording(path, threads=threads).chunks())
    assert info.value.offset == header + 250_000 * arr.dtype.itemsize


def test_npy_cut_short_while_read_is_an_error_not_a_crash(tmp_path):
    """Blocks are memory-mapped: a file truncated under the reader must give our error (a
    mapped page past the end would kill the process with SIGBUS)."""
    path, _ = _npy_of(tmp_path, np.arange(5000), np.full(5000, 1), np.full(5000, 1))
    chunks = open_recording(path).chunks(max_events=1000)
    assert len(next(chunks)) == 1000
    with open(path, "r+b") as f:
        f.truncate(path.stat().st_size - 2000 * 13)
    with pytest.raises(FormatError, match="file shrank while it was read"):
        list(chunks)
