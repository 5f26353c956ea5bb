"""Bad input: every damaged file ends in our own error (or a documented recovery), never a crash."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from conftest import read_or_refuse
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evgrasp.errors import EvgraspError, FormatError
from evgrasp.events import Events
from evgrasp.io import RecoveryWarning, open_recording, read_events, write_recording
from evgrasp.io.npy import _header

JAER_HEAD = (b"#!AER-DAT2.0\r\n# AEChip: eu.seebetter.ini.chips.davis.Davis346red\r\n"
             b"# evgrasp-t-offset-us: 0\r\n")
CAER_HEAD = b"#!AER-DAT3.1\r\n#Format: RAW\r\n#Source 1: DAVIS346B\r\n#!END-HEADER\r\n"
FUZZ = settings(max_examples=60, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def small_events(n: int = 200, width: int = 346, height: int = 260) -> Events:
    rng = np.random.default_rng(1)
    return Events(np.sort(rng.integers(0, 50_000, n)), rng.integers(0, width, n),
                  rng.integers(0, height, n), rng.integers(0, 2, n), (width, height), "cam")


def read_all(path) -> int:
    return sum(len(c) for c in open_recording(path).chunks(max_events=64))


@pytest.mark.parametrize("ext", ["aedat", "aedat3", "aedat4", "npy"])
def test_empty_file(tmp_path, ext):
    path = tmp_path / f"e.{ext}"
    path.write_bytes(b"")
    with pytest.raises(FormatError, match="empty") as info:
        open_recording(path)
    assert str(path) in str(info.value) and info.value.offset == 0


@pytest.mark.parametrize("head,problem", [(b"#!AER-DAT9.9\r\n", "unsupported AEDAT version"),
                                          (b"#!AER-DAT3.0\r\n", "AEDAT 3.0"),
                                          (b"hello world\n", "no AEDAT magic line"),
                                          (b"\x00\x01\x02\x03" * 4, "no AEDAT magic line")])
def test_wrong_or_missing_magic_line(tmp_path, head, problem):
    path = tmp_path / "m.aedat4"
    path.write_bytes(head + b"\x00" * 32)
    with pytest.raises(FormatError, match=problem):
        open_recording(path)


@pytest.mark.parametrize("ext,cut", [("aedat", 3), ("npy", 5)])
def test_truncated_mid_event_keeps_the_intact_events(tmp_path, ext, cut):
    ev = small_events()
    path = tmp_path / f"t.{ext}"
    write_recording(path, ev, ev.sensor_size, "cam")
    path.write_bytes(path.read_bytes()[:-cut])
    rec = open_recording(path)
    with pytest.warns(RecoveryWarning, match="ends inside"):
        got = Events.concat(rec.chunks(max_events=64))
    assert got.equals(ev[:-1]) and rec.stats["dropped_bytes"] > 0


def test_aedat4_cut_inside_its_header_is_an_error(tmp_path, davis346_aedat4):
    data = davis346_aedat4.read_bytes()
    for n in (16, 20, 3000):  # the IOHeader of this file ends at byte 3126
        path = tmp_path / f"t{n}.aedat4"
        path.write_bytes(data[:n])
        with pytest.raises(FormatError, match="AEDAT 4.0 .*header") as info:
            read_all(path)
        assert info.value.offset is not None


def test_aedat4_truncated_tail_keeps_the_whole_packets(tmp_path, davis346_aedat4):
    # (the cut points and the packets they land in: tests/test_io_aedat4_reader.py)
    full = read_events(davis346_aedat4)
    data = davis346_aedat4.read_bytes()
    path = tmp_path / "t.aedat4"
    path.write_bytes(data[:len(data) // 2])
    rec = open_recording(path)
    with pytest.warns(RecoveryWarning, match="ends inside a packet"):
        got = Events.concat(rec.chunks(max_events=10_000))
    assert 0 < len(got) < len(full) and got.equals(full[:len(got)])
    assert rec.stats["dropped_bytes"] > 0


def test_corrupt_compressed_aedat4_packet(tmp_path, davis346_aedat4):
    # 400 flipped bytes inside an LZ4 event packet of our writer's file: the LZ4 frame or the
    # EventPacket inside it is damaged, or (if both still parse) the garbage events fall
    # outside the sensor; each is our error at the packet's byte
    source = tmp_path / "s.aedat4"
    write_recording(source, read_events(davis346_aedat4), (346, 260), "DAVIS346_00000104")
    data = bytearray(source.read_bytes())
    for i in range(300_000, 300_400):
        data[i] ^= 0x5A
    path = tmp_path / "c.aedat4"
    path.write_bytes(bytes(data))
    with pytest.raises(FormatError, match="corrupt LZ4|EventPacket|outside the 346x260") as info:
        read_all(path)
    assert info.value.offset is not None and 846 <= info.value.offset < 300_000


@pytest.mark.parametrize("ext", [".aedat", ".aedat3"])
def test_bad_sensor_size_header_line(tmp_path, ext):
    path = tmp_path / f"rec{ext}"
    write_recording(path, small_events(), (346, 260), "cam")
    data = path.read_bytes()
    assert b"evgrasp-sensor-size: 346x260" in data
    path.write_bytes(data.replace(b"evgrasp-sensor-size: 346x260", b"evgrasp-sensor-size: 346by26"))
    with pytest.raises(FormatError, match=r"bad evgrasp-sensor-size header line '346by26'"):
        open_recording(path)


def test_coordinates_outside_the_sensor_name_the_byte(tmp_path):
    path = tmp_path / "o.aedat"
    events = struct.pack(">II", (1 << 22) | (1 << 12), 1) + struct.pack(">II", 400 << 12, 2)
    path.write_bytes(JAER_HEAD + events)
    with pytest.raises(FormatError, match="outside the 346x260 sensor") as info:
        read_all(path)
    assert info.value.offset == len(JAER_HEAD) + 8
    path3 = tmp_path / "o.aedat3"
    packet = struct.pack("<hhiiiiii", 1, 1, 8, 4, 0, 1, 1, 1) + struct.pack("<Ii", 400 << 17 | 1, 5)
    path3.write_bytes(CAER_HEAD + packet)
    with pytest.raises(FormatError, match="outside") as info:
        read_all(path3)
    assert info.value.offset == len(CAER_HEAD) + 28
    # .npy with wide integer fields: the coordinate is checked (and shown) before it is
    # narrowed to int16, and the error names the bad record's byte
    wide = np.zeros(3, [("t", "<i8"), ("x", "<i4"), ("y", "<i4"), ("p", "u1")])
    wide["t"], wide["x"], wide["y"] = [1, 2, 3], [5, 70_000 + 5, 7], [1, 1, 1]
    path4 = tmp_path / "o.npy"
    np.save(path4, wide)
    (tmp_path / "o.npy.json").write_text('{"width": 346, "height": 260, "camera": ""}')
    with pytest.raises(FormatError, match=r"\(70005, 1\) is outside the 346x260") as info:
        read_all(path4)
    assert info.value.offset == path4.stat().st_size - 2 * wide.dtype.itemsize


def test_small_backwards_steps_are_kept_and_counted_large_ones_fail(tmp_path):
    t = np.array([100, 200, 150, 300, 290, 400])
    ev = Events(t, [1] * 6, [2] * 6, [1] * 6, (346, 260))
    for ext in ("aedat", "aedat3", "npy"):
        path = tmp_path / f"b.{ext}"
        write_recording(path, ev, ev.sensor_size, "")
        rec = open_recording(path)
        got = Events.concat(rec.chunks(max_events=2))
        assert got.equals(ev), ext  # file order kept, nothing sorted or dropped
        assert rec.stats["backwards_steps"] == 2 and rec.stats["max_backwards_us"] == 50
    big = Events(np.array([5_000_000, 1_000]), [1, 1], [1, 1], [0, 1], (346, 260))
    for ext in ("aedat", "aedat3", "npy"):
        path = tmp_path / f"big.{ext}"
        write_recording(path, big, big.sensor_size, "")
        with pytest.raises(FormatError, match="goes back by 4999000 us"):
            read_all(path)


def test_writers_refuse_what_a_file_cannot_hold(tmp_path):
    ev = Events([1, 2], [0, 346], [0, 0], [1, 1], (346, 260))
    with pytest.raises(EvgraspError, match="outside the 346x260 sensor"):
        write_recording(tmp_path / "o.aedat3", ev, ev.sensor_size, "")
    back = Events([5, 1], [0, 1], [0, 0], [1, 1], (346, 260))
    with pytest.raises(EvgraspError, match="non-decreasing") as info:
        write_recording(tmp_path / "b.aedat4", back, back.sensor_size, "")
    assert str(info.value).startswith(f"{tmp_path / 'b.aedat4'}: ")  # not the temporary name
    negative = Events([-5, 1], [0, 1], [0, 0], [1, 1], (346, 260))
    with pytest.raises(EvgraspError, match="negative timestamps") as info:
        write_recording(tmp_path / "n.aedat3", negative, negative.sensor_size, "")
    assert str(info.value).startswith(f"{tmp_path / 'n.aedat3'}: ")
    with pytest.raises(EvgraspError, match="extension"):
        write_recording(tmp_path / "x.csv", back, back.sensor_size, "")
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing half-written left


# fuzzing: random bytes after a valid header never raise anything but our own error ---------

@FUZZ
@given(body=st.binary(max_size=3000))
def test_fuzz_aedat2(tmp_path, body):
    read_or_refuse(tmp_path / "f.aedat", JAER_HEAD + body)


@FUZZ
@given(body=st.binary(max_size=3000),
       packet=st.tuples(st.integers(-3, 8), st.integers(-2, 2), st.integers(-8, 40),
                        st.integers(-4, 8), st.integers(-1, 3), st.integers(-2, 400),
                        st.integers(-2, 400)))
def test_fuzz_aedat3(tmp_path, body, packet):
    etype, src, size, tsoff, ovf, cap, num = packet
    head = struct.pack("<hhiiiiii", etype, src, size, tsoff, ovf, cap, num, num)
    read_or_refuse(tmp_path / "f.aedat3", CAER_HEAD + head + body)


@FUZZ
@given(n=st.integers(0, 300), body=st.binary(max_size=3000))
def test_fuzz_npy(tmp_path, n, body):
    read_or_refuse(tmp_path / "f.npy", _header(n) + body)


@FUZZ
@given(cut=st.integers(14, 60_000), body=st.binary(max_size=2000))
def test_fuzz_aedat4_truncated_or_garbage_after_the_header(tmp_path, davis346_aedat4, cut, body):
    data = davis346_aedat4.read_bytes()
    read_or_refuse(tmp_path / "f.aedat4", data[:cut])
    read_or_refuse(tmp_path / "g.aedat4", b"#!AER-DAT4.0\r\n" + body)
    read_or_refuse(tmp_path / "h.aedat4", data[:3126] + body)  # a valid IOHeader, then garbage


@pytest.mark.timeout(120)
@FUZZ
@given(flips=st.lists(st.tuples(st.integers(3126, 90_000), st.integers(1, 255)), min_size=1,
                      max_size=4))
def test_fuzz_aedat4_flipped_payload_bytes(tmp_path, davis346_aedat4, flips):
    # flipped bytes in the first packets (dv-processing 2.0.4 loops forever on some of these)
    data = bytearray(davis346_aedat4.read_bytes()[:160_000])
    for at, mask in flips:
        data[at] ^= mask
    read_or_refuse(tmp_path / "p.aedat4", bytes(data))
