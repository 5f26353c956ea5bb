"""Small helpers shared by every command that writes files."""

from __future__ import annotations

import contextlib
import os
import queue
import sys
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TypeVar

from evgrasp.errors import EvgraspError

T = TypeVar("T")


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, force: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` only if the block succeeds.

    An interrupted or failed write leaves neither ``path`` nor the temporary file behind.
    Without ``force`` an existing ``path`` is refused with an :class:`EvgraspError`.
    """
    path = Path(path)
    if path.exists() and not force:
        raise EvgraspError(f"{path}: already exists (use --force to overwrite)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        why = ("a file is in the way" if isinstance(exc, FileExistsError | NotADirectoryError)
               else exc.strerror or str(exc))
        raise EvgraspError(f"{path}: cannot create the folder {path.parent} ({why})") from None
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


def prefetch(items: Iterable[T], depth: int = 2) -> Iterator[T]:
    """Iterate ``items`` on a background thread, up to ``depth`` items ahead of the consumer.

    For a reader whose work releases the GIL (file reads, decompression, Numba kernels), so
    that reading the next chunk overlaps processing this one. Exceptions reach the consumer
    at the item where they happened; when the consumer stops early the producer stops too.
    """
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(entry: tuple) -> bool:
        while not stop.is_set():
            try:
                q.put(entry, timeout=0.05)
                return True
            except queue.Full:
                pass
        return False

    def produce() -> None:
        it = iter(items)
        try:
            for item in it:
                if not put((_ITEM, item)):
                    return
            put((_END, None))
        except BaseException as exc:  # handed to the consumer, raised there
            put((_ERROR, exc))
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    worker = threading.Thread(target=produce, name="evgrasp-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            kind, value = q.get()
            if kind is _END:
                return
            if kind is _ERROR:
                raise value
            yield value
    finally:
        stop.set()
        worker.join()


_ITEM, _END, _ERROR = object(), object(), object()
