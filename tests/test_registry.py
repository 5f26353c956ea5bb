"""The format registry (evgrasp.io.formats): every reader, writer, extension list and help text
comes from it, so ``encode DIR`` takes every file that ``convert`` writes."""

from __future__ import annotations

import sys

import h5py
import numpy as np
import pytest
from conftest import assert_clean_error, run_cli

from evgrasp.encode import EncoderConfig, encode_events
from evgrasp.encode.encode_file import list_recordings
from evgrasp.errors import FormatError
from evgrasp.events import Events
from evgrasp.io import detect_format, formats, open_recording, read_events, write_recording
from evgrasp.io.detect import format_for_output
from evgrasp.io.formats import (
    FORMAT_NAMES,
    READ_EXTENSIONS,
    REGISTRY,
    WRITE_EXTENSIONS,
    get_format,
)

WRITABLE = [(f.name, ext) for f in REGISTRY if f.writable for ext in f.extensions]
READABLE = [f for f in REGISTRY if f.readable]


def tiny_events(seed: int = 0, n: int = 3_000, t_first: int = 1_000_000) -> Events:
    rng = np.random.default_rng(seed)
    return Events(np.sort(rng.integers(0, 60_000, n)) + t_first, rng.integers(0, 346, n),
                  rng.integers(0, 260, n), rng.integers(0, 2, n), (346, 260), "DAVIS346_test")


def test_the_registry_is_consistent():
    names = [f.name for f in REGISTRY]
    assert len(set(names)) == len(names) and FORMAT_NAMES == tuple(names)
    assert all(get_format(n).name == n for n in names)
    extensions = [e for f in REGISTRY for e in f.extensions]
    assert len(set(extensions)) == len(extensions)  # an extension names one format
    assert all(e.startswith(".") and e == e.lower() for e in extensions)
    magics = [f.magic for f in READABLE]
    assert not any(a != b and b.startswith(a) for a in magics for b in magics)
    for f in READABLE:  # the magic line the reader itself checks
        assert sys.modules[f.reader_class().__module__].MAGIC == f.magic, f.name
    # every file convert can write is one that encode DIR takes
    assert set(WRITE_EXTENSIONS) <= set(READ_EXTENSIONS)
    assert ".aedat2" in READ_EXTENSIONS  # the bug of issue #21: convert wrote, encode skipped


@pytest.mark.parametrize("name,ext", WRITABLE)
def test_every_registered_extension_opens_with_its_reader(tmp_path, name, ext):
    fmt = get_format(name)
    ev = tiny_events()
    path = tmp_path / f"rec{ext}"
    assert format_for_output(path) == name
    assert write_recording(path, ev, ev.sensor_size, ev.camera) == len(ev)
    assert detect_format(path) == name
    rec = open_recording(path)
    assert type(rec) is fmt.reader_class() and rec.format == name
    assert rec.sensor_size == ev.sensor_size and rec.camera == ev.camera
    assert read_events(path).equals(ev)
    upper = tmp_path / f"REC{ext.upper()}"  # the extension's case does not matter
    write_recording(upper, ev, ev.sensor_size, ev.camera)
    assert open_recording(upper).format == name


def test_every_readable_format_is_told_by_its_magic_line_not_its_name(tmp_path):
    for fmt in READABLE:
        if not fmt.writable:
            continue
        ev = tiny_events()
        path = tmp_path / f"a{fmt.extension}"
        write_recording(path, ev, ev.sensor_size, ev.camera)
        assert path.read_bytes().startswith(fmt.magic)
        renamed = path.rename(tmp_path / f"misnamed_{fmt.name}.bin")
        assert detect_format(renamed) == fmt.name


def test_messages_and_help_texts_list_the_registry():
    assert formats.output_choices() == ".aedat for AEDAT 2.0, .aedat3, .aedat4 or .npy"
    assert formats.readable_titles() == "AEDAT 2.0/3.1/4.0 or .npy"
    assert ".aedat/.aedat2 = AEDAT 2.0" in formats.output_descriptions()
    with pytest.raises(FormatError, match=r"unknown output extension '\.txt' \(use \.aedat for "
                                          r"AEDAT 2\.0, \.aedat3, \.aedat4 or \.npy\)"):
        format_for_output("x.txt")
    convert = run_cli("convert", "--help", check=True).stdout
    encode = run_cli("encode", "--help", check=True).stdout
    for f in REGISTRY:
        assert all(e in " ".join(convert.split()) for e in f.extensions), f.name
        assert all(e in encode for e in f.extensions), f.name


def test_a_directory_lists_every_readable_extension_only(tmp_path):
    for i, ext in enumerate(READ_EXTENSIONS):
        (tmp_path / f"r{i}{ext}").write_bytes(b"")
    (tmp_path / "r0.npy.json").write_text("{}")
    (tmp_path / "notes.txt").write_text("")
    assert [p.suffix for p in list_recordings(tmp_path)] == list(READ_EXTENSIONS)


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
@pytest.mark.parametrize("ext", list(WRITE_EXTENSIONS))
def test_encode_dir_takes_what_convert_wrote(tmp_path, ext):
    """The real commands: ``evgrasp convert`` to each writable extension, then ``evgrasp
    encode DIR`` encodes that file."""
    ev = tiny_events()
    src = tmp_path / "src.aedat4"
    write_recording(src, ev, ev.sensor_size, ev.camera)
    data = tmp_path / "data"
    run_cli("convert", src, data / f"take{ext}", "--quiet", check=True)
    out = tmp_path / "out.h5"
    run_cli("encode", data, out, "--quiet", check=True)
    want = encode_events(ev, EncoderConfig())
    with h5py.File(out) as f:
        assert [s.rsplit("/", 1)[-1] for s in f.attrs["sources"]] == [f"take{ext}"]
        np.testing.assert_array_equal(f["frames"][:], want[0])


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_encode_dir_takes_every_extension_convert_writes_at_once(tmp_path):
    """One directory holding one ``evgrasp convert`` output per writable extension: ``evgrasp
    encode DIR`` encodes all of them, none skipped."""
    data = tmp_path / "data"
    want = {}
    for i, ext in enumerate(WRITE_EXTENSIONS):
        ev = tiny_events(seed=i, t_first=(i + 1) * 10**6)
        src = tmp_path / f"src{i}.aedat4"
        write_recording(src, ev, ev.sensor_size, ev.camera)
        name = f"take_{i}{ext}"
        run_cli("convert", src, data / name, "--quiet", check=True)
        want[name] = encode_events(ev, EncoderConfig())[0]
    out = tmp_path / "out.h5"
    proc = run_cli("encode", data, out, check=True)
    assert f"of {len(WRITE_EXTENSIONS)} recording(s)" in proc.stdout
    with h5py.File(out) as f:
        sources = [s.rsplit("/", 1)[-1] for s in f.attrs["sources"]]
        assert sources == sorted(want)
        recording = f["recording"][:]
        for index, name in enumerate(sources):
            np.testing.assert_array_equal(f["frames"][recording == index], want[name])


def test_convert_refuses_an_unregistered_extension(tmp_path):
    ev = tiny_events()
    src = tmp_path / "src.aedat4"
    write_recording(src, ev, ev.sensor_size, ev.camera)
    assert_clean_error(run_cli("convert", src, tmp_path / "x.dat"),
                       "unknown output extension '.dat'", formats.output_choices())
