"""``evgrasp stream``: replayed and live (DV network) sources, drops instead of blocking."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap
import threading
import warnings

import numpy as np
import pytest
from conftest import assert_clean_error, run_cli

from evgrasp.errors import EvgraspError
from evgrasp.inference import Predictor
from evgrasp.inference.spec import InferenceWarning
from evgrasp.inference.stream import DropOldestQueue, RecordingSource, open_source, run_stream
from evgrasp.io import read_events, write_recording


class ReplayClock:
    """Virtual seconds for a real-time replay, moved on only by the replay's own waits.

    The replay's ``sleep`` moves the time on at once; ``spend(s)`` (a consumer that takes ``s``
    seconds) blocks until the replay has moved the time on by ``s``, or has ended. What a replay
    drops and the latencies it reports then follow from the recording and the consumer's cost,
    never from how fast the host runs the reader or the model (the model takes no virtual time).
    """

    def __init__(self, start: float = 1000.0):
        self.t, self.ended = start, False
        self._cond = threading.Condition()

    def __call__(self) -> float:
        with self._cond:
            return self.t

    def sleep(self, seconds: float) -> None:
        with self._cond:
            self.t += seconds
            self._cond.notify_all()

    def spend(self, seconds: float) -> None:
        with self._cond:
            target = self.t + seconds
            self._cond.wait_for(lambda: self.t >= target or self.ended, timeout=60)
            self.t = max(self.t, target)

    def end(self) -> None:
        with self._cond:
            self.ended = True
            self._cond.notify_all()


class VirtualReplay(RecordingSource):
    """A real-time :class:`RecordingSource` paced by a :class:`ReplayClock` it tells of its end."""

    def __init__(self, path, clock: ReplayClock, **kwargs):
        super().__init__(path, real_time=True, clock=clock, sleep=clock.sleep, **kwargs)

    def __iter__(self):
        try:
            yield from super().__iter__()
        finally:
            self.clock.end()


def _free_port() -> int:
    """A localhost port nobody listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_drop_oldest_queue_never_blocks_and_counts():
    q = DropOldestQueue(2)
    for i in range(5):
        q.put(i)
    assert q.dropped == 3 and [q.get(), q.get()] == [3, 4]
    with pytest.raises(EvgraspError):
        DropOldestQueue(0)


def test_fast_replay_predicts_every_window_like_predict(infer_data):
    proc = run_cli("stream", infer_data["recording"], infer_data["ckpt"], "--json",
                   "--as-fast-as-possible", check=True)
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    rows, summary = lines[:-1], lines[-1]["summary"]
    assert summary["windows"] == summary["predicted"] == len(rows) == 26
    assert summary["dropped"] == 0 and summary["latency_ms"]["p50"] > 0
    # the command's default, runtime and precision auto, is what runs here too
    preds = Predictor.from_checkpoint(infer_data["ckpt"], runtime="auto",
                                      precision="auto").predict_events(
        read_events(infer_data["recording"]))
    assert [r["t_end_us"] for r in rows] == preds.t_end_us.tolist()
    assert [r["class"] for r in rows] == [preds.class_name(i) for i in range(len(preds))]
    np.testing.assert_allclose([r["box"] for r in rows], preds.box, atol=0.01)


def test_real_time_replay_drops_the_oldest_windows_when_the_consumer_is_slow(infer_data):
    """Paced by a virtual clock (the consumer takes 40 ms of it): these assertions hold on a
    fast or a loaded host."""
    predictor = Predictor.from_checkpoint(infer_data["ckpt"])
    seen: list[int] = []
    clock = ReplayClock()

    def slow_consumer(row: dict) -> None:  # e.g. a robot controller that takes 40 ms
        seen.append(row["t_end_us"])
        clock.spend(0.04)

    source = VirtualReplay(infer_data["recording"], clock)
    stats = run_stream(predictor, source, slow_consumer, queue_size=1)
    assert stats.windows == 26 and stats.dropped > 0
    assert stats.predicted + stats.dropped == stats.windows == len(seen) + stats.dropped
    assert seen == sorted(seen)
    all_ends = predictor.predict_events(read_events(infer_data["recording"])).t_end_us
    assert seen[-1] == all_ends[-1]  # the newest window is never the one dropped
    assert stats.wall_s >= 0.12  # paced by the recording's clock (0.13 s of events)
    assert min(stats.latencies_ms) >= 0
    # each result takes 40 ms of the replay's 130, in which 8 windows (5 ms stride) close: the
    # first window (at 20 ms), at most one after each 40 ms, and the newest at the end
    assert stats.predicted <= 5


def test_real_time_replay_windows_closed_by_the_end_have_no_negative_latency(infer_data):
    """The last windows of a replay end after the recording's last event (the flush closes them):
    their end is never replayed, so their latency counts from the end of the stream, not from
    the future moment their end would have been reached (that gave -4.4 ms)."""
    predictor = Predictor.from_checkpoint(infer_data["ckpt"])
    rows: list[dict] = []
    clock = ReplayClock()
    source = VirtualReplay(infer_data["recording"], clock)
    stats = run_stream(predictor, source, rows.append, queue_size=64)
    t_last = int(read_events(infer_data["recording"]).t[-1])
    closed_by_end = [r for r in rows if r["t_end_us"] > t_last]
    assert stats.windows == stats.predicted == len(rows) == 26 and stats.dropped == 0
    assert [r["t_end_us"] - t_last for r in closed_by_end] == [1, 5_001, 10_001, 15_001]
    assert min(stats.latencies_ms) >= 0
    # the model takes no virtual time and the clock stands still after the replay's last wait
    assert [r["latency_ms"] for r in closed_by_end] == [0.0] * 4
    # a window an event closes counts from the moment its end was replayed
    closed_by_events = [r for r in rows if r["t_end_us"] <= t_last]
    assert all(r["latency_ms"] >= 0 for r in closed_by_events)


def test_real_time_replay_of_a_davis240c_aedat2_recording(infer_data, tmp_path):
    """The report: ``evgrasp stream`` on a DAVIS240C AEDAT 2.0 recording printed a window with a
    latency of -4.4 ms. Here a 240 x 180 crop of the real DAVIS346 recording, written as jAER
    AEDAT 2.0, is replayed in real time (the real clock) through a resized model, at a fifth of
    the speed: the last window's end lies 75 ms after the end of the replay, and with a queue of
    one it is predicted soon after that end (the fix holds on any host; a host that predicts a
    window in under 35 ms also shows the old negative latencies)."""
    events = read_events(infer_data["recording"])
    keep = (events.x < 240) & (events.y < 180)
    rec = tmp_path / "davis240c.aedat"
    write_recording(rec, events[keep], (240, 180), camera="DAVIS240C")
    assert b"DAVIS240C" in rec.read_bytes()[:1000]
    predictor = Predictor.from_checkpoint(infer_data["ckpt"], resize_sensor=True)
    rows: list[dict] = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InferenceWarning)  # 240 x 180 frames resized
        stats = run_stream(predictor, RecordingSource(rec, real_time=True, speed=0.2),
                           rows.append, queue_size=1)
    assert stats.windows == stats.predicted + stats.dropped == 26
    assert rows[-1]["t_end_us"] - int(events.t[keep][-1]) == 15_001  # closed by the end
    assert min(stats.latencies_ms) >= 0, [r["latency_ms"] for r in rows[-4:]]


def test_max_windows_stops_early(infer_data):
    predictor = Predictor.from_checkpoint(infer_data["ckpt"])
    source = open_source(str(infer_data["recording"]), as_fast_as_possible=True)
    stats = run_stream(predictor, source, lambda row: None, max_windows=4)
    assert stats.windows == stats.predicted == 4


def test_unreachable_stream_is_a_clean_error(infer_data):
    url = f"tcp://127.0.0.1:{_free_port()}"
    assert_clean_error(run_cli("stream", url, infer_data["ckpt"]), url, "cannot connect")
    with pytest.raises(EvgraspError, match="tcp://HOST:PORT"):
        open_source("tcp://nowhere")


WRITER = textwrap.dedent("""
    import sys, time
    import dv_processing as dv
    from evgrasp.io import read_events
    port, path = int(sys.argv[1]), sys.argv[2]
    ev = read_events(path)
    stream = dv.io.Stream.EventStream(0, "events", "DAVIS346_loopback", ev.sensor_size)
    writer = dv.io.NetworkWriter("127.0.0.1", port, stream)
    print("listening", flush=True)
    deadline = time.time() + 60
    while writer.getClientCount() == 0 and time.time() < deadline:
        time.sleep(0.01)
    start, t0 = time.perf_counter(), int(ev.t[0])
    for a in range(0, len(ev), 2000):          # 2000-event packets at the recording's pace
        part = ev[a:a + 2000]
        store = dv.EventStore()
        for t, x, y, p in zip(part.t.tolist(), part.x.tolist(), part.y.tolist(), part.p.tolist()):
            store.push_back(t, x, y, bool(p))
        delay = start + (int(part.t[-1]) - t0) / 1e6 - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        writer.writeEvents(store)
    while writer.getQueuedPacketCount():
        time.sleep(0.01)
    time.sleep(0.2)
    import os
    os._exit(0)
""")


def test_live_dv_network_stream_on_localhost(infer_data):
    """A real DV network stream (dv-processing's NetworkWriter in another process)."""
    port = _free_port()
    writer = subprocess.Popen([sys.executable, "-c", WRITER, str(port),
                               str(infer_data["recording"])], stdout=subprocess.PIPE, text=True)
    try:
        assert writer.stdout.readline().strip() == "listening"
        proc = run_cli("stream", f"tcp://127.0.0.1:{port}", infer_data["ckpt"], "--json",
                       timeout=120)
    finally:
        writer.kill()
        writer.wait()
    assert proc.returncode == 0, proc.stderr
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    summary = lines[-1]["summary"]
    # every window of the 0.13 s recording but the last, which no later event closes until the
    # stream ends (then it is flushed)
    assert summary["windows"] == 26 and summary["predicted"] + summary["dropped"] == 26
    assert all(r["class"] in ("cup", "pen") for r in lines[:-1])
