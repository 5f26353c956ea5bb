"""The one error type that the CLI turns into a single line and exit status 2."""

from __future__ import annotations

import os


class EvgraspError(Exception):
    """A problem with the user's input (file, option, label) that is not a bug in evgrasp.

    The CLI prints ``evgrasp: error: <message>`` and exits with status 2, no traceback.
    """


class FormatError(EvgraspError):
    """A file that cannot be understood: names the file, the byte offset where known, the problem."""

    def __init__(self, path: str | os.PathLike | None, problem: str, offset: int | None = None):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        self.offset = offset
        where = self.path or "<input>"
        if offset is not None:
            where = f"{where} (byte {offset})"
        super().__init__(f"{where}: {problem}")
