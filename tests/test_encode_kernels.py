"""The Numba encoders against a plain NumPy/Python reference of docs/encoding.md."""

from __future__ import annotations

import numpy as np
import pytest

from evgrasp.encode import EncoderConfig, StreamEncoder, encode_events
from evgrasp.errors import EvgraspError
from evgrasp.events import Events

DAVIS = (346, 260)


def reference_encode(ev: Events, cfg: EncoderConfig, t_end_us: int | None = None):
    """The formulas written out plainly, event by event, with the documented stream rules.

    Window k covers [t0 + k*stride, t0 + k*stride + window); windows run from t0 to the
    latest event (or up to ``t_end_us``). An event joins window k only if no earlier event
    reached k's end (a closed window misses late events). Events before t0 are ignored.
    """
    w_pix, h_pix = ev.sensor_size
    t = ev.t.astype(np.int64)
    x = ev.x.astype(np.int64)
    y = ev.y.astype(np.int64)
    t0 = int(t[0]) if cfg.t0_us is None else cfg.t0_us
    keep = t >= t0
    t, x, y = t[keep], x[keep], y[keep]
    latest = int(t.max()) if len(t) else t0 - 1
    stop = latest + 1 if t_end_us is None else t_end_us
    n_win = max(0, -(-(stop - t0) // cfg.stride_us))
    # largest timestamp before each event (the watermark the event meets)
    prev_max = np.concatenate([[t0 - 1], np.maximum.accumulate(t)[:-1]]) if len(t) else t
    # LIF: one neuron per pixel, simulated over every event in file order
    v = np.zeros((h_pix, w_pix))
    t_prev = np.full((h_pix, w_pix), None, object)
    spiked = np.zeros(len(t), bool)
    leak_per_us = cfg.lif_leak_per_ms / 1000.0
    r = cfg.lif_reset_radius
    if "lif" in cfg.channels:
        for i in range(len(t)):
            xi, yi, ti = int(x[i]), int(y[i]), int(t[i])
            tp = t_prev[yi, xi]
            dt = 0 if tp is None or ti <= tp else ti - tp
            vi = max(v[yi, xi] - leak_per_us * dt, 0.0) + cfg.lif_weight
            t_prev[yi, xi] = ti if tp is None else max(tp, ti)
            if vi > cfg.lif_threshold:
                spiked[i] = True
                v[max(yi - r, 0):yi + r + 1, max(xi - r, 0):xi + r + 1] = 0.0
            else:
                v[yi, xi] = vi
    frames = np.zeros((n_win, len(cfg.channels), h_pix, w_pix), np.uint8)
    starts = t0 + cfg.stride_us * np.arange(n_win, dtype=np.int64)
    for k, ws in enumerate(starts):
        we = ws + cfg.window_us
        m = (t >= ws) & (t < we) & (prev_max < we)
        n = np.zeros((h_pix, w_pix), np.int64)
        np.add.at(n, (y[m], x[m]), 1)
        last = np.full((h_pix, w_pix), np.iinfo(np.int64).min, np.int64)
        np.maximum.at(last, (y[m], x[m]), t[m])
        s = np.zeros((h_pix, w_pix), np.int64)
        ms = m & spiked
        np.add.at(s, (y[ms], x[ms]), 1)
        for c, name in enumerate(cfg.channels):
            if name == "frequency":
                val = 255.0 * 2.0 * (1.0 / (1.0 + np.exp(-n.astype(np.float64))) - 0.5)
            elif name == "sae":
                val = np.where(n > 0, 255.0 * (last - ws) / cfg.window_us, 0.0)
            else:
                val = 255.0 * np.tanh(s / 2.0)
            frames[k, c] = np.clip(np.rint(val), 0, 255).astype(np.uint8)
    return frames, starts, starts + cfg.window_us


def random_events(n: int, span_us: int, seed: int, size=DAVIS, cluster: bool = True) -> Events:
    """Sorted random events; with ``cluster`` half of them fall in small blobs (LIF spikes)."""
    rng = np.random.default_rng(seed)
    w, h = size
    t = np.sort(rng.integers(0, span_us, n))
    x = rng.integers(0, w, n)
    y = rng.integers(0, h, n)
    if cluster:
        k = n // 2
        cx = rng.integers(0, w, 8)[rng.integers(0, 8, k)]
        cy = rng.integers(0, h, 8)[rng.integers(0, 8, k)]
        x[:k] = np.clip(cx + rng.integers(-3, 4, k), 0, w - 1)
        y[:k] = np.clip(cy + rng.integers(-3, 4, k), 0, h - 1)
        idx = rng.permutation(n)
        x, y = x[idx], y[idx]
    return Events(t + 1_000_000, x, y, rng.integers(0, 2, n), size)


def assert_same(got, want):
    frames, t0, t1 = got
    wf, w0, w1 = want
    assert frames.dtype == np.uint8 and t0.dtype == np.int64 and t1.dtype == np.int64
    assert frames.shape == wf.shape, (frames.shape, wf.shape)
    np.testing.assert_array_equal(t0, w0)
    np.testing.assert_array_equal(t1, w1)
    for k in range(len(wf)):
        for c in range(wf.shape[1]):
            bad = np.argwhere(frames[k, c] != wf[k, c])
            assert len(bad) == 0, f"frame {k} channel {c}: {len(bad)} pixels differ, first {bad[:3]}"


def encode_in_chunks(ev: Events, cfg: EncoderConfig, cuts, max_frames: int = 64):
    enc = StreamEncoder(cfg, ev.sensor_size)
    parts = []
    bounds = [0, *cuts, len(ev)]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        parts.extend(enc.iter_push(ev[a:b], max_frames=max_frames))
    parts.extend(enc.iter_flush(max_frames=max_frames))
    c = len(cfg.channels)
    if not parts:
        return np.zeros((0, c, ev.height, ev.width), np.uint8), np.zeros(0, np.int64), np.zeros(0, np.int64)
    return tuple(np.concatenate([p[i] for p in parts]) for i in range(3))


# ---------------------------------------------------------------- hand-computed cases

def one_pixel(ts, x=10, y=20):
    n = len(ts)
    return Events(np.asarray(ts), np.full(n, x), np.full(n, y), np.ones(n), DAVIS)


def test_one_event_gives_frequency_118():
    frames, t0, t1 = encode_events(one_pixel([5_000]), EncoderConfig(channels=("frequency",)))
    assert frames.shape == (1, 1, 260, 346)
    assert frames[0, 0, 20, 10] == 118 and frames.sum() == 118
    assert (t0[0], t1[0]) == (5_000, 25_000)


def test_three_events_give_frequency_231():
    frames, _, _ = encode_events(one_pixel([0, 1, 2]), EncoderConfig(channels=("frequency",)))
    assert frames[0, 0, 20, 10] == 231


def test_event_at_window_middle_gives_sae_128():
    cfg = EncoderConfig(channels=("sae",), t0_us=0)
    frames, _, _ = encode_events(one_pixel([10_000]), cfg)
    assert frames[0, 0, 20, 10] == 128
    frames, _, _ = encode_events(one_pixel([0, 10_000]), cfg)
    assert frames[0, 0, 20, 10] == 128  # the latest event counts
    assert encode_events(one_pixel([0]), cfg)[0][0, 0, 20, 10] == 0


@pytest.mark.parametrize(("gap_us", "spikes"), [(10_000, True), (100_000, False), (39_000, True),
                                                (41_000, False)])
def test_lif_two_events(gap_us, spikes):
    # V = max(1 - 0.02 * gap_ms, 0) + 1 > 1.2  <=>  gap < 40 ms
    cfg = EncoderConfig(channels=("lif",), window_us=200_000)
    frames, _, _ = encode_events(one_pixel([0, gap_us]), cfg)
    assert frames[0, 0, 20, 10] == (118 if spikes else 0)
    assert frames.sum() == (118 if spikes else 0)


def test_lif_potential_carries_across_windows():
    frames, _, _ = encode_events(one_pixel([19_000, 21_000]), EncoderConfig(channels=("lif",), t0_us=0))
    assert frames[:, 0, 20, 10].tolist() == [0, 118]


def test_lif_reset_clears_the_neighbourhood():
    cfg = EncoderConfig(channels=("lif",))
    # (10,20) spikes at t=1; its neighbour (12,22) had V=1 and is reset, so its next event does not spike
    ev = Events(np.array([0, 0, 1, 2]), np.array([12, 10, 10, 12]), np.array([22, 20, 20, 22]),
                np.ones(4), DAVIS)
    frames, _, _ = encode_events(ev, cfg)
    assert frames[0, 0, 20, 10] == 118 and frames[0, 0, 22, 12] == 0
    # radius 1: (12,22) lies outside the square, keeps V=1 and spikes
    frames, _, _ = encode_events(ev, EncoderConfig(channels=("lif",), lif_reset_radius=1))
    assert frames[0, 0, 22, 12] == 118


def test_empty_windows_are_black_frames():
    frames, t0, t1 = encode_events(one_pixel([0, 100_000]), EncoderConfig())
    assert frames.shape[0] == 6
    assert t0.tolist() == [0, 20_000, 40_000, 60_000, 80_000, 100_000]
    assert frames[1:5].max() == 0 and frames[0].max() > 0 and frames[5].max() > 0


def test_start_time_and_flush_end():
    cfg = EncoderConfig(t0_us=-30_000)
    frames, t0, _ = encode_events(one_pixel([0, 5]), cfg)
    assert t0.tolist() == [-30_000, -10_000] and frames[0].max() == 0
    cfg = EncoderConfig(t0_us=3)  # the event at 0 comes before t0 and is ignored
    frames, _, _ = encode_events(one_pixel([0, 5]), cfg)
    assert frames[0, 0, 20, 10] == 118
    enc = StreamEncoder(EncoderConfig(), DAVIS)
    assert enc.push(one_pixel([0, 5]))[0].shape[0] == 0
    frames, t0, _ = enc.flush(t_end_us=60_001)
    assert t0.tolist() == [0, 20_000, 40_000, 60_000]


def test_flush_of_an_encoder_without_events():
    enc = StreamEncoder(EncoderConfig(), DAVIS)
    frames, t0, t1 = enc.flush(t_end_us=1_000_000)
    assert frames.shape == (0, 3, 260, 346) and len(t0) == len(t1) == 0
    enc = StreamEncoder(EncoderConfig(t0_us=0, channels=("sae",)), DAVIS)
    assert enc.flush(t_end_us=40_000)[0].shape == (2, 1, 260, 346)


def test_backward_timestamps():
    cfg = EncoderConfig(channels=("frequency", "sae"), t0_us=0)
    # 19_990 counts in window 0; 25_000 closes window 0; 19_995 comes too late for window 0
    # and belongs to no open window, 20_500 (after a step back from 25_000) joins window 1
    ev = one_pixel([19_990, 25_000, 19_995, 20_500])
    frames, _, _ = encode_events(ev, cfg)
    assert frames[:, 0, 20, 10].tolist() == [118, 194]
    assert frames[1, 1, 20, 10] == round(255 * 5_000 / 20_000)
    enc = StreamEncoder(cfg, DAVIS)
    enc.push(ev)
    assert enc.n_late == 2
    assert_same(encode_events(ev, cfg), reference_encode(ev, cfg))


def test_pixel_outside_the_sensor_is_an_error():
    ev = Events(np.array([0, 1]), np.array([3, 346]), np.array([0, 0]), np.ones(2), DAVIS)
    with pytest.raises(EvgraspError, match=r"event 1: pixel \(346, 0\) outside the 346 x 260"):
        encode_events(ev, EncoderConfig())


def test_sensor_size_mismatch_is_an_error():
    enc = StreamEncoder(EncoderConfig(), (320, 240))
    with pytest.raises(EvgraspError, match="346 x 260"):
        enc.push(one_pixel([0]))


# ---------------------------------------------------------------- against the reference

CONFIGS = {
    "default": EncoderConfig(),
    "overlap_half": EncoderConfig(window_us=20_000, stride_us=10_000),
    "overlap_uneven": EncoderConfig(window_us=20_000, stride_us=7_000),
    "gaps": EncoderConfig(window_us=5_000, stride_us=12_000),
    "short_lif": EncoderConfig(window_us=3_000, channels=("lif", "frequency"), lif_leak_per_ms=0.1,
                               lif_threshold=1.5, lif_weight=0.8, lif_reset_radius=1),
    "long_window": EncoderConfig(window_us=(1 << 20) + 1, channels=("sae", "lif"),
                                 lif_reset_radius=0, t0_us=999_000),
    "radius3": EncoderConfig(channels=("lif",), lif_reset_radius=3, lif_threshold=0.9),
}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_random_events_match_reference(name):
    cfg = CONFIGS[name]
    ev = random_events(30_000, 150_000, seed=len(name))
    assert_same(encode_events(ev, cfg), reference_encode(ev, cfg))


def test_sensor_borders_match_reference():
    """Dense bursts at the four corners and edges: the reset square is clipped to the sensor."""
    rng = np.random.default_rng(7)
    w, h = DAVIS
    n = 6_000
    corner = rng.integers(0, 4, n)
    x = np.where(corner % 2 == 0, rng.integers(0, 3, n), w - 1 - rng.integers(0, 3, n))
    y = np.where(corner < 2, rng.integers(0, 3, n), h - 1 - rng.integers(0, 3, n))
    ev = Events(np.sort(rng.integers(0, 60_000, n)), x, y, np.ones(n), DAVIS)
    for r in (0, 2, 4):
        cfg = EncoderConfig(channels=("lif", "frequency"), lif_reset_radius=r)
        assert_same(encode_events(ev, cfg), reference_encode(ev, cfg))
    # every border pixel of the sensor once, then again: spikes at the edges
    edge = [(i, 0) for i in range(w)] + [(i, h - 1) for i in range(w)] + \
           [(0, j) for j in range(h)] + [(w - 1, j) for j in range(h)]
    ex, ey = np.array(edge * 2).T
    ev = Events(np.arange(len(ex)) * 3, ex, ey, np.ones(len(ex)), DAVIS)
    cfg = EncoderConfig(channels=("lif",))
    assert_same(encode_events(ev, cfg), reference_encode(ev, cfg))


def test_small_sensor_and_unsorted_timestamps_match_reference():
    rng = np.random.default_rng(3)
    n = 4_000
    t = np.sort(rng.integers(0, 80_000, n)) + rng.integers(-1_500, 1_500, n)  # jittered order
    ev = Events(t, rng.integers(0, 9, n), rng.integers(0, 7, n), np.ones(n), (9, 7))
    for cfg in (CONFIGS["default"], CONFIGS["overlap_uneven"], CONFIGS["gaps"]):
        want = reference_encode(ev, cfg)
        assert_same(encode_events(ev, cfg), want)
        assert_same(encode_in_chunks(ev, cfg, [1, 777, 778, 2_000], max_frames=1), want)


# ---------------------------------------------------------------- chunk boundaries

CUTS = {
    "single_events": [1, 2, 3],
    "awkward": [1, 999, 1000, 12_345, 29_999],
    "every_4097": list(range(4097, 30_000, 4097)),
    "at_window_edges": "edges",
}


@pytest.mark.parametrize("cut_name", list(CUTS))
@pytest.mark.parametrize("cfg_name", ["default", "overlap_uneven", "gaps"])
def test_chunked_equals_whole(cut_name, cfg_name):
    cfg = CONFIGS[cfg_name]
    ev = random_events(30_000, 150_000, seed=11)
    cuts = CUTS[cut_name]
    if cuts == "edges":  # the first event of a window and the one before it
        edges = ev.t[0] + cfg.stride_us * np.arange(1, 8)
        cuts = sorted(set(np.searchsorted(ev.t, edges).tolist()) | {int(c) - 1 for c in
                                                                     np.searchsorted(ev.t, edges)})
    whole = encode_events(ev, cfg)
    for max_frames in (1, 3, 64):
        assert_same(encode_in_chunks(ev, cfg, cuts, max_frames=max_frames), whole)


def test_push_returns_completed_windows_only():
    enc = StreamEncoder(EncoderConfig(), DAVIS)
    frames, t0, t1 = enc.push(one_pixel([0, 19_999]))
    assert len(frames) == 0
    frames, t0, _ = enc.push(one_pixel([20_000]))
    assert t0.tolist() == [0] and frames[0, 0, 20, 10] == 194
    frames, t0, _ = enc.push(one_pixel([85_000]))
    assert t0.tolist() == [20_000, 40_000, 60_000]
    assert enc.flush()[1].tolist() == [80_000]


# ---------------------------------------------------------------- the real DAVIS346 recording

@pytest.fixture(scope="module")
def davis_events():
    from conftest import shared_file

    from evgrasp.io import read_events

    return read_events(shared_file("davis346_aestream.aedat4"))


@pytest.mark.parametrize("cfg_name", ["default", "overlap_half", "short_lif"])
def test_real_recording_matches_reference(davis_events, cfg_name):
    ev = davis_events
    assert ev.sensor_size == DAVIS and len(ev) == 117_667
    cfg = CONFIGS[cfg_name]
    want = reference_encode(ev, cfg)
    got = encode_events(ev, cfg)
    assert_same(got, want)
    if cfg_name == "default":
        assert got[0][:, 0].max() == 255 and got[0][:, 2].max() > 0  # busy pixels saturate
    assert_same(encode_in_chunks(ev, cfg, [1, 4_096, 50_001, 117_666]), want)


def test_real_recording_read_in_chunks(davis_events):
    from conftest import shared_file

    from evgrasp.io import open_recording

    rec = open_recording(shared_file("davis346_aestream.aedat4"))
    cfg = EncoderConfig()
    enc = StreamEncoder(cfg, rec.sensor_size)
    parts = [f for chunk in rec.chunks(max_events=9_999) for f in enc.iter_push(chunk)]
    parts.extend(enc.iter_flush())
    got = tuple(np.concatenate([p[i] for p in parts]) for i in range(3))
    assert_same(got, encode_events(davis_events, cfg))


# ---------------------------------------------------------------- the compact kernel state

@pytest.mark.parametrize("leak_per_ms", [0.0, 0.02])
def test_streams_longer_than_int32_time_match_reference(leak_per_ms):
    """``t_last`` starts as int32 microseconds since t0 and widens to int64 past 35.8 minutes,
    also in the middle of a push and of an LIF neuron's history."""
    rng = np.random.default_rng(5)
    size = (9, 7)
    limit = 1 << 31
    n = 3_000
    t = np.sort(np.concatenate([rng.integers(0, 5_000_000_000, n),
                                limit - 2_000 + rng.integers(-3_000, 3_000, 400)]))
    t[1::3] = t[0:-1:3] + 700  # pairs 0.7 ms apart: LIF spikes with the default leak
    t.sort()
    x = rng.integers(0, size[0], len(t))
    y = rng.integers(0, size[1], len(t))
    x[-500:], y[-500:] = 4, 3  # one busy neuron on both sides of the widening
    ev = Events(t, x, y, np.ones(len(t)), size)
    for cfg in (EncoderConfig(window_us=60_000_000, lif_leak_per_ms=leak_per_ms, lif_weight=0.5,
                              lif_reset_radius=1),
                EncoderConfig(window_us=90_000_000, stride_us=40_000_000,
                              lif_leak_per_ms=leak_per_ms)):
        want = reference_encode(ev, cfg)
        assert want[0][..., 2, :, :].max() > 0  # some LIF spikes
        enc = StreamEncoder(cfg, size)
        assert_same(encode_events(ev, cfg), want)
        cut = int(np.searchsorted(t, limit - 1_000))
        assert_same(encode_in_chunks(ev, cfg, [cut, cut + 1], max_frames=2), want)
        enc.push(ev)
        assert enc._t_last.dtype == np.int64


def test_counts_saturate_instead_of_overflowing():
    """65,538 events and spikes of one pixel in one window: each half of the pixel's count
    word stops at 65,535 (a wrapped count would read 2 and 3: values 194 and 231)."""
    n = 65_538
    ev = Events(np.arange(n) * 19_999 // n, np.full(n, 5), np.full(n, 6), np.ones(n), DAVIS)
    cfg = EncoderConfig(lif_threshold=0.5, lif_reset_radius=0)  # every event spikes
    frames, _, _ = encode_events(ev, cfg)
    assert frames.shape[0] == 1
    assert frames[0, :, 6, 5].tolist() == [255, 255, 255]  # SAE: the last event near the end
    assert_same((frames, *encode_events(ev, cfg)[1:]), reference_encode(ev, cfg))
    assert int(np.count_nonzero(frames[0])) == 3
