"""The AEDAT 4.0 container, built by hand with NumPy: header, event packets, data table.

Layout (iniVation, "AEDAT 4.0" file format; flatbuffer schemas IOHeader, EventPacket and
FileDataTable of dv-processing)::

    "#!AER-DAT4.0\\r\\n"  int32 size  IOHeader flatbuffer ("IOHE")
    per packet:         int32 stream id, int32 size, LZ4 frame of a size-prefixed
                        EventPacket flatbuffer ("EVTS": a vector of 16-byte Event structs)
    at the end:         LZ4 frame of a size-prefixed FileDataTable flatbuffer ("FTAB"),
                        no packet header; the IOHeader's dataTablePosition points at it

The flatbuffers have fixed shapes, so their bytes are laid out here directly, field for field
as dv-processing 2.0's writer lays them out (the fixed parts are the same bytes), instead of
going through a flatbuffer builder one event at a time. Integers are little-endian.
"""

from __future__ import annotations

import struct

import numpy as np

MAGIC_LINE = b"#!AER-DAT4.0\r\n"
#: IOHeader CompressionType: NONE, LZ4, LZ4_HIGH, ZSTD, ZSTD_HIGH
COMPRESSION_LZ4 = 1

#: struct dv.Event: int64 timestamp, int16 x, int16 y, bool polarity, 3 bytes of padding
EVENT_STRUCT = np.dtype({"names": ["t", "x", "y", "p"],
                         "formats": ["<i8", "<i2", "<i2", "u1"],
                         "offsets": [0, 8, 10, 12], "itemsize": 16})

#: bytes of a size-prefixed EventPacket before its first Event struct
EVENT_PACKET_HEAD = 32

#: one FileDataTable entry: the FileDataDefinition table (44 bytes) plus 4 bytes that keep the
#: next entry's int64 fields 8-byte aligned
TABLE_ENTRY = np.dtype({"names": ["vtable", "stream_id", "size", "byte_offset", "num_elements",
                                  "t_start", "t_end"],
                        "formats": ["<i4", "<i4", "<i4", "<i8", "<i8", "<i8", "<i8"],
                        "offsets": [0, 4, 8, 12, 20, 28, 36], "itemsize": 48})
#: vtable of FileDataDefinition: its size, the table's size, then the field offsets in schema
#: order (ByteOffset, PacketInfo, NumElements, TimestampStart, TimestampEnd)
_ENTRY_VTABLE = struct.pack("<7H", 14, 44, 12, 4, 20, 28, 36)


def _xml_text(text: str) -> str:
    """``text`` escaped for XML character data (``xml.sax.saxutils.escape`` would import
    urllib and http.client, 15-20 ms of every command's start-up)."""
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def info_xml(sensor_size: tuple[int, int], camera: str, module: str) -> str:
    """The IOHeader's infoNode: one event stream, id 0, as dv-processing describes it."""
    width, height = int(sensor_size[0]), int(sensor_size[1])
    i1, i2, i3, i4 = (" " * (4 * k) for k in range(1, 5))
    attrs = [("compression", "string", "LZ4"), ("originalModuleName", "string", module),
             ("originalOutputName", "string", "events"),
             ("typeDescription", "string", "Array of events (polarity ON/OFF)."),
             ("typeIdentifier", "string", "EVTS")]
    info = [("sizeX", "int", str(width)), ("sizeY", "int", str(height)),
            ("source", "string", camera)]

    def attr(indent: str, key: str, kind: str, value: str) -> str:
        return f'{indent}<attr key="{key}" type="{kind}">{_xml_text(value)}</attr>\n'

    return ('<dv version="2.0">\n'
            f'{i1}<node name="outInfo" path="/outInfo/">\n'
            f'{i2}<node name="0" path="/outInfo/0/">\n'
            + "".join(attr(i3, *a) for a in attrs)
            + f'{i3}<node name="info" path="/outInfo/0/info/">\n'
            + "".join(attr(i4, *a) for a in info)
            + f"{i3}</node>\n{i2}</node>\n{i1}</node>\n</dv>\n")


def io_header(info: str, data_table_position: int, compression: int = COMPRESSION_LZ4) -> bytes:
    """The int32 size and the IOHeader flatbuffer that follow the magic line.

    Its length does not depend on ``data_table_position``, so the writer can put a placeholder
    first and overwrite it in place once the data table is written.
    """
    text = info.encode("utf-8")
    body = bytearray()
    body += struct.pack("<I4s6x", 24, b"IOHE")           # root table at 24, file identifier
    body += struct.pack("<5H", 10, 24, 4, 12, 8)         # vtable: compression, position, info
    body += struct.pack("<iiIq4x", 10, compression, 16, data_table_position)
    body += struct.pack("<I", len(text)) + text + b"\0"  # infoNode string at 48
    body += b"\0" * (-len(body) % 4)
    return struct.pack("<I", len(body)) + bytes(body)


def event_packet_head(n_events: int) -> bytes:
    """The 32 bytes of a size-prefixed EventPacket before its ``n_events`` Event structs."""
    return struct.pack("<II4s2x3HiII", 28 + 16 * n_events, 16, b"EVTS", 6, 8, 4, 6, 4,
                       n_events)


def data_table(packets: list[tuple[int, int, int, int, int, int]]) -> bytes:
    """The size-prefixed FileDataTable flatbuffer indexing ``packets``: per packet (stream id,
    compressed size, byte offset of the compressed body, events, first t, last t)."""
    n = len(packets)
    vtable_at = 32 + 4 * n                            # after the vector of entry offsets
    first = vtable_at + len(_ENTRY_VTABLE)
    first += (4 - first) % 8                          # entry tables start at 4 mod 8
    at = first + TABLE_ENTRY.itemsize * np.arange(n, dtype=np.int64)
    offsets = (at - (32 + 4 * np.arange(n, dtype=np.int64))).astype("<u4")
    table = np.zeros(n, TABLE_ENTRY)                  # zeros: the padding bytes too
    if n:
        columns = np.array(packets, np.int64).T
        for name, column in zip(TABLE_ENTRY.names[1:], columns, strict=True):
            table[name] = column
    table["vtable"] = at - vtable_at
    head = struct.pack("<II4s2x3HiII", 0, 16, b"FTAB", 6, 8, 4, 6, 4, n)
    gap = b"\0" * (first - vtable_at - len(_ENTRY_VTABLE))
    out = bytearray(head + offsets.tobytes() + _ENTRY_VTABLE + gap + table.tobytes())
    out[:4] = struct.pack("<I", len(out) - 4)
    return bytes(out)
