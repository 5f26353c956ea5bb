"""``evgrasp experiment NAME``: remake one of seed 004's tables as a plan of evgrasp runs."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from evgrasp.cli.args import add_command, add_quiet


def register(subparsers: argparse._SubParsersAction) -> None:
    from evgrasp.experiments.plan import EXPERIMENTS, SCALES

    p = add_command(
        subparsers, "experiment", run,
        help="remake a table of the paper (ablation, loss-weights, single-task, baselines, "
             "repeats) or "
             "compare the grasp networks (grasp-nets)",
        description="Expand NAME into a plan of ordinary `evgrasp` commands (synth, encode, "
                    "fit, fit --stage transfer, test under both protocols), write "
                    "OUT/plan.json, run the steps not done yet (an interrupted run resumes "
                    "from its last.ckpt) and write OUT/results.csv and OUT/report.md with the "
                    "paper's figures beside ours.")
    p.add_argument("name", metavar="NAME", choices=list(EXPERIMENTS),
                   help="the table: " + ", ".join(EXPERIMENTS))
    p.add_argument("--scale", choices=list(SCALES), default="demo",
                   help="data size and epochs: smoke (seconds, for tests), demo (minutes per "
                        "run on 2 cores), paper (224 x 224, 100 epochs); default demo")
    p.add_argument("--seeds", type=int, default=None,
                   help="runs per row with seeds 0..N-1 (default 1; repeats: 30)")
    p.add_argument("--cornell", type=Path, metavar="DIR", default=None,
                   help="grasp-nets: also cross-validate every network (5-fold) on this Cornell "
                        "grasp dataset folder (RGB-D)")
    p.add_argument("--cornell-objects", type=Path, metavar="FILE", default=None,
                   help="grasp-nets: the Cornell image -> object mapping (z.txt), for the "
                        "object-wise folds beside the image-wise ones")
    p.add_argument("--out", type=Path, default=None,
                   help="the experiment folder (default runs/experiments/NAME)")
    p.add_argument("--jobs", type=int, default=1,
                   help="steps run at once, as separate processes (default 1)")
    p.add_argument("--print-plan", action="store_true",
                   help="print the commands (run from the experiment folder) and stop")
    p.add_argument("--report-only", action="store_true",
                   help="write results.csv and report.md from the finished runs, run nothing")
    p.add_argument("--force", action="store_true",
                   help="a folder made by another plan is moved aside and started over")
    add_quiet(p, "no line per step")


def run(args: argparse.Namespace) -> int:
    from evgrasp.experiments import build_plan, prepare_folder, run_plan, write_report

    plan = build_plan(args.name, args.scale, args.seeds, cornell=args.cornell,
                      cornell_objects=args.cornell_objects)
    if args.print_plan:
        print("\n".join(plan.commands()))
        return 0
    if args.name == "baselines" and not args.report_only:
        from evgrasp.models.baselines import import_timm

        import_timm()  # refused here, not at the first fit: this environment cannot build them
    folder = (args.out or Path("runs") / "experiments" / args.name).resolve()
    prepare_folder(plan, folder, force=args.force)
    seconds, wall = None, None
    if not args.report_only:
        say = (lambda line: None) if args.quiet else None
        t0 = time.monotonic()
        seconds = run_plan(plan, folder, jobs=args.jobs, say=say)
        wall = time.monotonic() - t0
    report = write_report(plan, folder, seconds, wall=wall, jobs=args.jobs)
    if not args.quiet:
        print(f"report: {report}", file=sys.stderr)
    return 0
