"""Tell an event file's format from its first bytes (the magic line), never from its name."""

from __future__ import annotations

import os
from pathlib import Path

from evgrasp.errors import FormatError
from evgrasp.io.formats import REGISTRY, WRITE_EXTENSIONS, output_choices


def detect_format(path: str | os.PathLike) -> str:
    """The name of the registered format whose magic line starts the file ("aedat2", "aedat3",
    "aedat4", "npy"); FormatError otherwise."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            head = f.read(64)
    except IsADirectoryError:
        raise FormatError(path, "is a directory, not an event file") from None
    except FileNotFoundError:
        raise FormatError(path, "no such file") from None
    except OSError as exc:
        raise FormatError(path, f"cannot read: {exc.strerror or exc}") from None
    if not head:
        raise FormatError(path, "file is empty", 0)
    for fmt in REGISTRY:
        if fmt.readable and head.startswith(fmt.magic):
            return fmt.name
    if head.startswith(b"#!AER-DAT"):
        version = head[9:12]
        shown = head[:16].split(b"\n")[0].strip().decode("latin1")
        if version == b"3.0":
            raise FormatError(path, f"AEDAT 3.0 ({shown!r}) is not supported; convert it with "
                                    "DV or cAER to AEDAT 3.1 or 4.0", 0)
        raise FormatError(path, f"unsupported AEDAT version {shown!r}", 0)
    raise FormatError(path, "no AEDAT magic line ('#!AER-DAT2.0', '3.1' or '4.0') and not a "
                            ".npy file (AEDAT 1.0 and raw files are not supported)", 0)


def format_for_output(path: str | os.PathLike) -> str:
    """The format that a file named ``path`` is written in (by its extension)."""
    suffix = Path(path).suffix.lower()
    if suffix not in WRITE_EXTENSIONS:
        raise FormatError(path, f"unknown output extension {suffix!r} (use {output_choices()})")
    return WRITE_EXTENSIONS[suffix]
