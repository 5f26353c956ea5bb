"""Benchmark of the encoders: our fused kernel and `evgrasp encode` next to tonic and dv-processing.

Run single-core: ``taskset -c 0 .venv/bin/python tools/bench_encode.py [--events 20000000]``.
Two workloads of at least 20 M events: the real DAVIS346 recording tiled in time, and uniform
random events at DAVIS346 size at 12 M events/s. Prints a Markdown table (M events/s).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import platform  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from evgrasp.encode import EncoderConfig, StreamEncoder, encode_events  # noqa: E402
from evgrasp.events import Events  # noqa: E402
from evgrasp.hardware import machine_line  # noqa: E402
from evgrasp.io import read_events, write_recording  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "davis346_aestream.aedat4"
WINDOW_US = 20_000




def tiled_real(n_min: int) -> Events:
    ev = read_events(REAL)
    span = int(ev.t[-1] - ev.t[0]) + 1
    reps = -(-n_min // len(ev))
    t = np.concatenate([ev.t - ev.t[0] + k * span for k in range(reps)])
    return Events(t, np.tile(ev.x, reps), np.tile(ev.y, reps), np.tile(ev.p, reps), ev.sensor_size)


def uniform_random(n: int, rate_per_s: float = 12e6, seed: int = 0) -> Events:
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, int(n / rate_per_s * 1e6), n))
    return Events(t, rng.integers(0, 346, n), rng.integers(0, 260, n), rng.integers(0, 2, n),
                  (346, 260))


def clock() -> float:
    """CPU seconds of this process: the work is single-threaded, and other jobs sharing the
    CPU then inflate the figures less than wall-clock time would."""
    return time.process_time()


def best_of(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = clock()
        fn()
        best = min(best, clock() - t0)
    return best


def bench_ours(ev: Events, channels: tuple[str, ...], repeat: int) -> float:
    """The fused kernel as `evgrasp encode` drives it: StreamEncoder hands out the frames in
    batches of at most `MAX_FRAMES_PER_CALL` (a new array each), which are dropped here."""
    cfg = EncoderConfig(channels=channels)
    encode_events(ev[:1000], cfg)  # compile / load the cache outside the timing

    def run() -> None:
        enc = StreamEncoder(cfg, ev.sensor_size)
        for _ in enc.iter_push(ev):
            pass
        for _ in enc.iter_flush():
            pass

    return len(ev) / best_of(run, repeat)


def bench_tonic(ev: Events, slice_us: int = 1_000_000) -> float:
    """tonic ToFrame + ToTimesurface, fed 1 s slices (its surfaces are kept in memory)."""
    from tonic.transforms import ToFrame, ToTimesurface

    sensor = (ev.width, ev.height, 2)
    arr = np.empty(len(ev), dtype=[("x", "<i8"), ("y", "<i8"), ("t", "<i8"), ("p", "<i8")])
    arr["x"], arr["y"], arr["t"], arr["p"] = ev.x, ev.y, ev.t - ev.t[0], ev.p
    to_frame = ToFrame(sensor_size=sensor, time_window=WINDOW_US)
    to_surface = ToTimesurface(sensor_size=sensor, dt=WINDOW_US, tau=WINDOW_US)
    bounds = np.searchsorted(arr["t"], np.arange(0, int(arr["t"][-1]) + slice_us, slice_us))
    t0 = clock()
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if b > a:
            to_frame(arr[a:b])
            to_surface(arr[a:b])
    return len(ev) / (clock() - t0)


def bench_dv(path: Path, n_events: int) -> float:
    """dv-processing Accumulator + TimeSurface, one frame of each per 20 ms window."""
    import dv_processing as dv

    rec = dv.io.MonoCameraRecording(str(path))
    batches = []
    while rec.isRunning():
        batch = rec.getNextEventBatch()
        if batch is not None and batch.size():
            batches.append(batch)
    store = dv.EventStore()
    for b in batches:
        store.add(b)
    res = rec.getEventResolution()
    acc = dv.Accumulator(res)
    surface = dv.TimeSurface(res)
    t_first, t_last = store.getLowestTime(), store.getHighestTime()
    t0 = clock()
    for ws in range(t_first, t_last + 1, WINDOW_US):
        window = store.sliceTime(ws, ws + WINDOW_US)
        acc.accept(window)
        acc.generateFrame()
        surface.accept(window)
        surface.generateFrame()
    return n_events / (clock() - t0)


#: dv-processing's whole job in a new process: open the file, read it, an Accumulator frame and
#: a TimeSurface frame per 20 ms window (the peer of the whole `evgrasp encode` command)
_DV_WHOLE = """
import sys
import dv_processing as dv
rec = dv.io.MonoCameraRecording(sys.argv[1])
store = dv.EventStore()
while rec.isRunning():
    batch = rec.getNextEventBatch()
    if batch is not None and batch.size():
        store.add(batch)
res = rec.getEventResolution()
acc, surface = dv.Accumulator(res), dv.TimeSurface(res)
for ws in range(store.getLowestTime(), store.getHighestTime() + 1, int(sys.argv[2])):
    window = store.sliceTime(ws, ws + int(sys.argv[2]))
    acc.accept(window)
    acc.generateFrame()
    surface.accept(window)
    surface.generateFrame()
"""


def bench_dv_whole(path: Path, n_events: int, repeat: int) -> float:
    """dv-processing's whole job (a new Python process, as the command is): events per
    wall-clock second, best of ``repeat``."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", _DV_WHOLE, str(path), str(WINDOW_US)], check=True)
        best = min(best, time.perf_counter() - t0)
    return n_events / best


#: runs the CLI in-process and reports its own peak RSS (VmHWM of the new process image:
#: ru_maxrss of a forked child would include the benchmark's own memory)
_RUN_CLI = ("import sys; from evgrasp.cli import main; rc = main(sys.argv[1:]); "
            "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0]; "
            "print(int(hwm.split()[1]) // 1024, file=sys.stderr); sys.exit(rc)")


def bench_command(path: Path, n_events: int, repeat: int,
                  cpus: set[int] | None = None) -> tuple[float, float, float]:
    """Whole `evgrasp encode` (start-up + read + encode + write) on ``cpus`` (default: this
    process's): events per CPU second, events per wall-clock second and peak RSS (MiB)."""
    best_cpu, best_wall, peak = float("inf"), float("inf"), 0.0
    cpus = cpus or os.sched_getaffinity(0)
    env = {**os.environ, "NUMBA_NUM_THREADS": str(len(cpus))}
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        out = Path(tmp) / "frames.h5"
        for _ in range(repeat):
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-c", _RUN_CLI, "encode", str(path), str(out),
                                   "--force", "--quiet"], capture_output=True, text=True, env=env,
                                  preexec_fn=lambda: os.sched_setaffinity(0, cpus))
            best_wall = min(best_wall, time.perf_counter() - t0)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            best_cpu = min(best_cpu, cpu)
            if proc.returncode:
                raise SystemExit(f"evgrasp encode failed: {proc.stderr}")
            peak = max(peak, float(proc.stderr.split()[-1]))
    return n_events / best_cpu, n_events / best_wall, peak


def bench_api(path: Path, n_events: int, repeat: int, cpus: set[int]) -> float:
    """`encode_file` in this process on ``cpus`` (its threads inherit them), so without the
    command's start-up: events per wall-clock second (best of ``repeat``)."""
    from evgrasp.encode.encode_file import encode_file

    mine = os.sched_getaffinity(0)
    os.sched_setaffinity(0, cpus)
    try:
        with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
            out = Path(tmp) / "frames.h5"
            encode_file(path, out, EncoderConfig(), labels=None, force=True)  # warm: page cache
            best = float("inf")
            for _ in range(repeat):
                t0 = time.perf_counter()
                encode_file(path, out, EncoderConfig(), labels=None, force=True)
                best = min(best, time.perf_counter() - t0)
    finally:
        os.sched_setaffinity(0, mine)
    return n_events / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--events", type=int, default=20_000_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--skip-peers", action="store_true")
    parser.add_argument("--command-cpus", type=int, default=os.cpu_count(),
                        help="CPUs of the second `evgrasp encode` run (the first gets this "
                             "process's, one under taskset -c 0)")
    args = parser.parse_args()
    rows = []
    more = set(range(min(args.command_cpus, os.cpu_count() or 1)))
    with tempfile.TemporaryDirectory() as tmp:
        tiny = Path(tmp) / "tiny.aedat4"
        write_recording(tiny, uniform_random(1000), (346, 260), "bench")
        start_up = 1000 / bench_command(tiny, 1000, args.repeat)[1]
        for name, ev in (("DAVIS346 recording tiled", tiled_real(args.events)),
                         ("uniform random 346 x 260", uniform_random(args.events))):
            n = len(ev)
            path = Path(tmp) / "events.aedat4"
            write_recording(path, ev, ev.sensor_size, "bench")
            row = {"workload": f"{name} ({n / 1e6:.1f} M events, {(ev.t[-1] - ev.t[0]) / 1e6:.1f} s)"}
            # the command pays per frame too (closing, LZF, HDF5), whatever its events
            n_frames = int(ev.t[-1] - ev.t[0]) // WINDOW_US + 1
            row["frames written (events per frame)"] = f"{n_frames:,} ({n / n_frames:,.0f})"
            row["ours 3 channels"] = bench_ours(ev, ("frequency", "sae", "lif"), args.repeat)
            row["ours frequency + SAE"] = bench_ours(ev, ("frequency", "sae"), args.repeat)
            rate, wall_rate, peak = bench_command(path, n, args.repeat)
            row["`evgrasp encode` from AEDAT 4.0, per CPU second"] = rate
            row["`evgrasp encode` from AEDAT 4.0, wall clock"] = wall_rate
            row["the same after start-up (wall clock less the start-up)"] = n / (n / wall_rate - start_up)
            _, more_wall, _ = bench_command(path, n, args.repeat, more)
            row[f"`evgrasp encode` on {len(more)} cores, wall clock"] = more_wall
            row[f"the same on {len(more)} cores after start-up"] = n / (n / more_wall - start_up)
            for cpus in ({min(os.sched_getaffinity(0))}, more):
                label = f"{len(cpus)} core" + ("s" if len(cpus) > 1 else "")
                row[f"`encode_file()` in-process on {label}, wall clock (no start-up)"] = \
                    bench_api(path, n, args.repeat, cpus)
            half = Path(tmp) / "half.aedat4"
            write_recording(half, ev[: n // 2], ev.sensor_size, "bench")
            row["peak RSS full / half file (MiB)"] = f"{peak:.0f} / {bench_command(half, n // 2, 1)[2]:.0f}"
            if not args.skip_peers:
                row["tonic ToFrame + ToTimesurface"] = bench_tonic(ev)
                row["dv-processing Accumulator + TimeSurface"] = bench_dv(path, n)
                dv_whole = bench_dv_whole(path, n, args.repeat)
                row["dv-processing whole job in a new process (open, read, both frames per "
                    "window), wall clock"] = dv_whole
                row[f"`evgrasp encode` on {len(more)} cores / dv-processing whole job"] = \
                    f"{more_wall / dv_whole:.2f}x"
                row["ours 3 channels / dv-processing Accumulator + TimeSurface"] = \
                    f"{row['ours 3 channels'] / row['dv-processing Accumulator + TimeSurface']:.2f}x"
                row["ours frequency + SAE / dv-processing Accumulator + TimeSurface"] = \
                    f"{row['ours frequency + SAE'] / row['dv-processing Accumulator + TimeSurface']:.2f}x"
            rows.append(row)
            print(row, file=sys.stderr)
    affinity = len(os.sched_getaffinity(0))
    load = os.getloadavg()[0]
    print(f"{machine_line()}; {affinity} cores usable by this run, "
          f"Python {platform.python_version()}, NUMBA_NUM_THREADS={os.environ['NUMBA_NUM_THREADS']}, "
          f"load average at the end {load:.1f}. Rates in M events per CPU second unless noted. "
          f"Start-up of `evgrasp encode` (a 1,000-event file, wall clock): {start_up:.2f} s.\n")
    cols = list(rows[0])
    print("| what | " + " | ".join(r["workload"] for r in rows) + " |")
    print("|---|" + "---|" * len(rows))
    for col in cols[1:]:
        cells = [r.get(col, "-") for r in rows]
        shown = [f"{c / 1e6:.1f}" if isinstance(c, float) else str(c) for c in cells]
        print(f"| {col}{' (M events/s)' if isinstance(cells[0], float) else ''} | "
              + " | ".join(shown) + " |")


if __name__ == "__main__":
    main()
