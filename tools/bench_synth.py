"""Benchmark of `evgrasp synth`: seconds of recording generated per CPU second, single core.

    .venv/bin/python tools/bench_synth.py [--seconds 2.0] [--repeat 2] [--no-write]

Prints a Markdown table: per domain and light, CPU seconds to simulate one recording (events
in memory), CPU seconds to also write its AEDAT 4.0 file and labels CSV, the resulting speed
(recording seconds per CPU second) and the event rate. OpenCV is held to one thread.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import cv2
import numpy as np

from evgrasp.hardware import machine_line
from evgrasp.synth import SynthOptions, SynthRecording, plan, write_one


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--repeat", type=int, default=2, help="recordings (classes) per case")
    ap.add_argument("--no-write", action="store_true", help="skip the file-writing column")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    # compile (or load) the Numba kernels outside the timings
    warm = SynthOptions(classes=1, recordings_per_class=1, seconds=0.02)
    SynthRecording(warm, plan(warm)[0]).events()
    rows = []
    for domain in ("egrasp", "neuro"):
        for light in ("bright", "dim"):
            opts = SynthOptions(classes=args.repeat, recordings_per_class=1,
                                seconds=args.seconds, domain=domain, light=light)
            sim_cpu = write_cpu = 0.0
            n_events = 0
            for spec in plan(opts):
                c0 = time.process_time()
                n_events += sum(len(c) for c in SynthRecording(opts, spec).chunks())
                sim_cpu += time.process_time() - c0
                if not args.no_write:
                    with tempfile.TemporaryDirectory() as tmp:
                        c0 = time.process_time()
                        write_one(tmp, opts, spec)
                        write_cpu += time.process_time() - c0
            rec_s = args.seconds * args.repeat
            rows.append((domain, light, sim_cpu, write_cpu, rec_s, n_events))
    print(f"{machine_line()}; load average "
          f"{os.getloadavg()[0]:.1f} at the end; numpy {np.__version__}, "
          f"OpenCV {cv2.__version__} (1 thread)\n")
    print("| domain | light | recording s | events/s | simulate: CPU s | simulate: rec s per "
          "CPU s | simulate + write AEDAT4 + CSV: CPU s | rec s per CPU s |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for domain, light, sim_cpu, write_cpu, rec_s, n in rows:
        w = "n/a" if args.no_write else f"{write_cpu:.2f}"
        wr = "n/a" if args.no_write else f"{rec_s / write_cpu:.2f}"
        print(f"| {domain} | {light} | {rec_s:.1f} | {n / rec_s / 1e6:.2f} M | {sim_cpu:.2f} | "
              f"{rec_s / sim_cpu:.2f} | {w} | {wr} |")


if __name__ == "__main__":
    main()
