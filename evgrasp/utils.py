"""Small helpers shared by every command that writes files."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path

from evgrasp.errors import EvgraspError


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, force: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` only if the block succeeds.

    An interrupted or failed write leaves neither ``path`` nor the temporary file behind.
    Without ``force`` an existing ``path`` is refused with an :class:`EvgraspError`.
    """
    path = Path(path)
    if path.exists() and not force:
        raise EvgraspError(f"{path}: already exists (use --force to overwrite)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            if tmp.is_dir():
                import shutil

                shutil.rmtree(tmp, ignore_errors=True)
            else:
                tmp.unlink()


def stderr_is_terminal() -> bool:
    """Whether progress bars should be shown (only on a terminal)."""
    return sys.stderr.isatty()


def usable_cores() -> int:
    """CPU cores this process may run on (``taskset`` and cgroups included where visible)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1
