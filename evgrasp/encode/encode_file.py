"""Encode recordings into an HDF5 frames file (docs/formats.md), with their labels."""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import h5py
import numpy as np

from evgrasp.encode.config import EncoderConfig
from evgrasp.encode.stream import StreamEncoder
from evgrasp.errors import EvgraspError, FormatError
from evgrasp.framesfile import FramesWriter, read_compressed
from evgrasp.io.base import DEFAULT_CHUNK
from evgrasp.io.formats import READ_EXTENSIONS
from evgrasp.labels import DEFAULT_TOLERANCE_US, GraspLabels, read_classes_txt, read_labels_csv
from evgrasp.utils import atomic_output, prefetch, usable_cores
from evgrasp.utils import progress as progress_bar

#: frames read back per block when a worker's result is appended
COPY_BLOCK = 256


@dataclass
class EncodeSummary:
    """What :func:`encode_file` wrote."""

    output: Path
    n_frames: int = 0
    n_labelled: int = 0
    n_events: int = 0
    n_late: int = 0
    sources: list[str] = field(default_factory=list)
    seconds: float = 0.0
    #: recordings taken from the parts of an earlier, interrupted run of the same command
    n_resumed: int = 0

    @property
    def events_per_s(self) -> float:
        return self.n_events / self.seconds if self.seconds > 0 else 0.0


@dataclass(frozen=True)
class _Source:
    path: Path
    sensor_size: tuple[int, int]
    labels: GraspLabels | None


def list_recordings(directory: str | os.PathLike) -> list[Path]:
    """Every recording in ``directory`` (by extension), sorted by name."""
    directory = Path(directory)
    found = sorted(p for p in directory.iterdir()
                   if p.is_file() and p.suffix.lower() in READ_EXTENSIONS)
    if not found:
        raise EvgraspError(f"{directory}: no recordings ({', '.join(READ_EXTENSIONS)}) in "
                           "this directory")
    return found


def _plan(input_path: Path, labels: str | os.PathLike | None | Literal["auto"]
          ) -> tuple[list[tuple[Path, Path | None]], list[str]]:
    """(recording, labels CSV) pairs and the fixed class order, from a file or directory INPUT."""
    from evgrasp.io import detect_format

    if input_path.is_dir():
        if labels not in ("auto", None):
            raise EvgraspError("--labels names one CSV; a directory INPUT takes NAME.csv beside "
                               "each recording")
        recordings = list_recordings(input_path)
        classes_file = input_path / "classes.txt"
    else:
        detect_format(input_path)  # a clear error for a missing or unknown file, before anything
        recordings = [input_path]
        classes_file = input_path.parent / "classes.txt"
    pairs: list[tuple[Path, Path | None]] = []
    for rec in recordings:
        if labels == "auto":
            csv = rec.with_suffix(".csv")
            pairs.append((rec, csv if csv.is_file() else None))
        elif labels is None:
            pairs.append((rec, None))
        else:
            csv = Path(labels)
            if not csv.is_file():
                raise FormatError(csv, "no such labels file")
            pairs.append((rec, csv))
    classes = read_classes_txt(classes_file) if classes_file.is_file() else []
    return pairs, classes


def _open_sources(pairs: list[tuple[Path, Path | None]], classes: list[str]) -> list[_Source]:
    """Read every recording's header and parse every labels CSV before encoding anything."""
    from evgrasp.io import open_recording

    sources = []
    for rec_path, csv in pairs:
        rec = open_recording(rec_path)
        grasp_labels = None
        if csv is not None:
            grasp_labels = read_labels_csv(csv, rec.sensor_size)
            unknown = [c for c in grasp_labels.classes() if classes and c not in classes]
            if unknown:
                raise FormatError(csv, f"class {unknown[0]!r} is not in classes.txt")
        if sources and rec.sensor_size != sources[0].sensor_size:
            w, h = rec.sensor_size
            w0, h0 = sources[0].sensor_size
            raise FormatError(rec_path, f"sensor {w} x {h} differs from {w0} x {h0} of "
                                        f"{sources[0].path.name}; one frames file holds one size")
        sources.append(_Source(rec_path, rec.sensor_size, grasp_labels))
    return sources


def encode_recording(path: str | os.PathLike, cfg: EncoderConfig,
                     chunk_events: int = DEFAULT_CHUNK,
                     on_events: Callable[[int], None] | None = None
                     ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Frames of one recording, in batches: ``(frames, t_start_us, t_end_us)``, memory bounded.

    After the last batch the generator's return value is ``(n_events, n_late)``.
    """
    from evgrasp.io import open_recording

    rec = open_recording(path)
    enc = StreamEncoder(cfg, rec.sensor_size)
    for chunk in prefetch(rec.chunks(max_events=chunk_events)):  # read ahead while encoding
        yield from enc.iter_push(chunk)
        if on_events is not None:
            on_events(len(chunk))
    yield from enc.iter_flush()
    return enc.n_events, enc.n_late


def _worker(path: str, cfg: EncoderConfig, chunk_events: int, out: str) -> None:
    """Encode one recording into its part file (runs in a subprocess)."""
    try:
        _encode_to_part(path, cfg, chunk_events, out, threads=1)
    except EvgraspError as exc:
        raise EvgraspError(str(exc)) from None  # FormatError's arguments do not survive pickling


def _encode_to_part(path: str, cfg: EncoderConfig, chunk_events: int, out: str,
                    threads: int | None = None) -> None:
    """Frames and window starts of one recording in a part file, lzf-compressed here so that
    the parent copies the compressed chunks as they are. The part appears only when complete
    (with its event counts as attributes), so an interrupted run can be resumed from it."""
    gen = encode_recording(path, cfg, chunk_events)
    with atomic_output(out, force=True) as tmp, contextlib.ExitStack() as stack:
        writer = None  # made at the first frames, closed with the stack
        while True:
            try:
                frames, ts, te = next(gen)
            except StopIteration as stop:
                n_events, n_late = stop.value
                break
            if writer is None:
                _, c, h, w = frames.shape
                writer = stack.enter_context(FramesWriter(tmp, cfg.channels, (w, h),
                                                          threads=threads))
            writer.append(frames, ts, te, copy=False)
        counts = {"n_events": n_events, "n_late": n_late}
        if writer is None:  # a recording without events: a part without frames
            with h5py.File(tmp, "w") as f:
                f.attrs.update(counts)
        else:
            writer.attrs.update(counts)


def parts_dir(output_path: str | os.PathLike) -> Path:
    """Where :func:`encode_file` keeps the finished recordings of a directory INPUT until the
    output is complete; a rerun of an interrupted command takes them from there."""
    output_path = Path(output_path)
    return output_path.with_name(f".{output_path.name}.parts")


def _part_name(src: Path, cfg: EncoderConfig) -> str:
    """A part's file name: a digest of the recording (path, size, modification time), the
    encoder settings and the evgrasp version, so a part is reused only for the same work."""
    from evgrasp import __version__

    st = src.stat()
    key = repr((os.fspath(src.resolve()), st.st_size, st.st_mtime_ns,
                sorted(cfg.to_attrs().items()), __version__))
    return hashlib.sha256(key.encode()).hexdigest()[:24] + ".h5"


def encode_file(input_path: str | os.PathLike, output_path: str | os.PathLike,
                cfg: EncoderConfig | None = None,
                labels: str | os.PathLike | None | Literal["auto"] = "auto",
                label_tolerance_us: int = DEFAULT_TOLERANCE_US, force: bool = False,
                jobs: int | None = None, progress: bool = False,
                chunk_events: int = DEFAULT_CHUNK) -> EncodeSummary:
    """Encode a recording, or every recording of a directory, into one frames file.

    ``labels="auto"`` takes ``NAME.csv`` beside each recording when present; a path names the
    CSV of a single recording; None attaches none. A ``classes.txt`` beside the recording (in
    the directory) fixes the class order. ``jobs`` > 1 encodes the recordings of a directory
    in parallel processes (None: one per usable core, at most one per recording); the output is
    identical for any ``jobs``. The output appears only
    when complete (temporary file renamed).
    """
    cfg = cfg or EncoderConfig()
    if label_tolerance_us < 0:
        raise EvgraspError(f"label tolerance must not be negative, not {label_tolerance_us} us")
    if jobs is not None and jobs < 1:
        raise EvgraspError(f"--jobs must be at least 1, not {jobs}")
    started = time.perf_counter()
    input_path, output_path = Path(input_path), Path(output_path)
    pairs, classes = _plan(input_path, labels)
    sources = _open_sources(pairs, classes)
    jobs = min(usable_cores(), len(sources)) if jobs is None else jobs
    summary = EncodeSummary(output_path)
    attrs = {**cfg.to_attrs(), "label_tolerance_us": int(label_tolerance_us)}
    bar = progress_bar(unit="ev", unit_scale=True, desc="encode", smoothing=0.1,
                       enabled=progress)
    work = parts_dir(output_path) if len(sources) > 1 else None
    with atomic_output(output_path, force=force) as tmp:
        with FramesWriter(tmp, cfg.channels, sources[0].sensor_size, classes=classes,
                          attrs=attrs) as writer:
            for index, batches in _encoded(sources, cfg, jobs, chunk_events, work, bar, summary):
                src = sources[index]
                rec_index = writer.add_source(os.fspath(src.path))
                summary.sources.append(os.fspath(src.path))
                while True:
                    try:
                        frames, ts, te = next(batches)
                    except StopIteration as stop:
                        n_events, n_late = stop.value
                        break
                    names, grasps = _labels_for(src.labels, te, label_tolerance_us)
                    if isinstance(frames, list):  # compressed chunks from a worker
                        writer.append_compressed(frames, ts, te, names, grasps, recording=rec_index)
                    else:
                        writer.append(frames, ts, te, names, grasps, recording=rec_index,
                                      copy=False)  # every batch is a new array
                    summary.n_frames += len(frames)
                    summary.n_labelled += sum(n is not None for n in names)
                summary.n_events += n_events
                summary.n_late += n_late
    bar.close()
    if work is not None:
        shutil.rmtree(work, ignore_errors=True)
    summary.seconds = time.perf_counter() - started
    return summary


def _labels_for(grasp_labels: GraspLabels | None, t_end_us: np.ndarray, tolerance_us: int
                ) -> tuple[list[str | None], list[np.ndarray]]:
    if grasp_labels is None or len(grasp_labels) == 0:
        empty = np.zeros((0, 4, 2), np.float32)
        return [None] * len(t_end_us), [empty] * len(t_end_us)
    found = [grasp_labels.for_window(int(te), tolerance_us) for te in t_end_us]
    return [c for c, _ in found], [r for _, r in found]


def _encoded(sources: list[_Source], cfg: EncoderConfig, jobs: int, chunk_events: int,
             work: Path | None, bar, summary: EncodeSummary) -> Iterator[tuple[int, Iterator]]:
    """(source index, batches generator) in source order.

    One recording is encoded straight into the output. Several go through part files in
    ``work`` (one per recording, by worker processes when ``jobs`` > 1): parts finished by an
    earlier run that was interrupted are taken as they are (``summary.n_resumed``), and the
    parts stay when this run fails, so that running it again resumes.
    """
    if work is None:
        for i, src in enumerate(sources):
            yield i, encode_recording(src.path, cfg, chunk_events, on_events=bar.update)
        return
    work.mkdir(parents=True, exist_ok=True)
    parts = [os.fspath(work / _part_name(s.path, cfg)) for s in sources]
    done = [os.path.exists(p) for p in parts]
    summary.n_resumed = sum(done)
    try:
        with contextlib.ExitStack() as stack:
            if jobs > 1:
                pool = stack.enter_context(ProcessPoolExecutor(max_workers=jobs))
                futures: list[Future | None] = [
                    None if d else pool.submit(_worker, os.fspath(s.path), cfg, chunk_events, p)
                    for s, p, d in zip(sources, parts, done, strict=True)]
                stack.callback(lambda: [f.cancel() for f in futures if f is not None])
            for i, part in enumerate(parts):
                if not done[i] and jobs > 1:
                    futures[i].result()
                elif not done[i]:
                    _encode_to_part(os.fspath(sources[i].path), cfg, chunk_events, part)
                yield i, _read_back(part, cfg.window_us, bar)
    finally:
        with contextlib.suppress(OSError):
            work.rmdir()  # only if no part was finished


def _read_back(part: str, window_us: int, bar) -> Iterator:
    """A part's frames as ``(compressed chunks, t_start, t_end)`` batches; returns its
    ``(n_events, n_late)``."""
    with h5py.File(part, "r") as f:
        n_events, n_late = int(f.attrs["n_events"]), int(f.attrs["n_late"])
        if "frames" in f:
            frames, t_start = f["frames"], f["t_start_us"][:]
            for a in range(0, len(t_start), COPY_BLOCK):
                ts = t_start[a:a + COPY_BLOCK]
                yield read_compressed(frames, a, a + len(ts)), ts, ts + window_us
    bar.update(n_events)
    return n_events, n_late
