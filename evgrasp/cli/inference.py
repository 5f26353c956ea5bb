"""``evgrasp predict``, ``evgrasp export`` and ``evgrasp stream``: use a trained model."""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path

from evgrasp.cli.args import add_command, add_output_flags, add_paths, add_quiet
from evgrasp.errors import EvgraspError
from evgrasp.utils import atomic_output, progress, wants_progress

MODEL = ("model", "MODEL", "Lightning .ckpt or exported .onnx")


def register(subparsers: argparse._SubParsersAction) -> None:
    from evgrasp.io.formats import readable_titles
    from evgrasp.video import video_choices

    formats = readable_titles()
    p = add_command(
        subparsers, "predict", cmd_predict,
        help="class and grasp box per window of a frames file or recording",
        description="Predict every window of INPUT (a frames file, or a raw recording encoded "
                    "with the encoder settings stored in MODEL) and write one CSV row per window.")
    add_paths(p, MODEL, ("input", "INPUT", f"frames file (.h5) or recording ({formats})"))
    p.add_argument("--out", type=Path, metavar="CSV", help="write the rows here (default: stdout)")
    p.add_argument("--render", type=Path, metavar="VIDEO|DIR",
                   help=f"draw frames with boxes: {video_choices('/')} video, anything else a "
                        "PNG folder")
    p.add_argument("--render-scale", type=float, default=2.0, metavar="X",
                   help="picture size in sensor pixels times X (default %(default)g)")
    p.add_argument("--labels", type=Path, metavar="CSV",
                   help="labels of a raw recording (default: RECORDING.csv beside it, if present)")
    p.add_argument("--batch-size", type=_positive, default=32, metavar="N",
                   help="windows per inference call (default %(default)d)")
    add_output_flags(p, force="overwrite --out / --render outputs")
    _model_options(p)

    e = add_command(
        subparsers, "export", cmd_export, help="export a checkpoint to ONNX (needs evgrasp[deploy])",
        description="Write MODEL.ckpt as ONNX (dynamic batch axis; encoder settings, class names, "
                    "input and sensor size in the metadata) and check it against PyTorch.")
    add_paths(e, ("model", "CKPT"), ("out", "OUT.onnx"))
    e.add_argument("--opset", type=_positive, metavar="N", help="ONNX opset (default: exporter's)")
    e.add_argument("--no-verify", action="store_true", help="skip the ONNX Runtime comparison")
    e.add_argument("--int8-dense", action="store_true",
                   help="store the dense layers' weights as int8 (faster at batch 1, outputs "
                        "within 0.02 of PyTorch instead of 1e-4)")
    add_output_flags(e, "OUT.onnx", quiet="no summary line, no warnings")

    s = add_command(
        subparsers, "stream", cmd_stream,
        help="classify a live DV stream or a replayed recording window by window",
        description=f"SOURCE is a recording ({formats}; replayed at its real speed) or "
                    "tcp://HOST:PORT (a DV network stream). Windows the model cannot keep up "
                    "with are dropped and counted; latency percentiles are printed at the end.")
    s.add_argument("source", metavar="SOURCE", help="recording path or tcp://HOST:PORT")
    add_paths(s, MODEL)
    s.add_argument("--as-fast-as-possible", action="store_true",
                   help="replay without waiting for the recording's clock (nothing is dropped)")
    s.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="replay X times real speed (default %(default)g)")
    s.add_argument("--json", action="store_true", help="one JSON object per window, then a summary")
    s.add_argument("--queue-size", type=_positive, default=2, metavar="N",
                   help="windows that may wait for the model before the oldest is dropped "
                        "(default %(default)d)")
    s.add_argument("--max-windows", type=_positive, metavar="N", help="stop after N windows")
    _model_options(s)


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, not {value}")
    return value


def _model_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--resize-sensor", action="store_true",
                        help="accept a sensor other than the model's training sensor (resized)")
    parser.add_argument("--runtime", choices=("auto", "torch", "onnxruntime", "openvino"),
                        default="auto",
                        help="what runs MODEL: torch (.ckpt), onnxruntime (.onnx, or a .ckpt "
                             "exported in memory: 2-3 s at start), openvino (either, needs "
                             "evgrasp[openvino]); default auto: the fastest on this CPU "
                             "(openvino on CPUs with bf16 units, else onnxruntime when "
                             "installed, else torch)")
    parser.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                        help="fp32 or bf16 for torch and openvino; default auto: bf16 where the "
                             "CPU has bf16 units (AMX / AVX512-BF16), else fp32")
    parser.add_argument("--threads", type=_positive, metavar="N",
                        help="inference threads (default: all usable cores)")
    add_quiet(parser, "no progress bar, summary or warnings")


@contextlib.contextmanager
def _warnings_as_lines(quiet: bool) -> Iterator[None]:
    """Our warnings as one ``evgrasp: warning:`` line each (none with --quiet)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        if not quiet:
            from evgrasp.inference.spec import InferenceWarning

            warnings.simplefilter("always", InferenceWarning)

            def show(message, category, *args, **kwargs):
                print(f"evgrasp: warning: {message}", file=sys.stderr)

            warnings.showwarning = show
        yield


def _load(args: argparse.Namespace):
    from evgrasp.inference import Predictor

    return Predictor.from_checkpoint(args.model, precision=args.precision, threads=args.threads,
                                     resize_sensor=args.resize_sensor, runtime=args.runtime)


def _say_choice(args: argparse.Namespace, predictor) -> None:
    """The runtime and precision in use, and why (once the input has opened: bad input stays
    one line)."""
    if not args.quiet:
        print(f"evgrasp: {predictor.choice}", file=sys.stderr)


def _fmt(value: object) -> object:
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.6g}"
    return value


def cmd_predict(args: argparse.Namespace) -> int:
    from evgrasp.inference.render import FrameSink, draw
    from evgrasp.inference.sources import open_input

    for out in (args.out, args.render):
        if out is not None and out.exists() and not args.force:
            raise EvgraspError(f"{out}: already exists (use --force to overwrite)")
    if not args.input.exists():
        raise EvgraspError(f"{args.input}: no such file")
    with _warnings_as_lines(args.quiet):
        predictor = _load(args)
        info, batches = open_input(predictor, args.input, args.labels, args.batch_size)
        _say_choice(args, predictor)
        columns = ["t_start_us", "t_end_us", "class", "prob", "x_min", "y_min", "x_max", "y_max"]
        if info.has_labels:
            columns += ["true_class", "iou"]
        text = io.StringIO()
        writer = csv.DictWriter(text, columns, lineterminator="\n")
        writer.writeheader()
        sink = (FrameSink(args.render, 1e6 / info.stride_us, args.force)
                if args.render is not None else None)
        bar = progress(info.n_windows, unit="window", desc="predict",
                       enabled=wants_progress(args.quiet))
        n = n_labelled = n_correct = 0
        iou_sum = 0.0
        try:
            for batch in batches:
                preds = batch.preds
                for i, row in enumerate(preds.rows()):
                    writer.writerow({k: _fmt(row[k]) for k in columns})
                    if info.has_labels and preds.true_class[i] is not None:
                        n_labelled += 1
                        n_correct += row["class"] == preds.true_class[i]
                        iou_sum += 0.0 if math.isnan(row["iou"]) else row["iou"]
                    if sink is not None:
                        truth = batch.true_boxes[i] if batch.true_boxes is not None else ()
                        true_class = preds.true_class[i] if info.has_labels else None
                        iou = float(preds.iou[i]) if info.has_labels else None
                        sink.write(draw(batch.frames[i], info.sensor_size, row["class"],
                                        row["prob"], preds.box[i], true_class, truth, iou,
                                        args.render_scale))
                n += len(preds)
                bar.update(len(preds))
        except BaseException:
            if sink is not None:
                sink.close(ok=False)
            raise
        finally:
            bar.close()
        if sink is not None:
            sink.close(ok=True)
        if args.out is None:
            sys.stdout.write(text.getvalue())
        else:
            with atomic_output(args.out, force=args.force) as tmp:
                tmp.write_text(text.getvalue(), encoding="utf-8")
        if not args.quiet:
            line = f"{n} windows predicted"
            if n_labelled:
                line += (f"; {n_labelled} labelled: accuracy {n_correct / n_labelled:.4f}, "
                         f"mean IoU {iou_sum / n_labelled:.4f}")
            print(line, file=sys.stderr)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    if args.model.suffix.lower() == ".onnx":
        raise EvgraspError(f"{args.model}: already an ONNX model; export takes a .ckpt")
    if args.out.exists() and not args.force:
        raise EvgraspError(f"{args.out}: already exists (use --force to overwrite)")
    from evgrasp.inference.checkpoint import load_checkpoint
    from evgrasp.inference.onnx_export import INT8_TOLERANCE, TOLERANCE, export_onnx

    with _warnings_as_lines(args.quiet):
        spec, net = load_checkpoint(args.model)
        diffs = export_onnx(spec, net, args.out, force=args.force, opset=args.opset,
                            verify=not args.no_verify, int8_dense=args.int8_dense)
    if not args.quiet:
        tolerance = INT8_TOLERANCE if args.int8_dense else TOLERANCE
        check = (f"; max |ONNX - PyTorch|: prob {diffs['prob']:.1e}, box {diffs['box']:.1e} "
                 f"(tolerance {tolerance:g})" if diffs else "")
        print(f"wrote {args.out} ({spec.model}, {spec.num_classes} classes, input "
              f"{spec.input_size[0]}x{spec.input_size[1]}){check}", file=sys.stderr)
    return 0


def cmd_stream(args: argparse.Namespace) -> int:
    from evgrasp.inference.stream import open_source, run_stream, warm_up

    with _warnings_as_lines(args.quiet):
        predictor = _load(args)
        cfg = predictor.encoder_config()
        warm_up(predictor, cfg, predictor.spec.sensor_size)  # before a live stream is opened
        source = open_source(args.source, args.as_fast_as_possible, args.speed,
                             math.gcd(cfg.window_us, cfg.stride_us))
        _say_choice(args, predictor)

        def show(row: dict) -> None:
            if args.json:
                box = [round(row[k], 2) for k in ("x_min", "y_min", "x_max", "y_max")]
                out = {"t_start_us": row["t_start_us"], "t_end_us": row["t_end_us"],
                       "class": row["class"], "prob": round(row["prob"], 5), "box": box,
                       "latency_ms": round(row["latency_ms"], 3)}
                print(json.dumps(out), flush=True)
            else:
                print(f"{row['t_end_us']} {row['class']} {row['prob']:.3f} box "
                      f"{row['x_min']:.1f},{row['y_min']:.1f},{row['x_max']:.1f},{row['y_max']:.1f}"
                      f" latency {row['latency_ms']:.1f} ms", flush=True)

        stats = run_stream(predictor, source, show, args.queue_size, args.max_windows, warm=False)
    summary = stats.summary()
    if args.json:
        print(json.dumps({"summary": summary}), flush=True)
    else:
        lat = summary["latency_ms"]
        print(f"{stats.windows} windows, {stats.predicted} predicted, {stats.dropped} dropped; "
              f"latency ms p50 {lat['p50']:.1f} p90 {lat['p90']:.1f} p99 {lat['p99']:.1f} "
              f"max {lat['max']:.1f}", flush=True)
    return 130 if stats.interrupted else 0
