"""``evgrasp show``: frames as PNG images or a video, labels drawn."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import assert_clean_error, run_cli

from evgrasp.encode.show import BOX_COLOUR, HEADER_PX, JAW_COLOUR, OPENING_COLOUR, render_frame
from evgrasp.framesfile import FramesWriter

RECT = np.array([[100, 50], [140, 50], [140, 80], [100, 80]], np.float32)


@pytest.fixture
def frames_file(tmp_path):
    """Ten 2-channel frames of a 346 x 260 sensor; frames 3 and 4 labelled."""
    path = tmp_path / "f.h5"
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 60, (10, 2, 260, 346)).astype(np.uint8)
    frames[:, 0, 0, 0] = np.arange(10) * 20  # tells the frames apart
    ts = np.arange(10, dtype=np.int64) * 20_000
    names = [None] * 10
    names[3] = names[4] = "mug"
    grasps = [np.zeros((0, 4, 2), np.float32)] * 10
    grasps[3] = RECT[None]
    grasps[4] = np.stack([RECT, RECT + 30])
    with FramesWriter(path, ["frequency", "sae"], (346, 260), attrs={"stride_us": 20_000}) as w:
        w.append(frames, ts, ts + 20_000, names, grasps)
    return path, frames


def test_png_range_and_every(tmp_path, frames_file):
    path, frames = frames_file
    out = tmp_path / "png"
    proc = run_cli("show", path, out, "--start", "2", "--stop", "9", "--every", "3")
    assert proc.returncode == 0, proc.stderr
    files = sorted(p.name for p in out.iterdir())
    assert files == ["frame_000002.png", "frame_000005.png", "frame_000008.png"]
    img = cv2.imread(str(out / "frame_000005.png"))
    assert img.shape == (HEADER_PX + 260, 2 * 346 + 1, 3)
    panel = img[HEADER_PX + 20:, :346, 0]  # below the channel name, left panel, unlabelled frame
    np.testing.assert_array_equal(panel, frames[5, 0, 20:])
    np.testing.assert_array_equal(img[HEADER_PX + 20:, 347:, 1], frames[5, 1, 20:])


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_labels_are_drawn(tmp_path, frames_file):
    path, _ = frames_file
    out = tmp_path / "png"
    run_cli("show", path, out, "--start", "3", "--stop", "4", "--scale", "2", check=True)
    img = cv2.imread(str(out / "frame_000003.png"))
    top = 2 * HEADER_PX
    assert tuple(img[top + 2 * 50, 2 * 120]) == OPENING_COLOUR  # the edge p1->p2 of the grasp
    assert tuple(img[top + 2 * 65, 2 * 100]) == JAW_COLOUR  # the edge p4->p1
    assert tuple(img[top + 2 * 80, 2 * 346 + 2 + 2 * 120]) == OPENING_COLOUR  # right panel, p3->p4
    img = cv2.imread(str(out / "frame_000003.png"))
    run_cli("show", path, tmp_path / "p4", "--start", "4", "--stop", "5", check=True)
    img = cv2.imread(str(tmp_path / "p4" / "frame_000004.png"))
    # two grasps: the box is the first one's, drawn under the rectangles; the second is at +30
    assert tuple(img[HEADER_PX + 80 + 30, 120 + 30]) == OPENING_COLOUR
    assert tuple(img[HEADER_PX + 80 + 30, 100 + 30]) == JAW_COLOUR
    assert tuple(img[HEADER_PX + 95, 160]) != BOX_COLOUR  # no box around the second grasp


def test_render_frame_without_labels_is_the_channels():
    frame = (np.arange(2 * 30 * 40) % 251).astype(np.uint8).reshape(2, 30, 40)
    img = render_frame(frame, ["a", "b"])
    assert img.shape == (HEADER_PX + 30, 81, 3)
    np.testing.assert_array_equal(img[HEADER_PX + 15:, 41:, 2], frame[1, 15:])  # below the name
    assert (img[HEADER_PX:, 40] == 64).all()  # the separator


def test_video(tmp_path, frames_file):
    path, _ = frames_file
    out = tmp_path / "v.mp4"
    proc = run_cli("show", path, out, "--quiet")
    assert proc.returncode == 0 and proc.stdout == "", proc.stderr
    cap = cv2.VideoCapture(str(out))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 10
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(50)
    assert not list(tmp_path.glob(".v.mp4*"))


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_bad_input(tmp_path, frames_file):
    path, _ = frames_file
    out = tmp_path / "png"
    assert_clean_error(run_cli("show", path, out, "--start", "20"), "no frame selected")
    assert_clean_error(run_cli("show", path, out, "--every", "0"), "--every")
    assert_clean_error(run_cli("show", tmp_path / "nope.h5", out), "nope.h5")
    (tmp_path / "x.h5").write_bytes(b"not hdf5")
    assert_clean_error(run_cli("show", tmp_path / "x.h5", out), "x.h5")
    assert not out.exists()
    out.mkdir()
    assert_clean_error(run_cli("show", path, out), "already exists")
    run_cli("show", path, out, "--force", "--stop", "1", check=True)
    assert [p.name for p in out.iterdir()] == ["frame_000000.png"]
