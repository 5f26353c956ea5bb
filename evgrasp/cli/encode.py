"""``evgrasp encode`` (recordings -> HDF5 frames file) and ``evgrasp show`` (frames -> images)."""

from __future__ import annotations

import argparse
import dataclasses
import gc
import sys
import warnings
from pathlib import Path

from evgrasp.cli.args import add_command, add_output_flags, add_paths
from evgrasp.errors import EvgraspError
from evgrasp.utils import wants_progress

QUIET = "no progress bar, no summary line"


def encoder_defaults() -> dict[str, object]:
    """``EncoderConfig``'s field defaults (the one place they are written), by field name."""
    from evgrasp.encode.config import EncoderConfig

    return {f.name: f.default for f in dataclasses.fields(EncoderConfig)}


def register(subparsers: argparse._SubParsersAction) -> None:
    from evgrasp.io import DEFAULT_CHUNK
    from evgrasp.io.formats import READ_EXTENSIONS
    from evgrasp.labels import DEFAULT_TOLERANCE_US
    from evgrasp.video import video_choices

    d = encoder_defaults()
    enc = add_command(
        subparsers, "encode", cmd_encode,
        help="encode recordings into an HDF5 frames file (frequency, SAE, LIF)",
        description=f"Encode INPUT (a recording, or a directory of {'/'.join(READ_EXTENSIONS)} "
                    "recordings) into OUTPUT.h5: one frame per window, labels from NAME.csv "
                    "beside each recording, class order from classes.txt if present.")
    add_paths(enc, ("input", "INPUT"), ("output", "OUTPUT.h5"))
    # the defaults are EncoderConfig's, the help shows them (argparse's %(default))
    enc.add_argument("--window-ms", type=float, default=d["window_us"] / 1000,
                     help="window length (default %(default)g)")
    enc.add_argument("--stride-ms", type=float, default=None,
                     help="start-to-start distance of windows (default: the window)")
    enc.add_argument("--start-us", type=int, default=None,
                     help="start of window 0 in microseconds (default: the first event)")
    enc.add_argument("--channels", default=",".join(d["channels"]),
                     help="comma-separated encodings, in channel order (default %(default)s)")
    enc.add_argument("--lif-leak", type=float, default=d["lif_leak_per_ms"], metavar="PER_MS",
                     help="LIF leak per millisecond (default %(default)g)")
    enc.add_argument("--lif-weight", type=float, default=d["lif_weight"],
                     help="LIF input weight (default %(default)g)")
    enc.add_argument("--lif-threshold", type=float, default=d["lif_threshold"],
                     help="LIF spike threshold (default %(default)g)")
    side = 2 * d["lif_reset_radius"] + 1
    enc.add_argument("--lif-reset-radius", type=int, default=d["lif_reset_radius"], metavar="PX",
                     help=f"a spike resets V within this many pixels (default %(default)d: a "
                          f"{side} x {side} square)")
    labels = enc.add_mutually_exclusive_group()
    labels.add_argument("--labels", type=Path, default=None, metavar="FILE.csv",
                        help="labels CSV of a single recording (default: INPUT's .csv beside it)")
    labels.add_argument("--no-labels", action="store_true", help="attach no labels")
    enc.add_argument("--label-tolerance-ms", type=float, default=DEFAULT_TOLERANCE_US / 1000,
                     help="latest label at most this long before a window's end "
                          "(default %(default)g)")
    enc.add_argument("--jobs", type=int, default=None, metavar="N",
                     help="recordings of a directory encoded in N processes (default: one per "
                          "usable core, at most one per recording)")
    enc.add_argument("--chunk", type=int, default=DEFAULT_CHUNK, metavar="N",
                     help="events read per chunk (memory bound; default %(default)d)")
    add_output_flags(enc, "OUTPUT", quiet=QUIET)

    show = add_command(
        subparsers, "show", cmd_show,
        help="write frames as PNG images or an MP4 video, labels drawn",
        description="Write frames of FRAMES.h5, channels side by side with the label's box and "
                    "grasp rectangles, as OUT/frame_NNNNNN.png (OUT a directory) or as a video "
                    f"(OUT ending {video_choices()}).")
    add_paths(show, ("frames", "FRAMES.h5"), ("out", "OUT"))
    show.add_argument("--start", type=int, default=0, help="first frame (default 0)")
    show.add_argument("--stop", type=int, default=None, help="stop before this frame (default: end)")
    show.add_argument("--every", type=int, default=1, metavar="N", help="every Nth frame (default 1)")
    show.add_argument("--fps", type=float, default=None,
                      help="video frame rate (default: real time, 1 s / stride / N)")
    show.add_argument("--scale", type=int, default=1, help="integer zoom (default 1)")
    add_output_flags(show, "OUT", quiet=QUIET)


def ms_to_us(name: str, ms: float | None) -> int | None:
    """Milliseconds from the command line to whole microseconds."""
    if ms is None:
        return None
    us = ms * 1000.0
    if not abs(us - round(us)) < 1e-6:
        raise EvgraspError(f"{name} {ms} ms is not a whole number of microseconds")
    return int(round(us))


def cmd_encode(args: argparse.Namespace) -> int:
    from evgrasp.encode import EncoderConfig
    from evgrasp.encode.encode_file import encode_file
    from evgrasp.io import RecoveryWarning

    cfg = EncoderConfig(window_us=ms_to_us("--window-ms", args.window_ms),
                        stride_us=ms_to_us("--stride-ms", args.stride_ms), t0_us=args.start_us,
                        channels=args.channels, lif_leak_per_ms=args.lif_leak,
                        lif_weight=args.lif_weight, lif_threshold=args.lif_threshold,
                        lif_reset_radius=args.lif_reset_radius)
    if args.chunk < 1:
        raise EvgraspError(f"--chunk must be at least 1, not {args.chunk}")
    tolerance = ms_to_us("--label-tolerance-ms", args.label_tolerance_ms)
    labels = None if args.no_labels else (args.labels or "auto")
    # the imported modules' objects (numba's alone are hundreds of thousands) live as long as
    # the process: frozen, the full collections that the run's small allocations trigger skip
    # them (30-60 ms of a 20 M-event encode)
    gc.freeze()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore" if args.quiet else "always", RecoveryWarning)
        summary = encode_file(args.input, args.output, cfg, labels=labels,
                              label_tolerance_us=tolerance, force=args.force, jobs=args.jobs,
                              progress=wants_progress(args.quiet),
                              chunk_events=args.chunk)
    if not args.quiet:
        late = f", {summary.n_late} late events" if summary.n_late else ""
        resumed = (f" ({summary.n_resumed} resumed from an interrupted run)"
                   if summary.n_resumed else "")
        print(f"wrote {summary.output}: {summary.n_frames} frames ({summary.n_labelled} labelled) "
              f"from {summary.n_events} events of {len(summary.sources)} recording(s){resumed}{late} in "
              f"{summary.seconds:.2f} s ({summary.events_per_s / 1e6:.1f} M events/s)")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from evgrasp.encode.show import show

    n = show(args.frames, args.out, start=args.start, stop=args.stop, every=args.every,
             fps=args.fps, scale=args.scale, force=args.force,
             progress=wants_progress(args.quiet))
    if not args.quiet:
        print(f"wrote {args.out}: {n} frames", file=sys.stdout)
    return 0
