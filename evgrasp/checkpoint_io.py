"""Reading checkpoint files safely: tensors and plain values only, never pickled code."""

from __future__ import annotations

import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from evgrasp.errors import EvgraspError, FormatError


def load_weights_only(path: str | os.PathLike, what: str = "checkpoint") -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU, every failure one :class:`EvgraspError`.

    ``weights_only`` rebuilds only tensors and plain containers; a file holding any other
    pickled object is refused (loading it could run code). ``what`` names the file in messages.
    """
    path = Path(path)
    if not path.is_file():
        raise EvgraspError(f"{path}: no such {what}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"GLOBAL (\S+) was not an allowed global", str(exc))
        if found or "Unsupported global" in str(exc):
            obj = f" ({found.group(1)})" if found else ""
            raise FormatError(path, f"refused: the {what} holds a Python object{obj} other than "
                                    "tensors and plain values; loading it could run code") from None
        raise FormatError(path, f"not a readable {what} (corrupt or truncated)") from None
    except (RuntimeError, EOFError, OSError, ValueError, zipfile.BadZipFile, KeyError,
            AttributeError, TypeError, IndexError):
        raise FormatError(path, f"not a readable {what} (corrupt or truncated)") from None
