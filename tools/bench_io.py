"""Benchmark of the event-file readers against their peers (a benchmark, not a test).

Tiles the real DAVIS346 recording to >= 20 M events, writes it as AEDAT 2.0, 3.1, 4.0 and
.npy, and reads each file in a fresh subprocess per reader, reporting M events/s and peak
memory (``VmHWM``). The readers of a format run in interleaved rounds (each reader once per
round, ``--repeat`` rounds): the table gives each reader's best and median, and a paired line
per format how often and by how much ours beat the fastest peer of the same round, which this
drifting machine cannot fake by speeding up between one reader's runs and the next's. Then writes a 100 M event file per streaming format and shows that our
readers' peak memory does not grow with the file. The writer section writes the same tiled
events as AEDAT 4.0 with our encoder and with dv-processing's MonoCameraWriter (fed one
``EventStore.push_back`` per event, its Python API's only way in). Prints Markdown tables;
files are made in a temporary folder and deleted afterwards.

    .venv/bin/python tools/bench_io.py [--events 20000000] [--big 100000000]
    .venv/bin/python tools/bench_io.py --sections writers   # the AEDAT 4.0 writers only
    .venv/bin/python tools/bench_io.py --sections readers --formats aedat4 --big 0 [--cpus 0]

``--cpus 0`` runs every reader under ``taskset -c 0`` (one core; our AEDAT 4.0 reader then
uses one thread, since it sizes its pool by the usable cores).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from evgrasp.hardware import machine_line

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT.parent / "shared" / "data" / "davis346_aestream.aedat4"
EXT = {"aedat2": ".aedat", "aedat3": ".aedat3", "aedat4": ".aedat4", "npy": ".npy"}
#: format -> readers: "ours" and the peers that read that format
READERS = {
    "aedat2": ["ours", "tonic.read_davis_346"],
    # tonic 1.7's read_dvs_red itself fails (unpacks 2 of the 3 header values), so the peer is
    # its reading function get_aer_events_from_file with read_dvs_red's bit decoding
    "aedat3": ["ours", "tonic.get_aer_events_from_file"],
    "aedat4": ["ours", "dv-processing", "aedat", "tonic.read_aedat4"],
    "npy": ["ours", "numpy.load"],
}


def _rss_mb() -> float:
    """Peak resident memory of this process image. VmHWM, not ru_maxrss: Linux carries
    ru_maxrss over fork and exec, so a reader started by a parent holding the writer section's
    events would inherit the parent's peak."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(reader: str, path: str) -> dict:
    """Run one reader over the whole file (in this fresh process) and report."""
    if reader == "ours":
        from evgrasp.io import open_recording

        warm = open_recording(path)  # loads the Numba kernels from their cache
        next(iter(warm.chunks(1000)), None)
        del warm
    elif reader.startswith("tonic"):
        import tonic.io  # noqa: F401
    elif reader == "dv-processing":
        import dv_processing as dv
    elif reader == "aedat":
        import aedat
    import numpy as np

    base = _rss_mb()
    start, cpu = time.perf_counter(), time.process_time()
    if reader == "ours":
        rec = open_recording(path)
        n = sum(len(chunk) for chunk in rec.chunks())
    elif reader == "tonic.read_davis_346":
        n = len(tonic.io.read_davis_346(path)[-1])
    elif reader == "tonic.get_aer_events_from_file":
        version, data_start, _ = tonic.io.read_aedat_header_from_file(path)
        raw = tonic.io.get_aer_events_from_file(path, version, data_start)
        addr = raw["address"]
        events = tonic.io.make_structured_array((addr >> 17) & 0x7FFF, (addr >> 2) & 0x7FFF,
                                                raw["timeStamp"], (addr >> 1) & 0x1)
        n = len(events)
    elif reader == "tonic.read_aedat4":
        n = len(tonic.io.read_aedat4(path))
    elif reader == "dv-processing":
        rec, n = dv.io.MonoCameraRecording(path), 0
        while (batch := rec.getNextEventBatch()) is not None:
            n += len(batch.numpy())
    elif reader == "aedat":
        n = sum(len(p["events"]) for p in aedat.Decoder(path) if "events" in p)
    elif reader == "numpy.load":
        n = len(np.load(path))
    else:
        raise SystemExit(f"unknown reader {reader}")
    seconds = time.perf_counter() - start
    return {"events": n, "seconds": seconds, "cpu_s": time.process_time() - cpu,
            "peak_mb": _rss_mb(), "base_mb": base}


def run_reader(reader: str, path: Path, cpus: str = "") -> dict:
    """One read of ``path`` by ``reader`` in a fresh subprocess (the file in the page cache)."""
    with open(path, "rb") as f:
        while f.read(1 << 24):
            pass
    pin = ["taskset", "-c", cpus] if cpus else []
    proc = subprocess.run([*pin, sys.executable, __file__, "--measure", reader, str(path)],
                          capture_output=True, text=True, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def run_rounds(readers: list[str], path: Path, rounds: int, cpus: str = "") -> dict[str, list]:
    """Every reader once per round, rounds one after the other: the readers of one round see
    the same state of this drifting machine, so per-round ratios compare like with like."""
    results: dict[str, list] = {reader: [] for reader in readers}
    for _ in range(rounds):
        for reader in readers:
            results[reader].append(run_reader(reader, path, cpus))
    return results


def rate(result: dict) -> float:
    return result["events"] / result["seconds"] / 1e6


def paired(results: dict[str, list]) -> str:
    """How often, and by what median factor, ours beat the fastest peer of the same round."""
    import numpy as np

    peers = [r for r in results if r != "ours"]
    if not peers or "ours" not in results:
        return ""
    ratios = [rate(ours) / max(rate(results[p][k]) for p in peers)
              for k, ours in enumerate(results["ours"])]
    wins = sum(r > 1 for r in ratios)
    return (f"ours / fastest peer per round: median {np.median(ratios):.2f}x, "
            f"range {min(ratios):.2f}-{max(ratios):.2f}x, ours faster in {wins} of "
            f"{len(ratios)} rounds")


def write_tiled(path: Path, n_events: int) -> int:
    """The real recording repeated (each copy shifted past the previous one) to n_events."""
    import numpy as np

    from evgrasp.events import Events
    from evgrasp.io import read_events, write_recording

    base = read_events(SOURCE)
    span = int(base.t[-1] - base.t[0]) + 1
    tiles = -(-n_events // len(base))

    def chunks():
        for k in range(tiles):
            yield Events(base.t + np.int64(k) * span, base.x, base.y, base.p, base.sensor_size,
                         base.camera)

    return write_recording(path, chunks(), base.sensor_size, base.camera)


def tiles(n_events: int):
    """The real recording as chunks, repeated (each copy shifted in time) to >= n_events."""
    import numpy as np

    from evgrasp.events import Events
    from evgrasp.io import read_events

    base = read_events(SOURCE)
    span = int(base.t[-1] - base.t[0]) + 1
    return [Events(base.t + np.int64(k) * span, base.x, base.y, base.p, base.sensor_size,
                   base.camera) for k in range(-(-n_events // len(base)))]


def write_dv_push_back(path: Path, chunks, sensor_size: tuple[int, int], camera: str) -> int:
    """The peer: dv-processing's MonoCameraWriter, one push_back per event (evgrasp's AEDAT 4.0
    writer before it had its own encoder)."""
    import dv_processing as dv

    config = dv.io.MonoCameraWriter.EventOnlyConfig(camera, sensor_size)
    writer = dv.io.MonoCameraWriter(str(path), config)
    total = 0
    for chunk in chunks:
        store = dv.EventStore()
        push = store.push_back
        for event in zip(chunk.t.tolist(), chunk.x.tolist(), chunk.y.tolist(),
                         (chunk.p != 0).tolist(), strict=True):
            push(event)
        writer.writeEvents(store)
        total += len(chunk)
    del writer  # the destructor flushes its writer thread and closes the file
    return total


def bench_writers(work: Path, n_events: int, repeat: int) -> list[tuple]:
    """(writer, events, file bytes, wall s, CPU s) for ours and dv-processing, best of repeat."""
    from evgrasp.io.aedat4 import write_aedat4

    chunks = tiles(n_events)
    size, camera = chunks[0].sensor_size, chunks[0].camera
    rows = []
    for name, write in (("ours (evgrasp.io.aedat4)", write_aedat4),
                        ("dv-processing MonoCameraWriter, push_back", write_dv_push_back)):
        best = None
        for _ in range(repeat):
            path = work / "written.aedat4"
            w0, c0 = time.perf_counter(), time.process_time()
            n = write(path, chunks, size, camera)
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            if best is None or wall < best[3]:
                best = (name, n, path.stat().st_size, wall, cpu)
            path.unlink()
        rows.append(best)
        print(f"  {name}: {best[1] / best[3] / 1e6:.1f} M ev/s", file=sys.stderr)
    return rows


def machine() -> str:
    load = os.getloadavg()
    return (f"{machine_line().removeprefix('Machine: ')}, load average {load[0]:.1f} at start "
            f"(shared machine), Python {platform.python_version()}")


def versions() -> str:
    from importlib.metadata import version

    names = ["numpy", "numba", "dv-processing", "aedat", "tonic"]
    return ", ".join(f"{n} {version(n)}" for n in names)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--events", type=int, default=20_000_000)
    parser.add_argument("--big", type=int, default=100_000_000,
                        help="events of the memory-flatness file (0: skip)")
    parser.add_argument("--big-formats", default="aedat2,aedat3,npy",
                        help="formats of the big file")
    parser.add_argument("--repeat", type=int, default=5,
                        help="rounds: every reader of a format once per round (interleaved)")
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("--sections", default="readers,writers",
                        help="comma-separated: readers, writers")
    parser.add_argument("--formats", default=",".join(READERS),
                        help="comma-separated formats of the reader section")
    parser.add_argument("--cpus", default="",
                        help="run each reader under taskset -c CPUS (e.g. 0: one core)")
    parser.add_argument("--measure", nargs=2, metavar=("READER", "PATH"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.measure:
        print(json.dumps(measure(*args.measure)))
        return

    sections = set(args.sections.split(","))
    work = Path(tempfile.mkdtemp(prefix="evgrasp_bench_", dir=args.workdir))
    rows, writer_rows, pairs = [], [], []
    t_bench = time.perf_counter()
    try:
        print(f"machine: {machine()}\nlibraries: {versions()}\n", file=sys.stderr)
        if "writers" in sections:
            writer_rows = bench_writers(work, args.events, min(args.repeat, 2))
        # ours on a copy of the real recording: the memory floor
        formats = [f for f in args.formats.split(",") if f] if "readers" in sections else []
        for fmt in formats:
            path = work / f"real{EXT[fmt]}"
            write_tiled(path, 1)
            rows.append((fmt, "ours", [run_reader("ours", path, args.cpus)],
                         path.stat().st_size))
            path.unlink()
        for fmt in formats:
            readers = READERS[fmt]
            path = work / f"tiled{EXT[fmt]}"
            t0 = time.perf_counter()
            n = write_tiled(path, args.events)
            print(f"wrote {n:,} events as {fmt} in {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr)
            results = run_rounds(readers, path, args.repeat, args.cpus)
            for reader in readers:
                rows.append((fmt, reader, results[reader], path.stat().st_size))
                print(f"  {reader}: " + ", ".join(f"{rate(r):.1f}" for r in results[reader])
                      + " M ev/s", file=sys.stderr)
            pairs.append((fmt, paired(results)))
            path.unlink()
        big = [f for f in args.big_formats.split(",") if f] if args.big else []
        for fmt in big if "readers" in sections else []:
            path = work / f"big{EXT[fmt]}"
            t0 = time.perf_counter()
            n = write_tiled(path, args.big)
            print(f"wrote {n:,} events as {fmt} in {time.perf_counter() - t0:.1f} s",
                  file=sys.stderr)
            rows.append((fmt, "ours", [run_reader("ours", path, args.cpus)],
                         path.stat().st_size))
            path.unlink()
    finally:
        shutil.rmtree(work, ignore_errors=True)

    pinned = f"every reader run under `taskset -c {args.cpus}`" if args.cpus else "no pinning"
    print(f"Machine: {machine()}.  \nLibraries: {versions()}.  \n"
          f"Whole run: {time.perf_counter() - t_bench:.0f} s, {pinned}, load average "
          f"{os.getloadavg()[0]:.1f} at the end.\n")
    if writer_rows:
        print("| AEDAT 4.0 writer | events | file MB | wall s | CPU s | M events/s |")
        print("|---|---:|---:|---:|---:|---:|")
        for name, n, size, wall, cpu in writer_rows:
            print(f"| {name} | {n:,} | {size / 1e6:.0f} | {wall:.2f} | {cpu:.2f} | "
                  f"{n / wall / 1e6:.1f} |")
        print()
    if not rows:
        return
    import numpy as np

    print("| format | reader | events | file MB | s (best) | CPU s | M events/s (best) | "
          "M events/s (median) | peak RSS MB | RSS growth MB |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for fmt, reader, results, size in rows:
        r = min(results, key=lambda x: x["seconds"])
        print(f"| {fmt} | {reader} | {r['events']:,} | {size / 1e6:.0f} | {r['seconds']:.2f} | "
              f"{r['cpu_s']:.2f} | {rate(r):.1f} | {np.median([rate(x) for x in results]):.1f} | "
              f"{r['peak_mb']:.0f} | {r['peak_mb'] - r['base_mb']:.0f} |")
    if pairs:
        print()
        for fmt, line in pairs:
            if line:
                print(f"- {fmt}: {line}")

if __name__ == "__main__":
    main()
