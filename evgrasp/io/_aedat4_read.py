"""Reading the AEDAT 4.0 container ourselves: IOHeader, infoNode XML, EventPacket flatbuffers.

Layout in :mod:`._aedat4_format`. Every offset taken from the file is checked against the
buffer it points into before it is followed, so a damaged file ends in a
:class:`~evgrasp.errors.FormatError` naming the byte, never an IndexError or struct.error.
Flatbuffer basics (flatbuffers.dev, "Internals"): a buffer starts with the uoffset of its root
table (after a 4-byte size prefix where there is one); a table starts with an soffset back to
its vtable (uint16 vtable size, table size, then one uint16 offset per field, 0 = absent).
"""

from __future__ import annotations

import os
import struct
import sys
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from evgrasp.errors import EvgraspError, FormatError
from evgrasp.io._aedat4_format import MAGIC_LINE

#: IOHeader CompressionType values, in enum order
COMPRESSIONS = ("NONE", "LZ4", "LZ4_HIGH", "ZSTD", "ZSTD_HIGH")
#: a larger IOHeader is damage, not a description of streams (real ones are a few KB)
MAX_HEADER_BYTES = 64 << 20
_U16, _U32, _I32, _I64 = (struct.Struct(f"<{c}") for c in "HIiq")


@dataclass(frozen=True)
class Aedat4Header:
    """What the IOHeader says: compression, where packets start and stop, the event stream."""

    compression: int
    data_table_position: int  # -1: no data table (the file was not closed by its writer)
    data_start: int           # byte offset of the first packet header
    stream_id: int            # the first stream of type EVTS in the infoNode
    sensor_size: tuple[int, int]
    camera: str
    file_size: int
    module: str = ""          # originalModuleName: the program that wrote the stream

    @property
    def compression_name(self) -> str:
        return COMPRESSIONS[self.compression]


class _Flat:
    """Bounds-checked little-endian reads of a flatbuffer held in ``data[:end]``."""

    def __init__(self, path: str | os.PathLike, data, end: int, what: str,
                 where: Callable[[int], int | None]):
        self.path, self.data, self.end, self.what, self.where = path, data, end, what, where

    def fail(self, at: int, problem: str) -> FormatError:
        return FormatError(self.path, f"{self.what}: {problem}", self.where(at))

    def read(self, kind: struct.Struct, at: int, name: str) -> int:
        if at < 0 or at + kind.size > self.end:
            raise self.fail(max(at, 0), f"{name} at byte {at} lies outside its {self.end} bytes")
        return kind.unpack_from(self.data, at)[0]

    def table(self, at: int, name: str) -> tuple[int, int, int]:
        """(table position, vtable position, vtable size) of the table at ``at``."""
        vtable = at - self.read(_I32, at, name)
        size = self.read(_U16, vtable, f"vtable of {name}")
        if size < 4 or size % 2 or vtable + size > self.end:
            raise self.fail(vtable, f"vtable of {name} has a bad size {size}")
        return at, vtable, size

    def field(self, table: tuple[int, int, int], slot: int) -> int | None:
        """Byte position of field ``slot`` of ``table``, or None when it is absent."""
        at, vtable, size = table
        if 4 + 2 * slot + 2 > size:
            return None
        offset = self.read(_U16, vtable + 4 + 2 * slot, "vtable entry")
        return at + offset if offset else None

    def follow(self, at: int, name: str) -> int:
        """The position a uoffset at ``at`` points to."""
        return at + self.read(_U32, at, name)


def read_header(path: str | os.PathLike) -> Aedat4Header:
    """Parse the magic line, the IOHeader and its infoNode; FormatError if any is damaged."""
    size = os.path.getsize(path)
    start = len(MAGIC_LINE) + 4
    with open(path, "rb") as f:
        head = f.read(start)
        if not head.startswith(MAGIC_LINE[:len(head)]) or len(head) < len(MAGIC_LINE):
            raise FormatError(path, "no AEDAT 4.0 magic line", 0)
        if len(head) < start:
            raise FormatError(path, "AEDAT 4.0 file ends inside its header", len(head))
        length = _U32.unpack_from(head, len(MAGIC_LINE))[0]
        if start + length > size or length > MAX_HEADER_BYTES:
            raise FormatError(path, f"AEDAT 4.0 header of {length} bytes does not fit in the "
                                    f"{size}-byte file (truncated or corrupt)", len(MAGIC_LINE))
        data = f.read(length)
    flat = _Flat(path, data, length, "AEDAT 4.0 IOHeader", lambda at: start + at)
    table = flat.table(flat.follow(0, "root offset"), "IOHeader table")
    at = flat.field(table, 0)
    compression = 0 if at is None else flat.read(_I32, at, "compression")
    if not 0 <= compression < len(COMPRESSIONS):
        raise flat.fail(at or 0, f"unknown compression type {compression}")
    at = flat.field(table, 1)
    table_position = -1 if at is None else flat.read(_I64, at, "dataTablePosition")
    at = flat.field(table, 2)
    if at is None:
        raise flat.fail(table[0], "no infoNode (stream descriptions)")
    text_at = flat.follow(at, "infoNode offset")
    n = flat.read(_U32, text_at, "infoNode length")
    if text_at + 4 + n > length:
        raise flat.fail(text_at, f"infoNode of {n} bytes runs past the header")
    try:
        text = data[text_at + 4:text_at + 4 + n].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise flat.fail(text_at + 4 + exc.start, "infoNode is not UTF-8") from None
    stream_id, sensor_size, camera, module = event_stream(path, text, start + text_at + 4)
    return Aedat4Header(compression, table_position, start + length, stream_id, sensor_size,
                        camera, size, module)


def event_stream(path: str | os.PathLike, text: str,
                 offset: int | None = None) -> tuple[int, tuple[int, int], str, str]:
    """(stream id, sensor size, camera, module) of the first EVTS stream the infoNode XML
    describes.

    DV lists each output stream as ``<node name="ID">`` under ``outInfo``, with attributes
    ``typeIdentifier`` and ``originalModuleName`` and an ``info`` node holding ``sizeX``,
    ``sizeY`` and ``source``.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise FormatError(path, f"AEDAT 4.0 infoNode is not valid XML ({exc})", offset) from None
    outputs = [n for n in root.iter("node") if n.get("name") == "outInfo"]
    for node in outputs[0] if outputs else []:
        name = node.get("name", "")
        if node.tag != "node" or not name.isdigit() or _attrs(node).get("typeIdentifier") != "EVTS":
            continue
        info = next((n for n in node if n.tag == "node" and n.get("name") == "info"), None)
        values = _attrs(info) if info is not None else {}
        try:
            width, height = int(values["sizeX"]), int(values["sizeY"])
        except (KeyError, ValueError, TypeError):
            raise FormatError(path, f"AEDAT 4.0 event stream {name} does not give the sensor "
                                    "size (sizeX, sizeY)", offset) from None
        if not (0 < width <= 0x8000 and 0 < height <= 0x8000):
            raise FormatError(path, f"AEDAT 4.0 event stream {name} has a bad sensor size "
                                    f"{width}x{height}", offset)
        return (int(name), (width, height), (values.get("source") or "").strip(),
                (_attrs(node).get("originalModuleName") or "").strip())
    raise FormatError(path, "AEDAT 4.0 file has no event stream", offset)


def _attrs(node: ET.Element) -> dict[str, str]:
    return {a.get("key", ""): a.text or "" for a in node if a.tag == "attr"}


def event_packet(path: str | os.PathLike, data, offset: int) -> tuple[int, int]:
    """(byte position of the first Event struct, number of events) in one decompressed
    size-prefixed EventPacket flatbuffer; ``offset`` is the packet's byte in the file."""
    if len(data) < 12:
        raise FormatError(path, f"EventPacket of {len(data)} bytes is too short", offset)
    end = 4 + _U32.unpack_from(data, 0)[0]
    if end > len(data):
        raise FormatError(path, f"EventPacket size prefix {end - 4} exceeds its {len(data)} "
                                "decompressed bytes", offset)
    flat = _Flat(path, data, end, "EventPacket", lambda at: offset)
    if bytes(data[8:12]) != b"EVTS":
        raise flat.fail(8, f"file identifier {bytes(data[8:12])!r} is not 'EVTS'")
    table = flat.table(flat.follow(4, "root offset"), "EventPacket table")
    at = flat.field(table, 0)
    if at is None:
        return end, 0  # no elements vector: an empty packet
    vector = flat.follow(at, "elements offset")
    n = flat.read(_U32, vector, "elements length")
    if vector + 4 + 16 * n > end:
        raise flat.fail(vector, f"{n} events at byte {vector + 4} run past the packet's "
                                f"{end} bytes")
    return vector + 4, n


def event_words(data, start: int, n: int) -> np.ndarray:
    """The ``n`` 16-byte DV Event structs at ``start`` (int64 timestamp, int16 x, int16 y,
    bool polarity, 3 bytes padding) as 2n native int64 words, for
    :func:`~evgrasp.io._kernels.decode_events_aedat4`; copied first when not 8-byte aligned."""
    if sys.byteorder != "little":
        raise EvgraspError("the AEDAT 4.0 reader needs a little-endian machine")
    raw = np.frombuffer(data, np.uint8, count=16 * n, offset=start)
    if raw.__array_interface__["data"][0] % 8:
        raw = raw.copy()
    return raw.view(np.int64)
