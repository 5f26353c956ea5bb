"""``evgrasp synth OUT_DIR``: write a synthetic DAVIS346 grasp dataset."""

from __future__ import annotations

import argparse
import sys

from evgrasp.cli.args import add_command, add_output_flags
from evgrasp.utils import wants_progress


def register(subparsers: argparse._SubParsersAction) -> None:
    p = add_command(
        subparsers, "synth", run,
        help="generate synthetic DAVIS346 grasp recordings (AEDAT 4.0 + labels)",
        description="Write NAME.aedat4 + NAME.csv per recording, classes.txt and manifest.json "
                    "into OUT_DIR. Same options and seed give identical files; a rerun skips "
                    "recordings already complete.")
    p.add_argument("out_dir", metavar="OUT_DIR", help="output directory (created if missing)")
    p.add_argument("--classes", type=int, default=10, help="number of object classes, 1..200 "
                   "(default 10)")
    p.add_argument("--recordings-per-class", type=int, default=4,
                   help="recordings per class (default 4)")
    p.add_argument("--seconds", type=float, default=2.0, help="length of each recording "
                   "(default 2.0)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the recordings: "
                   "trajectories, light, table, tilt, distractors, sensor noise (default 0)")
    p.add_argument("--class-seed", type=int, default=None, help="random seed of the object "
                   "classes (default: --seed); keep it and change --seed for new recordings "
                   "of the same classes")
    p.add_argument("--light", choices=("bright", "dim", "mixed"), default="bright",
                   help="scene light; mixed alternates bright and dim per class (default bright)")
    p.add_argument("--domain", choices=("egrasp", "neuro"), default="egrasp",
                   help="egrasp: one grasp per object (source task); neuro: other objects, "
                        "table, motion and noise, several grasps (default egrasp)")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (default 1); the files "
                   "do not depend on it")
    add_output_flags(p, force="regenerate every recording, overwriting files",
                     quiet="no progress bar or summary")


def run(args: argparse.Namespace) -> int:
    from evgrasp.synth import SynthOptions, generate_dataset

    opts = SynthOptions(classes=args.classes, recordings_per_class=args.recordings_per_class,
                        seconds=args.seconds, seed=args.seed, light=args.light,
                        domain=args.domain, class_seed=args.class_seed)
    manifest = generate_dataset(args.out_dir, opts, jobs=args.jobs, force=args.force,
                                progress=wants_progress(args.quiet))
    if not args.quiet:
        recs = manifest["recordings"]
        total = sum(r["events"] for r in recs)
        print(f"{args.out_dir}: {len(recs)} recordings of {len(manifest['classes'])} classes, "
              f"{total} events", file=sys.stdout)
    return 0
