"""``evgrasp predict``, ``export`` and ``stream`` with pixel-wise grasp detectors
(:mod:`evgrasp.inference.pixel`)."""

from __future__ import annotations

import csv
import importlib.util
import io
import json
import math
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch
from conftest import ROOT, assert_clean_error, run_cli

from evgrasp.errors import EvgraspError
from evgrasp.grasp.letterbox import Letterbox
from evgrasp.grasp.maps import DecodeConfig, decode_maps
from evgrasp.grasp.metric import rect_correct
from evgrasp.grasp.rect import params_to_corners
from evgrasp.inference.pixel import (
    GRASP_COLUMNS,
    PIXEL_FORMAT,
    PixelPredictions,
    PixelPredictor,
    PixelSpec,
    model_kind,
    onnx_metadata,
    to_sensor,
)

SENSOR = (64, 48)  # the toy frames' sensor (W, H)
EVENT_CHANNELS = ["frequency", "sae", "lif"]
#: the toy model's decode settings: raw Q (the 1-epoch model's blurred Q has a single peak),
#: a low threshold and close peaks, so that windows have several grasps
DECODE = {"threshold": 0.01, "min_distance": 4, "sigma_q": 0.0}
TINY = f"""\
model: {{input_size: 64, model_options: {{channel_size: 8}}, decode: {json.dumps(DECODE)}}}
trainer: {{max_epochs: 1, logger: false, default_root_dir: run}}
data: {{split: recording, val_fraction: 0.2, test_fraction: 0.2, batch_size: 2,
        channels: [frequency, sae, lif]}}
"""


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _rows(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text)))


def _read(path: Path) -> list[dict[str, str]]:
    return _rows(path.read_text())


PIXEL_FIELDS = ("cx", "cy", "opening", "jaw", *(f"{c}{i}" for i in range(1, 5) for c in "xy"))


def assert_same_grasps(a: list[dict[str, str]], b: list[dict[str, str]], px: float = 1e-3
                       ) -> None:
    """The same windows, ranks and correct flags; positions within ``px`` pixels (another
    runtime or batch size changes the float rounding of the maps)."""
    assert [(r["window"], r["t_end_us"], r["rank"], r.get("correct")) for r in a] == [
        (r["window"], r["t_end_us"], r["rank"], r.get("correct")) for r in b]
    for ra, rb in zip(a, b, strict=True):
        if ra["rank"] == "":
            assert ra == rb
            continue
        for k in PIXEL_FIELDS:
            assert abs(float(ra[k]) - float(rb[k])) <= px + 1e-9, (k, ra, rb)
        assert abs(float(ra["angle_deg"]) - float(rb["angle_deg"])) <= 0.01, (ra, rb)
        assert abs(float(ra["q"]) - float(rb["q"])) <= 1e-4, (ra, rb)


# ---------------------------------------------------------------------------------------------
# fixtures: a pixel-wise checkpoint trained by the real CLI, a recording of the toy sensor


def _toy_recording(path: Path, seconds: float = 0.2, seed: int = 0) -> Path:
    """Random events of a bright bar moving across the 64 x 48 sensor, and its labels CSV."""
    from evgrasp.events import Events
    from evgrasp.io import write_recording
    from evgrasp.labels import write_labels_csv

    rng = np.random.default_rng(seed)
    n = int(seconds * 60_000)
    t = np.sort(rng.integers(0, int(seconds * 1e6), n)).astype(np.int64)
    cx = 10 + (t / (seconds * 1e6)) * 40
    x = np.clip(np.round(cx + rng.normal(0, 6, n)), 0, SENSOR[0] - 1)
    y = np.clip(np.round(rng.uniform(10, 38, n)), 0, SENSOR[1] - 1)
    p = rng.integers(0, 2, n)
    write_recording(path, Events(t, x, y, p, SENSOR), SENSOR)
    ts = np.arange(10_000, int(seconds * 1e6), 10_000)
    rects = []
    for tt in ts:
        c = 10 + tt / (seconds * 1e6) * 40
        rects.append([[c - 8, 10], [c + 8, 10], [c + 8, 38], [c - 8, 38]])
    write_labels_csv(path.with_suffix(".csv"), ts, ["bar"] * len(ts), np.array(rects))
    return path


@pytest.fixture(scope="module")
def pixel(tmp_path_factory) -> dict[str, Path]:
    """A GR-ConvNet checkpoint of the toy frames (64 x 64 input, 1 epoch, ~20 s), its frames
    file, a recording of the same sensor (labels beside it) and its ONNX export."""
    from evgrasp.data.toy import write_toy_frames

    root = tmp_path_factory.mktemp("pixel")
    frames = root / "toy.h5"
    write_toy_frames(frames, n_frames=90, n_recordings=9, class_per_recording=True,
                     multi_grasp=True)
    (root / "tiny.yaml").write_text(TINY)
    run_cli("fit", "--config", ROOT / "configs/grasp/grconvnet.yaml", "--config", "tiny.yaml",
            "--data.frames", frames, "--quiet", cwd=root, check=True)
    ckpt = root / "run" / "checkpoints" / "best.ckpt"
    assert ckpt.is_file()
    return {"root": root, "frames": frames, "ckpt": ckpt,
            "recording": _toy_recording(root / "take.aedat4")}


@pytest.fixture(scope="module")
def exported(pixel) -> tuple[Path, str]:
    out = pixel["root"] / "model.onnx"
    return out, run_cli("export", pixel["ckpt"], out, check=True).stderr


# ---------------------------------------------------------------------------------------------
# units (no model)


def _peak_maps(size: int, peaks: list[tuple[float, float, float, float, float]]) -> np.ndarray:
    """(4, S, S) maps with Gaussian Q peaks ``(q, cx, cy, theta, width_fraction)`` (input
    pixels, continuous coordinates) and each peak's angle and width around it."""
    maps = np.zeros((4, size, size), np.float32)
    maps[1] = 1.0
    yy, xx = np.mgrid[0:size, 0:size] + 0.5
    for q, cx, cy, theta, wf in peaks:
        g = q * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 1.5 ** 2))
        near = g > 0.01
        maps[0] = np.maximum(maps[0], g)
        maps[1][near], maps[2][near], maps[3][near] = np.cos(2 * theta), np.sin(2 * theta), wf
    return maps


def test_to_sensor_maps_a_known_input_peak_to_the_sensor_rectangle():
    """A peak at a known input pixel of a 346 x 260 sensor letterboxed to 64: centre through
    the inverse letterbox, sizes divided by its scale, angle unchanged."""
    lb = Letterbox((346, 260), 64)
    s, (ox, oy) = lb.scale, lb.offset
    assert oy > 0 and ox == 0
    maps = _peak_maps(64, [(0.9, 20.5, 30.5, math.radians(25), 0.5)])
    g = decode_maps(maps, 40.0, top_k=1, sigma_q=0, sigma_angle=0, sigma_width=0,
                    min_distance=4, threshold=0.1, jaw_ratio=0.5)
    np.testing.assert_allclose(g[0], [0.9, 20.5, 30.5, math.radians(25), 20.0, 10.0], atol=1e-5)
    out = to_sensor(g, lb)
    want = [0.9, (20.5 - ox) / s, (30.5 - oy) / s, math.radians(25), 20.0 / s, 10.0 / s]
    np.testing.assert_allclose(out[0], want, atol=1e-4)
    # the same rectangle as the input-pixel corners mapped point by point
    np.testing.assert_allclose(params_to_corners(out[:, 1:6]),
                               lb.inverse_points(params_to_corners(g[:, 1:6])), atol=1e-9)


class _MapsBackend:
    """Returns fixed maps for every input (records what it was given)."""

    def __init__(self, maps: np.ndarray):
        self.maps, self.seen = maps, []

    def __call__(self, x: np.ndarray) -> np.ndarray:
        self.seen.append(x)
        return np.repeat(self.maps[None], len(x), axis=0)


def _spec(**changes) -> PixelSpec:
    hp = {"model": "grconvnet", "in_channels": 3, "channels": EVENT_CHANNELS, "input_size": 64,
          "sensor_size": [346, 260], "encoder": {"channels": EVENT_CHANNELS, "window_us": 20_000},
          "max_width_px": 40.0, "decode": {"top_k": 3, "sigma_q": 0, "sigma_angle": 0,
                                           "sigma_width": 0, "min_distance": 4,
                                           "threshold": 0.1}}
    hp.update(changes)
    return PixelSpec.from_hparams("test", hp)


def test_predictor_ranks_sensor_grasps_and_drops_peaks_in_the_padding():
    lb = Letterbox((346, 260), 64)
    oy = lb.offset[1]
    maps = _peak_maps(64, [(0.5, 20.5, 30.5, 0.3, 0.5), (0.8, 45.5, 20.5, -1.0, 0.25),
                           (0.95, 30.5, oy / 2, 0.0, 0.5)])  # the best in the top padding
    p = PixelPredictor(_spec(), _MapsBackend(maps))
    frames = np.zeros((2, 3, 260, 346), np.uint8)
    preds = p.predict_frames(frames, [0, 10], [20, 30], (346, 260))
    assert len(preds) == 2 and [len(g) for g in preds.grasps] == [2, 2]
    np.testing.assert_allclose(preds.grasps[0][:, 0], [0.8, 0.5], atol=1e-5)
    np.testing.assert_allclose(preds.grasps[0][0, 1:3], lb.inverse_points([45.5, 20.5]),
                               atol=1e-4)
    assert p.backend.seen[0].shape == (2, 3, 64, 64)
    # --top-k overrides the checkpoint's decode.top_k
    one = PixelPredictor(_spec(), _MapsBackend(maps), top_k=1).predict_frames(frames)
    assert [len(g) for g in one.grasps] == [1, 1]


def test_rows_rank_grasps_and_keep_windows_without_one():
    g = np.array([[0.9, 10.0, 12.0, 0.2, 8.0, 4.0], [0.4, 30.0, 20.0, -0.5, 6.0, 3.0]])
    preds = PixelPredictions([g, np.zeros((0, 6))], np.array([0, 20]), np.array([20, 40]),
                             np.array([5, 6]))
    truth = params_to_corners(np.array([[10.5, 12.0, 0.25, 8.0, 4.0]]))
    preds.with_truth([truth, truth])
    rows = preds.rows()
    assert [(r["window"], r["rank"]) for r in rows] == [(5, 1), (5, 2), (6, None)]
    assert rows[0]["correct"] == 1 and rows[1]["correct"] is None and rows[2]["correct"] == 0
    assert rows[2]["q"] is None and rows[2]["x1"] is None and rows[2]["t_end_us"] == 40
    assert rows[1]["angle_deg"] == pytest.approx(math.degrees(-0.5))
    corners = np.array([[rows[1][f"x{k}"], rows[1][f"y{k}"]] for k in range(1, 5)])
    np.testing.assert_allclose(corners, params_to_corners(g[1, 1:6]))
    assert set(rows[0]) == {*GRASP_COLUMNS, "correct"}
    unlabelled = PixelPredictions([g], np.zeros(1), np.zeros(1), np.zeros(1)).with_truth(
        [np.zeros((0, 4, 2))])
    assert unlabelled.correct == [None]


def test_spec_survives_the_onnx_metadata_and_is_validated():
    spec = _spec()
    meta = spec.to_metadata()
    assert meta["evgrasp_format"] == PIXEL_FORMAT and json.loads(meta["channels"]) == EVENT_CHANNELS
    assert PixelSpec.from_metadata("m.onnx", meta) == spec
    with pytest.raises(EvgraspError, match="not a pixel-wise grasp detector exported"):
        PixelSpec.from_metadata("m.onnx", {**meta, "evgrasp_format": "evgrasp-grasp-1"})
    with pytest.raises(EvgraspError, match="in_channels=4 but 3 channels"):
        _spec(in_channels=4)
    with pytest.raises(EvgraspError, match="decode"):
        _spec(decode={"top_k": 0})
    with pytest.raises(EvgraspError, match="max_width_px"):
        _spec(max_width_px=-1)


def test_onnx_metadata_is_read_without_a_runtime(tmp_path):
    import onnx
    from onnx import TensorProto, helper

    node = helper.make_node("Identity", ["frames"], ["q"])
    graph = helper.make_graph([node], "g", [helper.make_tensor_value_info("frames",
                                                                          TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("q", TensorProto.FLOAT, [1])])
    model = helper.make_model(graph)
    for k, v in {"evgrasp_format": PIXEL_FORMAT, "encoder": json.dumps({"é": [1, 2]})}.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    path = tmp_path / "m.onnx"
    onnx.save(model, str(path))
    assert onnx_metadata(path) == {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert model_kind(path) == "pixel"
    for junk in (b"", b"\x00" * 64, b"\xff" * 7, path.read_bytes()[:-5]):
        (tmp_path / "junk.onnx").write_bytes(junk)
        assert onnx_metadata(tmp_path / "junk.onnx") == {}
        assert model_kind(tmp_path / "junk.onnx") == "classifier"  # its loader reports it
    assert model_kind(tmp_path / "missing.ckpt") == "classifier"


def _rgbd_frames(path: Path, n: int = 6, size: tuple[int, int] = SENSOR) -> Path:
    """A small RGB-D frames file (channels red, green, blue + depth) with one rectangle a frame."""
    from evgrasp.framesfile import FramesWriter

    rng = np.random.default_rng(1)
    w, h = size
    frames = rng.integers(0, 256, (n, 3, h, w), dtype=np.uint8)
    depth = rng.uniform(0.5, 1.5, (n, 1, h, w)).astype(np.float32)
    depth[:, :, :5, :7] = np.nan
    rect = np.array([[[10, 10], [40, 12], [39, 30], [9, 28]]], np.float32)
    with FramesWriter(path, ["red", "green", "blue"], size, classes=["obj"], depth=True) as fw:
        fw.add_source("scene")
        fw.append(frames, np.arange(n) * 1000, np.arange(n) * 1000 + 1000, ["obj"] * n,
                  [rect] * n, depth=depth)
    return path


@pytest.mark.slow  # importing Lightning (the dataset's module) takes ~6 s
def test_rgbd_preprocessing_is_the_datasets(tmp_path):
    """Depth and colour channels, picked by name and letterboxed, as PixelGraspDataset feeds
    training; such a model cannot take events."""
    from evgrasp.data.pixel import PixelGraspDataModule

    path = _rgbd_frames(tmp_path / "rgbd.h5")
    channels = ["depth", "blue", "red"]
    dm = PixelGraspDataModule(str(path), input_size=32, split="all", channels=channels,
                              cache=False)
    ds = dm.dataset("train")
    spec = _spec(in_channels=3, channels=channels, input_size=32, sensor_size=list(SENSOR),
                 encoder={})
    p = PixelPredictor(spec, _MapsBackend(np.zeros((4, 32, 32), np.float32)))
    with h5py.File(path) as f:
        frames, depth = f["frames"][:], f["depth"][:]
    idx = ds.labels.frame
    got = p.preprocess(frames[idx], SENSOR, ["red", "green", "blue"], depth[idx])
    want = np.stack([ds[i]["image"].numpy() for i in range(len(ds))])
    np.testing.assert_array_equal(got, want)
    with pytest.raises(EvgraspError, match="not event encodings"):
        p.encoder_config()
    with pytest.raises(EvgraspError, match="missing depth"):
        p.check_channels(["red", "green", "blue"], False, "x.h5")


# ---------------------------------------------------------------------------------------------
# the real CLI on a trained checkpoint


@pytest.mark.slow
def test_predict_frames_file_writes_ranked_sensor_grasps(pixel, tmp_path):
    out = tmp_path / "grasps.csv"
    proc = run_cli("predict", pixel["ckpt"], pixel["frames"], "--out", out, "--runtime",
                   "torch", check=True)
    rows = _read(out)
    assert list(rows[0]) == [*GRASP_COLUMNS, "correct"]
    with h5py.File(pixel["frames"]) as f:
        n, t1 = len(f["frames"]), f["t_end_us"][:]
        ids = f["labels/class_id"][:]
    windows = [int(r["window"]) for r in rows]
    assert sorted(set(windows)) == list(range(n)) and windows == sorted(windows)
    n_labelled = n_correct = 0
    many = 0
    for w in range(n):
        mine = [r for r in rows if int(r["window"]) == w]
        assert all(int(r["t_end_us"]) == t1[w] for r in mine)
        if mine[0]["rank"] == "":
            assert len(mine) == 1 and mine[0]["q"] == ""
            continue
        assert [int(r["rank"]) for r in mine] == list(range(1, len(mine) + 1))
        assert len(mine) <= 5
        many += len(mine) > 1
        qs = [float(r["q"]) for r in mine]
        assert qs == sorted(qs, reverse=True)
        for r in mine:
            cx, cy, ang, op, jaw = (float(r[k]) for k in ("cx", "cy", "angle_deg", "opening",
                                                           "jaw"))
            assert 0 <= cx <= SENSOR[0] and 0 <= cy <= SENSOR[1] and -90 <= ang < 90
            corners = np.array([[float(r[f"x{k}"]), float(r[f"y{k}"])] for k in range(1, 5)])
            np.testing.assert_allclose(
                corners, params_to_corners([cx, cy, math.radians(ang), op, jaw]), atol=2e-4)
        assert all(r["correct"] == "" for r in mine[1:])
        if ids[w] >= 0:
            n_labelled += 1
            n_correct += int(mine[0]["correct"])
        else:
            assert mine[0]["correct"] == ""
    assert many > 0  # the decode settings of the checkpoint give several grasps
    assert (f"{n} windows predicted, {len(rows)} grasps; {n_labelled} labelled: grasp accuracy "
            f"{n_correct / n_labelled:.4f}") in proc.stderr
    top1 = run_cli("predict", pixel["ckpt"], pixel["frames"], "--top-k", "1", "--runtime",
                   "torch", "--quiet", check=True)
    assert proc.stderr.count("\n") == 2 and top1.stderr == ""
    assert len(_rows(top1.stdout)) == n
    assert_clean_error(run_cli("predict", pixel["ckpt"], pixel["frames"], "--out", out),
                       "already exists")


@pytest.mark.slow
def test_predictor_is_the_training_pipeline(pixel):
    """Inputs equal to PixelGraspDataset's; grasps are PixelGraspModule.decode's, mapped to the
    sensor, without those centred in the letterbox padding (the next peaks fill their ranks);
    rank 1 is scored as the module scores it wherever its best peak is inside."""
    from evgrasp.data.pixel import PixelGraspDataModule
    from evgrasp.training.pixel_module import PixelGraspModule

    module = PixelGraspModule.load_from_checkpoint(pixel["ckpt"], map_location="cpu").eval()
    dm = PixelGraspDataModule(str(pixel["frames"]), input_size=64, split="all",
                              channels=EVENT_CHANNELS, cache=False)
    ds = dm.dataset("train")
    images = torch.stack([ds[i]["image"] for i in range(len(ds))])
    p = PixelPredictor.from_checkpoint(pixel["ckpt"], runtime="torch")
    assert p.spec.decode == DecodeConfig(**{**DecodeConfig().__dict__, **DECODE})
    with h5py.File(pixel["frames"]) as f:
        frames = f["frames"][:][ds.labels.frame]
    np.testing.assert_array_equal(p.preprocess(frames, SENSOR, EVENT_CHANNELS), images.numpy())
    with torch.inference_mode():
        ref = module.decode(module(images))
    preds = p.predict_frames(frames, frame_channels=EVENT_CHANNELS)
    lb = Letterbox(SENSOR, 64)
    dropped = 0
    for i, g in enumerate(ref):
        g = to_sensor(g, lb)
        inside = (g[:, 1] >= 0) & (g[:, 1] <= SENSOR[0]) & (g[:, 2] >= 0) & (g[:, 2] <= SENSOR[1])
        dropped += int((~inside).sum())
        np.testing.assert_allclose(preds.grasps[i][:inside.sum()], g[inside], atol=1e-4)
        assert len(preds.grasps[i]) == min(5, len(preds.grasps[i])) >= inside.sum()
        if len(g) and inside[0]:
            truth = ds.rects_px(i)
            assert rect_correct(params_to_corners(ref[i][0, 1:6]), truth) == rect_correct(
                preds.corners(i)[0], lb.inverse_points(truth))
    assert dropped > 0  # the raw Q of the 1-epoch model has peaks along the padding


@pytest.mark.slow
def test_predict_recording_equals_its_encoded_frames_file(pixel, tmp_path):
    """A recording (labels CSV beside it) is encoded with the checkpoint's encoder settings: the
    same rows as the frames file `evgrasp encode` makes of it with those settings."""
    rec = pixel["recording"]
    proc = run_cli("predict", pixel["ckpt"], rec, "--runtime", "torch", check=True)
    rows = _rows(proc.stdout)
    assert list(rows[0]) == [*GRASP_COLUMNS, "correct"]
    assert "10 windows predicted" in proc.stderr and "10 labelled: grasp accuracy" in proc.stderr
    frames = tmp_path / "take.h5"
    run_cli("encode", rec, frames, "--lif-threshold", "1.2", "--quiet", check=True)
    ref = _rows(run_cli("predict", pixel["ckpt"], frames, "--runtime", "torch", "--quiet",
                        check=True).stdout)
    assert_same_grasps(rows, ref, px=1e-4)
    assert {r["correct"] for r in rows if r["rank"] == "1"} <= {"0", "1"}


@pytest.mark.slow
def test_export_runs_with_onnx_runtime_like_the_checkpoint(pixel, exported, tmp_path):
    import onnx

    out, stderr = exported
    assert "pixel-wise grasp maps q, cos, sin, width" in stderr and "max |ONNX - PyTorch|" in stderr
    model = onnx.load(str(out))
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["evgrasp_format"] == PIXEL_FORMAT and meta["model"] == "grconvnet"
    assert json.loads(meta["channels"]) == EVENT_CHANNELS and json.loads(meta["input_size"]) == 64
    assert json.loads(meta["sensor_size"]) == list(SENSOR)
    assert json.loads(meta["decode"])["threshold"] == DECODE["threshold"]
    assert [o.name for o in model.graph.output] == ["q", "cos", "sin", "width"]
    dims = model.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param and [d.dim_value for d in dims[1:]] == [3, 64, 64]
    assert model_kind(out) == "pixel" and model_kind(pixel["ckpt"]) == "pixel"

    onx = PixelPredictor.from_checkpoint(out)
    ref = PixelPredictor.from_checkpoint(pixel["ckpt"], runtime="torch")
    assert onx.spec == ref.spec
    with h5py.File(pixel["frames"]) as f:
        frames = f["frames"][:]
    want = ref.predict_frames(frames, batch_size=7)
    in_memory = PixelPredictor.from_checkpoint(pixel["ckpt"], runtime="onnxruntime")
    runners = [(onx, 1), (onx, 64), (in_memory, 5)]
    if importlib.util.find_spec("openvino") is not None:
        runners.append((PixelPredictor.from_checkpoint(out, runtime="openvino"), 8))
    for runner, batch_size in runners:
        got = runner.predict_frames(frames, batch_size=batch_size)
        assert [len(g) for g in got.grasps] == [len(g) for g in want.grasps]
        for a, b in zip(got.grasps, want.grasps, strict=True):
            np.testing.assert_allclose(a[:, 1:], b[:, 1:], atol=1e-3)  # px (and radians)
            np.testing.assert_allclose(a[:, 0], b[:, 0], atol=1e-4)
    # the CLI: the same CSV from the .onnx as from the .ckpt, within 1e-3 px, in fp32 (`auto`
    # is bf16 on a CPU with bf16 units, whose rounding moves the toy model's weak peaks)
    a = _rows(run_cli("predict", out, pixel["frames"], "--precision", "fp32", "--quiet",
                      check=True).stdout)
    b = _rows(run_cli("predict", pixel["ckpt"], pixel["frames"], "--runtime", "torch",
                      "--precision", "fp32", "--quiet", check=True).stdout)
    assert_same_grasps(a, b, px=1e-3)
    assert_clean_error(run_cli("export", pixel["ckpt"], tmp_path / "q.onnx", "--int8-dense"),
                       "--int8-dense", "pixel-wise grasp detector has none")
    assert not (tmp_path / "q.onnx").exists()


@pytest.mark.slow
def test_render_draws_oriented_grasps_into_a_video(pixel, tmp_path):
    video = tmp_path / "grasps.mp4"
    run_cli("predict", pixel["ckpt"], pixel["frames"], "--render", video, "--render-scale", "3",
            "--runtime", "torch", "--quiet", "--out", tmp_path / "g.csv", check=True)
    cap = cv2.VideoCapture(str(video))
    with h5py.File(pixel["frames"]) as f:
        n = len(f["frames"])
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == n
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (192, 144)
    from evgrasp.inference.render import PRED_BGR, TRUE_BGR, draw_grasps

    frame = np.zeros((3, 48, 64), np.uint8)
    g = np.array([[0.9, 30.0, 20.0, 0.3, 20.0, 10.0]])
    truth = params_to_corners(np.array([[20.0, 30.0, -0.4, 16.0, 8.0]]))
    img = draw_grasps(frame, SENSOR, g, truth, True, scale=2)
    assert img.shape == (96, 128, 3)
    red = np.all(img == PRED_BGR, axis=-1)
    green = np.all(img == TRUE_BGR, axis=-1)
    assert red.sum() > 50 and green.sum() > 20
    assert not np.any(draw_grasps(frame, SENSOR, np.zeros((0, 6)), scale=2)[40:, :] != 0)


@pytest.mark.slow
def test_stream_prints_the_best_grasp_per_window(pixel):
    proc = run_cli("stream", pixel["recording"], pixel["ckpt"], "--json",
                   "--as-fast-as-possible", "--runtime", "torch", check=True)
    lines = [json.loads(line) for line in proc.stdout.splitlines()]
    rows, summary = lines[:-1], lines[-1]["summary"]
    assert summary["windows"] == summary["predicted"] == len(rows) == 10
    ref = _rows(run_cli("predict", pixel["ckpt"], pixel["recording"], "--runtime", "torch",
                        "--quiet", check=True).stdout)
    best = [r for r in ref if r["rank"] in ("1", "")]
    assert [r["t_end_us"] for r in rows] == [int(r["t_end_us"]) for r in best]
    for got, want in zip(rows, best, strict=True):
        if want["q"] == "":
            assert got["q"] is None
            continue
        assert got["cx"] == pytest.approx(float(want["cx"]), abs=0.01)
        assert got["angle_deg"] == pytest.approx(float(want["angle_deg"]), abs=0.01)
        assert np.array(got["corners"]).shape == (4, 2)
    text = run_cli("stream", pixel["recording"], pixel["ckpt"], "--as-fast-as-possible",
                   "--runtime", "torch", "--max-windows", "3", "--quiet", check=True).stdout
    assert len(text.splitlines()) == 4 and ("grasp q" in text or "no grasp" in text)


@pytest.mark.slow
def test_wrong_kind_channels_or_sensor_is_one_line(pixel, infer_data, tmp_path):
    rgbd = _rgbd_frames(tmp_path / "cornell.h5")
    assert_clean_error(run_cli("predict", pixel["ckpt"], rgbd, "--runtime", "torch"),
                       "cornell.h5", "the model takes frequency,sae,lif")
    other = _rgbd_frames(tmp_path / "big.h5", size=(80, 60))
    with h5py.File(other, "a") as f:  # event channels, another sensor
        f.attrs["channels"] = EVENT_CHANNELS
    assert_clean_error(run_cli("predict", pixel["ckpt"], other, "--runtime", "torch"),
                       "sensor 80x60 differs from the 64x48", "--resize-sensor")
    proc = run_cli("predict", pixel["ckpt"], other, "--runtime", "torch", "--resize-sensor",
                   check=True)
    assert "warning" in proc.stderr and len(_rows(proc.stdout)) >= 6
    # a classifier's checkpoint with the pixel-wise option
    assert_clean_error(run_cli("predict", infer_data["ckpt"], infer_data["frames"], "--top-k",
                               "3"), "--top-k is for pixel-wise grasp detectors")
    # a pixel-wise checkpoint where a classifier's is needed: training it as a classifier
    proc = run_cli("test", "--ckpt_path", pixel["ckpt"], "--data.frames", pixel["frames"])
    assert proc.returncode == 2 and "pixel-wise" in proc.stderr and "Traceback" not in proc.stderr
