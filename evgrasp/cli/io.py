"""``evgrasp info`` and ``evgrasp convert``: look into and convert event recordings."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import warnings
from collections.abc import Iterator

import numpy as np

from evgrasp.cli.args import add_command, add_output_flags, add_paths, add_quiet
from evgrasp.errors import EvgraspError
from evgrasp.events import Events
from evgrasp.io import DEFAULT_CHUNK, Recording, RecoveryWarning, open_recording, write_recording
from evgrasp.io.formats import output_descriptions, readable_titles
from evgrasp.utils import progress, wants_progress


def register(subparsers: argparse._SubParsersAction) -> None:
    info = add_command(subparsers, "info", cmd_info,
                       help="format, sensor, event count and timing of a file")
    add_paths(info, ("path", None, f"{readable_titles()} recording"))
    info.add_argument("--json", action="store_true", help="print one JSON object")
    _common(info)

    convert = add_command(subparsers, "convert", cmd_convert,
                          help="convert a recording (format by OUT's extension)",
                          description=f"Convert IN to OUT: {output_descriptions()}.")
    add_paths(convert, ("input", "IN"), ("output", "OUT"))
    add_output_flags(convert, "OUT")
    _common(convert)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--chunk", type=int, default=DEFAULT_CHUNK, metavar="N",
                        help="events per chunk read (memory bound; default %(default)d)")
    add_quiet(parser, "no progress bar, no warnings")


@contextlib.contextmanager
def _reporting(quiet: bool) -> Iterator[None]:
    """Show each RecoveryWarning as one ``evgrasp: warning:`` line (none with --quiet)."""
    with warnings.catch_warnings():
        if quiet:
            warnings.simplefilter("ignore", RecoveryWarning)
        else:
            warnings.simplefilter("always", RecoveryWarning)

            def show(message, category, *args, **kwargs):
                if issubclass(category, RecoveryWarning):
                    print(f"evgrasp: warning: {message}", file=sys.stderr)
                else:
                    original(message, category, *args, **kwargs)

            original = warnings.showwarning
            warnings.showwarning = show
        yield


def _progress(rec: Recording, chunk: int, quiet: bool) -> Iterator[Events]:
    if chunk < 1:
        raise EvgraspError(f"--chunk must be at least 1, not {chunk}")
    with progress(desc=rec.path.name, unit="ev", unit_scale=True, leave=False,
                  enabled=wants_progress(quiet)) as bar:
        for events in rec.chunks(chunk):
            bar.update(len(events))
            yield events


def summarize(rec: Recording, chunk: int = DEFAULT_CHUNK, quiet: bool = True) -> dict:
    """Read the whole file once and describe it (the object ``info --json`` prints)."""
    n = n_on = 0
    t_min = t_max = None
    for events in _progress(rec, chunk, quiet):
        n += len(events)
        n_on += int(np.count_nonzero(events.p))
        lo, hi = int(events.t.min()), int(events.t.max())
        t_min = lo if t_min is None else min(t_min, lo)
        t_max = hi if t_max is None else max(t_max, hi)
    duration = (t_max - t_min) / 1e6 if n else 0.0
    width, height = rec.sensor_size
    return {"path": str(rec.path), "format": rec.format, "camera": rec.camera, "width": width,
            "height": height, "events": n, "t_start_us": t_min, "t_end_us": t_max,
            "duration_s": duration, "event_rate_hz": n / duration if duration > 0 else None,
            "on_fraction": n_on / n if n else None,
            "skipped_non_polarity": rec.stats["skipped_non_polarity"], "stats": dict(rec.stats)}


def cmd_info(args: argparse.Namespace) -> int:
    with _reporting(args.quiet):
        rec = open_recording(args.path)
        info = summarize(rec, args.chunk, args.quiet)
    if args.json:
        print(json.dumps(info))
        return 0
    stats = info["stats"]
    rate = info["event_rate_hz"]
    lines = [f"file        {info['path']}", f"format      {info['format']}",
             f"camera      {info['camera'] or '-'}",
             f"sensor      {info['width']} x {info['height']}", f"events      {info['events']:,}"]
    if info["events"]:
        lines += [f"time        {info['t_start_us']} .. {info['t_end_us']} us",
                  f"duration    {info['duration_s']:.6f} s",
                  f"mean rate   {rate / 1e6:.3f} M events/s" if rate else "mean rate   -",
                  f"ON share    {100 * info['on_fraction']:.1f} %"]
    skipped = stats["skipped_non_polarity"] + stats["skipped_external"] + stats["skipped_invalid"]
    lines.append(f"skipped     {stats['skipped_non_polarity']:,} non-polarity, "
                 f"{stats['skipped_external']:,} external, {stats['skipped_invalid']:,} invalid"
                 if skipped else "skipped     0")
    if stats["backwards_steps"]:
        lines.append(f"backwards   {stats['backwards_steps']:,} steps back in time (largest "
                     f"{stats['max_backwards_us']} us), kept in file order")
    if stats["timestamp_wraps"]:
        lines.append(f"wraps       {stats['timestamp_wraps']} 32-bit timestamp wraps unwrapped")
    if stats["dropped_bytes"]:
        lines.append(f"dropped     {stats['dropped_bytes']} bytes of a truncated tail")
    print("\n".join(lines))
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    src, dst = args.input, args.output
    if dst.exists() and src.exists() and dst.resolve() == src.resolve():
        raise EvgraspError(f"{dst}: output is the input file")
    with _reporting(args.quiet):
        rec = open_recording(src)
        total = write_recording(dst, _progress(rec, args.chunk, args.quiet), rec.sensor_size,
                                rec.camera, force=args.force)
    if not args.quiet:
        print(f"wrote {total:,} events ({rec.sensor_size[0]} x {rec.sensor_size[1]}, "
              f"{rec.format} -> {dst.suffix.lstrip('.')}) to {dst}")
    return 0
