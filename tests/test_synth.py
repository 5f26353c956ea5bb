"""The synthetic generator in memory: objects, event model, labels, signal and domains."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from evgrasp.labels import read_labels_csv, write_labels_csv
from evgrasp.synth import (
    PLAIN,
    SENSOR_SIZE,
    DvsParams,
    DvsSimulator,
    Scene,
    SynthOptions,
    SynthRecording,
    draw_look,
    dvs_params,
    make_class,
    make_classes,
    make_distractor,
    make_trajectory,
    plan,
)
from evgrasp.synth.look import LIGHT_RANGE, MAX_TILT_DEG
from evgrasp.synth.scene import keystone_margin, project

W, H = SENSOR_SIZE
WINDOW_US = 20_000


def _recording(domain="egrasp", light="bright", seconds=0.2, class_id=0, index=0, seed=0):
    opts = SynthOptions(classes=class_id + 1, recordings_per_class=index + 1, seconds=seconds,
                        seed=seed, light=light, domain=domain)
    spec = next(s for s in plan(opts) if s.class_id == class_id and s.index == index)
    return SynthRecording(opts, spec)


def _box_contrast(rec: SynthRecording) -> float:
    """Mean events per pixel inside the grasp boxes / outside, over 20 ms count images."""
    ev = rec.events()
    t_lab, _, rects = rec.labels()
    inside, outside = [], []
    for t0 in range(0, rec.duration_us - WINDOW_US + 1, WINDOW_US):
        win = ev.slice_time(t0, t0 + WINDOW_US)
        counts = np.bincount(win.y.astype(np.int64) * W + win.x, minlength=W * H).reshape(H, W)
        r = rects[t_lab == t0 + WINDOW_US]
        mask = np.zeros((H, W), bool)
        for x0, y0, x1, y1 in zip(r[..., 0].min(1), r[..., 1].min(1), r[..., 0].max(1),
                                  r[..., 1].max(1), strict=True):
            mask[int(y0):int(np.ceil(y1)), int(x0):int(np.ceil(x1))] = True
        inside.append(counts[mask].mean())
        outside.append(counts[~mask].mean())
    return float(np.mean(inside) / np.mean(outside))


def test_classes_depend_only_on_seed_domain_and_index():
    a, b = make_classes(12, 0, "egrasp"), make_classes(12, 0, "egrasp")
    assert [c.name for c in a] == [c.name for c in b]
    assert len({c.name for c in a}) == 12
    # class 5 is the same whether 6 or 12 classes are made
    c5 = make_class(5, 0, "egrasp")
    assert c5.name == a[5].name and np.array_equal(c5.grasps, a[5].grasps)
    assert not np.allclose(make_class(3, 1, "egrasp").grasps, a[3].grasps)
    assert all(len(c.grasps) == 1 for c in a)
    neuro = make_classes(12, 0, "neuro")
    assert all(len(c.grasps) >= 2 for c in neuro)
    assert {c.family for c in a}.isdisjoint({c.family for c in neuro})
    # a similar pair: same family and texture, other proportions
    assert a[0].family == a[1].family and a[0].texture == a[1].texture
    assert not np.allclose(a[0].grasps, a[1].grasps)


def test_events_deterministic_sorted_inside_sensor():
    rec = _recording(seconds=0.15)
    ev = rec.events()
    again = _recording(seconds=0.15).events()
    assert ev.equals(again)
    assert len(ev) > 10_000
    assert np.all(np.diff(ev.t) >= 0)
    assert ev.x.min() >= 0 and ev.x.max() < W and ev.y.min() >= 0 and ev.y.max() < H
    assert ev.t.min() >= 0 and ev.t.max() <= rec.duration_us
    assert set(np.unique(ev.p)) == {0, 1}
    assert ev.sensor_size == SENSOR_SIZE and ev.camera.startswith("DAVIS346_SYNTH")
    # chunks are sorted and follow each other in time
    chunks = list(rec.chunks())
    assert all(c1.t[0] >= c0.t[-1] for c0, c1 in zip(chunks, chunks[1:], strict=False))
    other_seed = _recording(seconds=0.15, seed=1).events()
    assert not (len(other_seed) == len(ev) and np.array_equal(other_seed.t, ev.t))


@pytest.mark.slow  # simulates seconds of events (--durations: over 1.2 s)
def test_event_rate_like_a_real_davis346_while_moving():
    rates = [len(_recording(domain=d, seconds=0.2, class_id=c).events()) / 0.2
             for d in ("egrasp", "neuro") for c in (0, 2)]
    assert all(1e5 <= r <= 5e6 for r in rates), rates


@pytest.mark.parametrize("domain", ["egrasp", "neuro"])
def test_labels_inside_sensor_at_1khz(tmp_path, domain):
    for class_id in range(4):
        rec = _recording(domain=domain, seconds=3.0, class_id=class_id)
        t, names, rects = rec.labels()
        g = len(rec.obj.grasps)
        assert np.array_equal(np.unique(t), np.arange(0, 3_000_001, 1000))
        assert len(t) == 3001 * g and set(names) == {rec.spec.class_name}
        # corners were clipped only by float rounding, if at all
        assert rects[..., 0].min() > 1 and rects[..., 0].max() < W - 1
        assert rects[..., 1].min() > 1 and rects[..., 1].max() < H - 1
        path = tmp_path / f"{domain}{class_id}.csv"
        write_labels_csv(path, t, names, rects)
        labels = read_labels_csv(path, sensor_size=SENSOR_SIZE)
        name, now = labels.for_window(20_000)
        assert name == rec.spec.class_name and now.shape == (g, 4, 2)
        # a rectangle seen by a tilted camera: opposite sides differ by the keystone only
        k = keystone_margin(rec.look, SENSOR_SIZE)
        for a, b, c, d in ((0, 1, 3, 2), (1, 2, 0, 3)):
            side = np.linalg.norm(rects[:, b] - rects[:, a], axis=1)
            opposite = np.linalg.norm(rects[:, d] - rects[:, c], axis=1)
            ratio = side / opposite
            assert np.all(np.abs(np.log(ratio)) <= 2 * np.log(1 / (1 - k)) + 1e-9)


def test_a_straight_down_camera_keeps_rectangles_rectangles():
    obj = make_class(0, 0, "egrasp")
    traj = make_trajectory(np.random.default_rng(0), obj, "egrasp", SENSOR_SIZE, PLAIN)
    rects = project(traj.homographies(np.linspace(0, 2, 201)),
                    obj.grasps.reshape(-1, 2)).reshape(-1, 4, 2)
    side = np.linalg.norm(rects[:, 1] - rects[:, 0], axis=1)
    opposite = np.linalg.norm(rects[:, 2] - rects[:, 3], axis=1)
    assert np.allclose(side, opposite, rtol=1e-9)


@pytest.mark.parametrize("domain", ["egrasp", "neuro"])
def test_the_most_tilted_camera_keeps_object_and_grasps_in_view(domain):
    """Worst case of every draw: the largest tilt towards a corner, the fastest motion."""
    t = np.linspace(0, 4, 2001)
    for i in range(6):
        obj = make_class(i, 0, domain)
        look = replace(PLAIN, tilt=np.radians(MAX_TILT_DEG), tilt_dir=np.pi / 4 + i * np.pi / 2,
                       speed=1.6, speed_wobble=(0.7, 1.5, 0.0))
        traj = make_trajectory(np.random.default_rng(i), obj, domain, SENSOR_SIZE, look)
        outline = np.concatenate([p for p, sign in obj.primitives if sign > 0]
                                 + [obj.grasps.reshape(-1, 2)])
        pts = project(traj.homographies(t), outline)
        assert pts[..., 0].min() > 0 and pts[..., 0].max() < W
        assert pts[..., 1].min() > 0 and pts[..., 1].max() < H


def test_time_warp_never_runs_backwards_and_keeps_mean_speed():
    rng = np.random.default_rng(5)
    for _ in range(20):
        look = draw_look(rng, "egrasp", "bright")
        t = np.linspace(0, 10, 10_001)
        tau = look.time_warp(t)
        assert tau[0] == 0.0 and np.all(np.diff(tau) > 0)
        assert tau[-1] / 10 == pytest.approx(look.speed, rel=0.1 / 10 / look.speed_wobble[1] + 0.02)


def test_every_recording_has_its_own_look():
    """Light, speed, tilt, table, distractors and sensor noise vary between recordings of one
    class, and the light setting shifts the light level by an order of magnitude."""
    recs = [_recording(seconds=0.05, class_id=0, index=j) for j in range(12)]
    looks = [r.look for r in recs]
    assert len({lk.illumination for lk in looks}) == 12
    assert len({lk.tilt for lk in looks}) == 12 and len({lk.speed for lk in looks}) == 12
    assert len({lk.table for lk in looks}) >= 3
    assert len({lk.distractors for lk in looks}) >= 2
    assert all(LIGHT_RANGE["bright"][0] <= lk.illumination <= LIGHT_RANGE["bright"][1]
               for lk in looks)
    dim = [_recording(light="dim", seconds=0.05, index=j).look.illumination for j in range(12)]
    assert max(dim) < 0.1 * min(lk.illumination for lk in looks)
    params = [dvs_params("egrasp", "bright", np.random.default_rng(j)) for j in range(12)]
    assert len({p.refractory_us for p in params}) == 12
    assert len({p.background_hz for p in params}) == 12
    assert all(100 <= p.refractory_us <= 500 and 0.01 <= p.background_hz <= 5 for p in params)


def test_distractors_are_smaller_than_any_class_and_not_on_the_object():
    rng = np.random.default_rng(0)
    smallest = min(c.radius for d in ("egrasp", "neuro") for c in make_classes(20, 0, d))
    assert max(make_distractor(rng).radius for _ in range(200)) < smallest
    # on the table around the object, clear of it and of its grasps, and visible
    for i in range(4):
        obj = make_class(i, 0, "egrasp")
        traj = make_trajectory(np.random.default_rng(i), obj, "egrasp")
        scene = Scene(obj, traj, np.random.default_rng(i), replace(PLAIN, distractors=3))
        plain = Scene(obj, traj, np.random.default_rng(i), PLAIN)
        assert len(scene.distractors) == 3
        for d, centre in scene.distractors:
            assert np.hypot(*centre) >= obj.radius + d.radius + 6
        assert not np.allclose(scene.canvas, plain.canvas)


def test_class_seed_gives_new_recordings_of_the_same_classes():
    base = SynthOptions(classes=3, recordings_per_class=1, seconds=0.05, seed=0)
    other = replace(base, seed=7, class_seed=0)
    assert [s.name for s in plan(base)] == [s.name for s in plan(other)]
    a, b = SynthRecording(base, plan(base)[2]), SynthRecording(other, plan(other)[2])
    assert np.array_equal(a.obj.grasps, b.obj.grasps)
    assert a.look != b.look and a.trajectory.theta0 != b.trajectory.theta0
    # without class_seed another seed makes other classes
    c = SynthRecording(replace(base, seed=7), plan(replace(base, seed=7))[2])
    assert not np.array_equal(a.obj.grasps, c.obj.grasps)


def test_signal_inside_the_grasp_box_far_above_background():
    for class_id in (0, 2):
        assert _box_contrast(_recording(seconds=0.2, class_id=class_id)) > 4.0


@pytest.mark.slow  # simulates seconds of events (--durations: over 1.2 s)
def test_dim_light_lowers_signal_to_noise():
    bright = [_box_contrast(_recording(seconds=0.2, class_id=c)) for c in (0, 2)]
    dim = [_box_contrast(_recording(light="dim", seconds=0.2, class_id=c)) for c in (0, 2)]
    # same objects and trajectories (light is not part of the seed)
    assert np.mean(dim) < 0.75 * np.mean(bright), (bright, dim)
    n_bright = len(_recording(seconds=0.2).events())
    n_dim = len(_recording(light="dim", seconds=0.2).events())
    assert n_dim < n_bright


def _hot_pixel_count(rec: SynthRecording) -> int:
    """Pixels above 100 Hz that fire in at least 80 % of the 20 ms windows (a rate-tail stat)."""
    ev = rec.events()
    n_win = rec.duration_us // WINDOW_US
    pix = ev.y.astype(np.int64) * W + ev.x
    rate = np.bincount(pix, minlength=W * H) / (rec.duration_us * 1e-6)
    win = np.minimum(ev.t // WINDOW_US, n_win - 1)
    active = np.unique(pix * n_win + win) // n_win
    windows = np.bincount(active, minlength=W * H)
    return int(np.sum((rate > 100) & (windows >= 0.8 * n_win)))


@pytest.mark.slow  # simulates seconds of events (--durations: over 1.2 s)
def test_a_simple_statistic_separates_the_domains():
    egrasp = [_hot_pixel_count(_recording("egrasp", seconds=0.3, class_id=c)) for c in range(3)]
    neuro = [_hot_pixel_count(_recording("neuro", seconds=0.3, class_id=c)) for c in range(3)]
    assert max(egrasp) < 8 < min(neuro), (egrasp, neuro)
    # and the objects appear smaller in the neuro set: grasp boxes per object radius in pixels
    scale_e = [_recording("egrasp", class_id=c).trajectory.s0 * make_class(c, 0, "egrasp").radius
               for c in range(4)]
    scale_n = [_recording("neuro", class_id=c).trajectory.s0 * make_class(c, 0, "neuro").radius
               for c in range(4)]
    assert max(scale_n) < min(scale_e)


def _quiet_sim(first, **kw):
    params = DvsParams(threshold_spread=0.0, background_hz=0.0, hot_pixels=0, **kw)
    sim = DvsSimulator(params, first, 0.0, np.random.default_rng(0))
    sim.reset(first)
    return sim


def test_dvs_interpolated_timestamps_and_refractory_period():
    first = np.zeros((2, 3), np.float32)
    ramp = first.copy()
    ramp[0, 1] = 1.0   # +1.0 log units in 1 ms: 4 ON crossings at 250, 500, 750, 1000 us
    ramp[1, 2] = -0.5  # two OFF crossings at 500 and 1000 us
    sim = _quiet_sim(first, threshold_on=0.25, threshold_off=0.25, refractory_us=1.0)
    sim.step(ramp, 1000.0)
    ev = sim.take()
    on = ev.p == 1
    assert ev.t[on].tolist() == [250, 500, 750, 1000]
    assert set(zip(ev.x[on].tolist(), ev.y[on].tolist(), strict=True)) == {(1, 0)}
    assert ev.t[~on].tolist() == [500, 1000] and set(ev.x[~on].tolist()) == {2}
    # a refractory period of 300 us drops the crossings at 500 and 1000 us
    sim = _quiet_sim(first, threshold_on=0.25, threshold_off=0.25, refractory_us=300.0)
    sim.step(ramp, 1000.0)
    ev = sim.take()
    assert ev.t[ev.p == 1].tolist() == [250, 750]
    # the memory moved on: going back down gives OFF events, not a late ON burst
    sim.step(first.copy(), 2000.0)
    later = sim.take()
    assert len(later) and np.all(later.p[later.x == 1] == 0)


def test_dvs_lowpass_smooths_a_fast_step():
    first = np.zeros((1, 1), np.float32)
    step = np.full((1, 1), 1.0, np.float32)
    fast = _quiet_sim(first, refractory_us=1.0)
    slow = _quiet_sim(first, refractory_us=1.0, lowpass_tau_us=3000.0)
    for k in range(1, 4):
        fast.step(step, 1000.0 * k)
        slow.step(step, 1000.0 * k)
    tf, ts = fast.take().t, slow.take().t
    assert len(tf) == 4 and np.all(tf <= 1000)
    assert len(ts) < len(tf) and ts.max() > 1000  # fewer and later events


def test_background_activity_and_hot_pixels():
    frame = np.zeros((H, W), np.float32)
    params = DvsParams(background_hz=1.0, hot_pixels=3, hot_pixel_hz=400.0)
    sim = DvsSimulator(params, frame, 0.0, np.random.default_rng(3))
    for k in range(1, 201):  # a static scene for 0.2 s
        sim.step(frame, 1000.0 * k)
    ev = sim.take()
    assert np.all(np.diff(ev.t) >= 0)
    counts = np.bincount(ev.y.astype(np.int64) * W + ev.x, minlength=W * H)
    hot = np.sort(counts)[-3:]
    assert hot.min() > 20  # ~400 Hz x 0.2 s each
    background = counts.sum() - hot.sum()
    expected = W * H * 1.0 * 0.2
    assert 0.8 * expected < background < 1.2 * expected
