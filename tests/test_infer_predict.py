"""``Predictor`` and ``evgrasp predict`` on frames files and raw recordings."""

from __future__ import annotations

import csv
import shutil

import cv2
import h5py
import numpy as np
import pytest
import torch
from conftest import assert_clean_error, run_cli, shared_file
from test_infer_support import CLASSES, INPUT_SIZE, write_labels_csv

from evgrasp.errors import EvgraspError
from evgrasp.hardware import cpu_info, installed, resolve_inference
from evgrasp.inference import InferenceWarning, Predictor, preprocess
from evgrasp.inference.predictor import box_iou
from evgrasp.inference.render import FrameSink, draw
from evgrasp.inference.sources import open_input
from evgrasp.io import read_events
from evgrasp.labels import rect_to_bbox


def _rows(path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_box_iou_best_match():
    box = np.array([0.0, 0.0, 10.0, 10.0])
    assert box_iou(box, [[5, 5, 15, 15]]) == pytest.approx(25 / 175)
    assert box_iou(box, [[20, 20, 30, 30], [0, 0, 10, 5]]) == pytest.approx(0.5)
    assert np.isnan(box_iou(box, np.zeros((0, 4))))
    assert box_iou(np.array([5.0, 5.0, 1.0, 1.0]), [[0, 0, 10, 10]]) == 0.0  # inverted box


def test_predictor_matches_the_training_pipeline(infer_data):
    """Same inputs and outputs as GraspModule on the data module's images (the training path)."""
    from evgrasp.data import FramesDataset, GraspDataModule
    from evgrasp.training import GraspModule

    dm = GraspDataModule(str(infer_data["frames"]), input_size=INPUT_SIZE, num_workers=0)
    ds = FramesDataset(dm.frames, dm.labels, INPUT_SIZE)
    images = torch.stack([ds[i]["image"] for i in range(len(ds))])
    with h5py.File(infer_data["frames"]) as f:
        frames = f["frames"][:][dm.labels.frame]
    np.testing.assert_array_equal(preprocess(frames, INPUT_SIZE), images.numpy())

    module = GraspModule.load_from_checkpoint(infer_data["ckpt"], map_location="cpu").eval()
    with torch.inference_mode():
        out = module.predict_step(images, 0)
    preds = Predictor.from_checkpoint(infer_data["ckpt"]).predict_frames(frames)
    np.testing.assert_array_equal(preds.class_id, out["class_id"].numpy())
    np.testing.assert_allclose(preds.prob, out["score"].numpy(), atol=1e-6)
    np.testing.assert_allclose(preds.box, out["box"].numpy() * [346, 260, 346, 260], atol=1e-3)


@pytest.mark.parametrize("channels_last", [False, True])
def test_bf16_agrees_with_fp32(infer_data, channels_last):
    """The bf16 path (weights cast once, not autocast) runs in bf16 and stays close to fp32."""
    with h5py.File(infer_data["frames"]) as f:
        frames = f["frames"][:16]
    fp32 = Predictor.from_checkpoint(infer_data["ckpt"])
    bf16 = Predictor.from_checkpoint(infer_data["ckpt"], precision="bf16",
                                     channels_last=channels_last)
    assert all(p.dtype == torch.bfloat16 for p in bf16.backend.net.parameters())
    a, b = fp32.predict_frames(frames), bf16.predict_frames(frames)
    assert b.box.dtype == a.box.dtype
    clear = a.prob > 0.9  # bf16 may only flip a class where fp32 itself hesitates
    np.testing.assert_array_equal(a.class_id[clear], b.class_id[clear])
    np.testing.assert_allclose(b.prob, a.prob, atol=0.05)
    np.testing.assert_allclose(b.box, a.box, atol=0.03 * 346)
    assert not np.array_equal(a.box, b.box)  # it did run in another precision


def test_predict_events_equals_the_frames_file_made_with_the_same_settings(infer_data):
    """A raw recording is encoded with the checkpoint's encoder settings (stride 5 ms here)."""
    p = Predictor.from_checkpoint(infer_data["ckpt"])
    from_events = p.predict_events(read_events(infer_data["recording"]))
    with h5py.File(infer_data["frames"]) as f:
        frames, t0 = f["frames"][:], f["t_start_us"][:]
    from_frames = p.predict_frames(frames, t0)
    np.testing.assert_array_equal(from_events.t_start_us, t0)
    np.testing.assert_array_equal(from_events.class_id, from_frames.class_id)
    np.testing.assert_allclose(from_events.box, from_frames.box, atol=1e-4)


def test_cli_predict_frames_file(infer_data, tmp_path):
    out = tmp_path / "preds.csv"
    proc = run_cli("predict", infer_data["ckpt"], infer_data["frames"], "--out", out, check=True)
    assert "26 windows predicted; 25 labelled: accuracy" in proc.stderr
    # runtime and precision default to auto, and the choice is printed with its reason
    rt, prec = resolve_inference("auto", "auto", False, cpu_info(), installed("openvino"),
                                 installed("onnxruntime", "onnx"))
    assert (f"evgrasp: runtime {rt.value} ({rt.reason}), precision {prec.value} ({prec.reason})"
            in proc.stderr), proc.stderr
    rows = _rows(out)
    assert list(rows[0]) == ["t_start_us", "t_end_us", "class", "prob", "x_min", "y_min",
                             "x_max", "y_max", "true_class", "iou"]
    with h5py.File(infer_data["frames"]) as f:
        t1, ids = f["t_end_us"][:], f["labels/class_id"][:]
        grasps, offsets = f["labels/grasps"][:], f["labels/grasp_offsets"][:]
    assert [int(r["t_end_us"]) for r in rows] == t1.tolist()
    for i, r in enumerate(rows):
        assert r["class"] in CLASSES and 0 < float(r["prob"]) <= 1
        box = np.array([float(r[k]) for k in ("x_min", "y_min", "x_max", "y_max")])
        assert np.all(box >= 0) and np.all(box[[0, 2]] <= 346) and np.all(box[[1, 3]] <= 260)
        if ids[i] < 0:
            assert r["true_class"] == "" and r["iou"] == ""
        else:
            assert r["true_class"] == CLASSES[ids[i]]
            truth = rect_to_bbox(grasps[offsets[i]:offsets[i + 1]])
            assert float(r["iou"]) == pytest.approx(box_iou(box, truth), abs=1e-5)
    again = run_cli("predict", infer_data["ckpt"], infer_data["frames"], "--out", out)
    assert_clean_error(again, "already exists")


def test_cli_predict_recording_with_labels_beside_it_and_render(infer_data, tmp_path):
    rec = tmp_path / "take.aedat4"
    shutil.copy(infer_data["recording"], rec)
    write_labels_csv(rec, tmp_path / "take.csv")  # found by name, no --labels needed
    video, pngs = tmp_path / "out.mp4", tmp_path / "pngs"
    proc = run_cli("predict", infer_data["ckpt"], rec, "--render", video, check=True)
    rows = list(csv.DictReader(proc.stdout.splitlines()))
    assert len(rows) == 26 and all(r["true_class"] in CLASSES for r in rows)
    cap = cv2.VideoCapture(str(video))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 26
    assert (cap.get(cv2.CAP_PROP_FRAME_WIDTH), cap.get(cv2.CAP_PROP_FPS)) == (692, 200)
    p = Predictor.from_checkpoint(infer_data["ckpt"])
    info, batches = open_input(p, infer_data["frames"])
    with FrameSink(pngs, 200) as sink:
        for batch in batches:
            for i in range(len(batch.preds)):
                sink.write(draw(batch.frames[i], info.sensor_size, batch.preds.class_name(i),
                                batch.preds.prob[i], batch.preds.box[i], "cup",
                                batch.true_boxes[i], 0.5, scale=1))
        assert not pngs.exists()  # appears only when complete
    images = sorted(pngs.glob("frame_*.png"))
    assert len(images) == 26 and cv2.imread(str(images[5])).shape == (260, 346, 3)
    assert not list(tmp_path.glob(".*"))  # no temporary file left behind


def test_sensor_mismatch_is_refused_unless_resize_is_asked(infer_data, tmp_path):
    other = shared_file("dvxplorer_tonic.aedat4")  # 320 x 240, the model saw 346 x 260
    proc = run_cli("predict", infer_data["ckpt"], other)
    assert_clean_error(proc, "sensor 320x240 differs from the 346x260", "--resize-sensor")
    p = Predictor.from_checkpoint(infer_data["ckpt"], resize_sensor=True)
    with pytest.warns(InferenceWarning, match="resized"):
        preds = p.predict_events(read_events(other))
    assert len(preds) == 118
    assert preds.box[:, [0, 2]].max() <= 320 and preds.box[:, [1, 3]].max() <= 240


def test_bad_inputs_are_one_clean_error(infer_data, tmp_path):
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00" * 64)
    assert_clean_error(run_cli("predict", infer_data["ckpt"], junk), "junk.bin")
    p = Predictor.from_checkpoint(infer_data["ckpt"])
    with pytest.raises(EvgraspError, match="no such file"):
        open_input(p, tmp_path / "nope.h5")
    with pytest.raises(EvgraspError, match="channels"):
        p.check_channels(["frequency", "sae"], "x.h5")
    with pytest.raises(EvgraspError, match=r"\(N, 3, H, W\)"):
        p.predict_frames(np.zeros((1, 2, 260, 346), np.uint8))
