"""The Numba LZF codec: its output is read by h5py's built-in lzf filter and by a plain reference."""

from __future__ import annotations

import types

import h5py
import numba
import numpy as np
import pytest

from evgrasp import lzf
from evgrasp.framesfile import FramesWriter

try:  # semi-private (see test_numba_still_has_the_trailing_zeros_intrinsic)
    from numba.cpython.unsafe.numbers import trailing_zeros as numba_trailing_zeros
except ImportError:
    numba_trailing_zeros = None
_INTRINSIC = numba_trailing_zeros or lzf.trailing_zeros_fallback  # what _counts may compile


def reference_decompress(data: bytes, size: int | None = None) -> bytes:
    """liblzf's format, decoded byte by byte in plain Python; ValueError for corrupt input (a
    literal run or a back reference cut short, a reference before the start, or not ``size``
    bytes out). The oracle of the compressor: evgrasp only compresses (h5py decodes)."""
    out = bytearray()
    i = 0
    while i < len(data):
        c = data[i]
        i += 1
        if c < 32:
            if i + c + 1 > len(data):
                raise ValueError(f"corrupt LZF data: literal run past the end at byte {i - 1}")
            out += data[i:i + c + 1]
            i += c + 1
        else:
            length = c >> 5
            if length == 7:
                if i >= len(data):
                    raise ValueError(f"corrupt LZF data: reference cut short at byte {i - 1}")
                length += data[i]
                i += 1
            if i >= len(data):
                raise ValueError(f"corrupt LZF data: reference cut short at byte {i - 1}")
            ref = len(out) - ((c & 0x1F) << 8) - 1 - data[i]
            i += 1
            if ref < 0:
                raise ValueError(f"corrupt LZF data: reference before the start at byte {i - 2}")
            for k in range(length + 2):
                out.append(out[ref + k])
    if size is not None and len(out) != size:
        raise ValueError(f"corrupt LZF data: {len(out)} bytes decoded, {size} expected")
    return bytes(out)


def _cases() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    sparse = np.where(rng.random(270_000) < 0.06, rng.integers(1, 256, 270_000), 0)
    levels = rng.choice([0, 118, 194, 231], 50_000)  # a dense frequency channel
    return {
        "zeros": np.zeros(10_000, np.uint8),
        "one value, long": np.full(100_000, 7, np.uint8),
        "sparse frame": sparse.astype(np.uint8),
        "few levels": levels.astype(np.uint8),
        "repeats far apart": np.tile(rng.integers(0, 256, 5000), 4).astype(np.uint8),
        "short": np.full(10, 3, np.uint8),
        "literal runs of 32": np.tile(np.arange(64, dtype=np.uint8), 40),
        # zero runs of every length 3..40 between single values: matches ending at every
        # offset of the 8-byte comparison
        "runs of every length": np.concatenate(
            [np.r_[np.zeros(k, np.uint8), np.uint8(k)] for k in range(3, 41)] * 20),
        # long random stretches (the search then skips positions) between long zero runs
        "noise then zeros": np.concatenate(
            [rng.integers(0, 256, 3000), np.zeros(3000, np.int64)] * 10).astype(np.uint8),
    }


@pytest.mark.parametrize("name", list(_cases()))
def test_round_trip_and_reference(name: str) -> None:
    data = _cases()[name]
    packed = lzf.compress(data)
    assert packed is not None and len(packed) < data.nbytes
    assert reference_decompress(packed, data.nbytes) == data.tobytes()


@pytest.mark.parametrize("data", [b"", b"\x01", b"\x01\x02", np.random.default_rng(1).integers(
    0, 256, 4096).astype(np.uint8).tobytes()])
def test_incompressible_gives_none(data: bytes) -> None:
    assert lzf.compress(data) is None


def test_does_not_write_past_a_small_output() -> None:
    src = np.random.default_rng(2).integers(0, 4, 5000).astype(np.uint8)
    full = lzf.compress(src)
    assert full is not None
    table = np.empty(1 << lzf.HLOG, np.int64)
    for cap in (2, 10, len(full) - 1):
        dst = np.full(cap + 16, 0xAB, np.uint8)
        assert lzf.compress_into(src, dst[:cap], table) == 0
        assert (dst[cap:] == 0xAB).all()


@pytest.mark.parametrize("corrupt", [b"\x05ab", b"\xe0", b"\x20\x05", b"\x00a\x20\x09", b"\x02abc"])
def test_corrupt_input_is_an_error(corrupt: bytes) -> None:
    with pytest.raises(ValueError, match="corrupt LZF"):
        reference_decompress(corrupt, 16)


def test_numba_still_has_the_trailing_zeros_intrinsic() -> None:
    """When this fails, Numba moved or dropped its semi-private intrinsic: evgrasp.lzf now runs
    on its de Bruijn fallback (correct, tested below): time ``evgrasp encode`` (tools/bench_encode.py
    writes frames files) and update or drop the import."""
    assert numba_trailing_zeros is not None, (
        f"numba {numba.__version__}: numba.cpython.unsafe.numbers.trailing_zeros is gone; "
        "evgrasp.lzf uses trailing_zeros_fallback now")
    assert lzf.trailing_zeros is numba_trailing_zeros, "evgrasp.lzf does not use the intrinsic"


@numba.njit
def _counts(values: np.ndarray, intrinsic: bool) -> tuple[np.ndarray, np.ndarray]:
    """(fallback, intrinsic) trailing zeros of each uint64 (the intrinsic's zeros if not asked)."""
    fallback = np.empty(len(values), np.int64)
    real = np.zeros(len(values), np.int64)
    for k in range(len(values)):
        fallback[k] = lzf.trailing_zeros_fallback(values[k])
        if intrinsic:
            real[k] = _INTRINSIC(values[k])
    return fallback, real


def test_trailing_zeros_fallback_equals_the_intrinsic() -> None:
    rng = np.random.default_rng(4)
    bits = np.uint64(1) << np.arange(64, dtype=np.uint64)
    values = np.concatenate([
        np.array([0, 1, 2**63, 2**64 - 1, 0xFF00, 0x8000_0000_0000_0001], np.uint64),
        bits,  # each single bit
        bits | (bits << np.uint64(1)),  # two low bits, the top one wrapping
        ~(bits - np.uint64(1)),  # everything from each bit up
        rng.integers(0, 2**64, 20_000, np.uint64, endpoint=False),
        # random words with k trailing zeros, for every k
        (rng.integers(0, 2**64, 64 * 50, np.uint64, endpoint=False) | np.uint64(1))
        << np.repeat(np.arange(64, dtype=np.uint64), 50),
    ])
    fallback, real = _counts(values, numba_trailing_zeros is not None)
    # plain Python: the lowest set bit's position (64 for 0, as LLVM's cttz)
    oracle = np.array([(v & -v).bit_length() - 1 if v else 64 for v in map(int, values)])
    bad = np.flatnonzero(fallback != oracle)
    assert not len(bad), f"fallback wrong at {[hex(v) for v in values[bad[:5]]]}"
    if numba_trailing_zeros is not None:
        bad = np.flatnonzero(fallback != real)
        assert not len(bad), f"fallback differs from Numba's at {[hex(v) for v in values[bad[:5]]]}"


def test_compressor_with_the_fallback_writes_the_same_bytes() -> None:
    """compress_into recompiled with trailing_zeros_fallback (what runs once Numba drops the
    intrinsic) gives the same LZF bytes."""
    py = lzf.compress_into.py_func
    with_fallback = numba.njit(nogil=True)(types.FunctionType(
        py.__code__, {**vars(lzf), "trailing_zeros": lzf.trailing_zeros_fallback}, py.__name__))
    table = np.empty(1 << lzf.HLOG, np.int64)
    for name, data in _cases().items():
        dst = np.empty(data.nbytes, np.uint8)
        size = with_fallback(data, dst, table)
        assert dst[:size].tobytes() == lzf.compress(data), name


def test_h5py_reads_the_frames_writer_chunks(tmp_path) -> None:
    """FramesWriter compresses on threads; h5py's own lzf filter decodes every chunk, raw
    (incompressible) chunks included, to the frames appended."""
    rng = np.random.default_rng(3)
    frames = np.zeros((40, 3, 26, 34), np.uint8)
    sparse = rng.random(frames.shape) < 0.05
    frames[sparse] = rng.integers(1, 256, int(sparse.sum()))
    frames[5] = rng.integers(0, 256, frames[5].shape)  # incompressible: stored raw
    frames[6] = 0
    t = np.arange(40, dtype=np.int64) * 20_000
    path = tmp_path / "f.h5"
    with FramesWriter(path, ["frequency", "sae", "lif"], (34, 26), threads=2) as w:
        for a in range(0, 40, 7):
            w.append(frames[a:a + 7], t[a:a + 7], t[a:a + 7] + 20_000)
    with h5py.File(path) as f:
        ds = f["frames"]
        assert ds.compression == "lzf" and ds.chunks == (1, 3, 26, 34)
        np.testing.assert_array_equal(ds[:], frames)
        assert ds.id.get_chunk_info(5).filter_mask == 1  # the filter skipped, as HDF5 does
        assert ds.id.get_chunk_info(7).filter_mask == 0
        assert ds.id.get_chunk_info(7).size < frames[7].nbytes


def test_frames_writer_copies_unless_told(tmp_path) -> None:
    frames = np.ones((2, 1, 4, 4), np.uint8)
    with FramesWriter(tmp_path / "f.h5", ["frequency"], (4, 4)) as w:
        w.append(frames, np.zeros(2, np.int64), np.ones(2, np.int64))
        frames[:] = 9  # changed after append: the file keeps what was appended
    with h5py.File(tmp_path / "f.h5") as f:
        assert (f["frames"][:] == 1).all()


def test_frames_writer_refuses_a_wrong_shape(tmp_path) -> None:
    with FramesWriter(tmp_path / "f.h5", ["frequency"], (4, 4)) as w:
        with pytest.raises(ValueError, match="shape"):
            w.append(np.zeros((1, 1, 4, 5), np.uint8), np.zeros(1, np.int64), np.ones(1, np.int64))


def test_compressed_chunks_copy_between_files(tmp_path) -> None:
    """read_compressed + append_compressed move stored chunks between files unchanged."""
    from evgrasp.framesfile import read_compressed

    frames = np.zeros((6, 1, 8, 8), np.uint8)
    frames[:, 0, 2, 3] = np.arange(6) + 1
    t = np.arange(6, dtype=np.int64)
    with FramesWriter(tmp_path / "a.h5", ["frequency"], (8, 8)) as w:
        w.append(frames, t, t + 1)
    with h5py.File(tmp_path / "a.h5") as f, FramesWriter(tmp_path / "b.h5", ["frequency"],
                                                        (8, 8)) as w:
        w.append(frames[:2], t[:2], t[:2] + 1)
        w.append_compressed(read_compressed(f["frames"], 2, 6), t[2:], t[2:] + 1)
    with h5py.File(tmp_path / "b.h5") as f:
        np.testing.assert_array_equal(f["frames"][:], frames)
    with FramesWriter(tmp_path / "c.h5", ["frequency"], (8, 8), compression=None) as w:
        with pytest.raises(ValueError, match="lzf"):
            w.append_compressed([(b"x", 0)], t[:1], t[:1] + 1)
