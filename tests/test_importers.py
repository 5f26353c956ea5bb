"""E-Grasp and Neuro-Grasp importers on small release folders written by the tests themselves."""

from __future__ import annotations

from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
from conftest import assert_clean_error, run_cli

from evgrasp.errors import FormatError
from evgrasp.framesfile import read_meta
from evgrasp.importers import ImportOptions, import_egrasp, import_neurograsp
from evgrasp.labels import rect_to_bbox

RNG = np.random.default_rng(6)


def rotated_rect(cx: float, cy: float, w: float, h: float, deg: float) -> np.ndarray:
    """Corners (4, 2) of a w x h rectangle centred at (cx, cy), turned by deg."""
    a = np.deg2rad(deg)
    u, v = np.array([np.cos(a), np.sin(a)]) * w / 2, np.array([-np.sin(a), np.cos(a)]) * h / 2
    c = np.array([cx, cy])
    return np.round(np.array([c - u - v, c + u - v, c + u + v, c - u + v]), 2).astype(np.float32)


def write_rects(path: Path, rects: list[np.ndarray], style: str, label: str = "x") -> None:
    """An annotation file in one of the three variants."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    for r in rects:
        if style == "cornell":
            lines += [f"{x:g} {y:g}" for x, y in r]
        elif style == "corners8":
            lines.append(" ".join(f"{v:g}" for v in r.reshape(-1)))
        else:  # labelbox: r is axis-aligned here
            lines.append(f"{label} {r[0, 0]:g} {r[0, 1]:g} {r[2, 0]:g} {r[2, 1]:g}")
    path.write_text("\n".join(lines) + "\n")


def write_image(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


def random_image(w: int, h: int, planes: int = 1) -> np.ndarray:
    shape = (h, w) if planes == 1 else (h, w, planes)
    return RNG.integers(0, 256, shape, dtype=np.uint8)


def frame_rects(k: int, style: str, n: int = 1) -> list[np.ndarray]:
    if style == "labelbox":
        return [np.array([[20 + 7 * k + i, 30 + i], [90 + k, 30 + i], [90 + k, 70 + 3 * i],
                          [20 + 7 * k + i, 70 + 3 * i]], np.float32) for i in range(n)]
    return [rotated_rect(100 + 5 * k + 9 * i, 120 - i * 4, 60, 24, 15 * k + 40 * i)
            for i in range(n)]


def make_egrasp(root: Path, objects=("mug", "bottle"), frames=3, channel_dirs=("frequency", "sae", "lif"),
                notes="annotations", style="cornell", size=(346, 260)) -> dict[str, tuple]:
    """E-Grasp layout with channel folders; returns first-image path -> (class, (C,H,W), rects)."""
    expected = {}
    for obj in objects:
        for k in range(frames):
            name = f"{k + 1:06d}"
            planes = [random_image(*size) for _ in channel_dirs]
            for d, img in zip(channel_dirs, planes, strict=True):
                write_image(root / obj / d / f"{name}.png", img)
            rects = frame_rects(k, style)
            write_rects(root / obj / notes / f"{name}.txt", rects, style, label=obj)
            expected[f"{obj}/{channel_dirs[0]}/{name}.png"] = (obj, np.stack(planes), rects, k + 1)
    return expected


def read_out(path: Path) -> dict:
    with h5py.File(path, "r") as f:
        data = {k: f[k][()] for k in ("frames", "t_start_us", "t_end_us", "recording",
                                      "frame_number", "labels/class_id", "labels/bbox",
                                      "labels/grasps", "labels/grasp_offsets")}
        data["source_frame"] = [s.decode() for s in f["source_frame"][()]]
        data["attrs"] = {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                         for k, v in f.attrs.items()}
    return data


def check_frames(data: dict, expected: dict) -> None:
    """Every frame's pixels, class, rectangles and box are those written into the release."""
    classes = data["attrs"]["classes"]
    assert sorted(data["source_frame"]) == sorted(expected)
    offsets = data["labels/grasp_offsets"]
    for i, src in enumerate(data["source_frame"]):
        cls, pixels, rects, _ = expected[src]
        np.testing.assert_array_equal(data["frames"][i], pixels, err_msg=src)
        assert classes[data["labels/class_id"][i]] == cls
        grasps = data["labels/grasps"][offsets[i]:offsets[i + 1]]
        np.testing.assert_allclose(grasps, np.array(rects), atol=1e-4)
        np.testing.assert_allclose(data["labels/bbox"][i], rect_to_bbox(rects[0])[0], atol=1e-4)


def test_egrasp_channel_folders_through_the_cli(tmp_path):
    expected = make_egrasp(tmp_path / "rel")
    out = tmp_path / "egrasp.h5"
    proc = run_cli("import", "egrasp", tmp_path / "rel", out, check=True)
    assert "6 frames (6 labelled, 6 grasp rectangles), 2 classes, 346 x 260" in proc.stdout
    assert proc.stderr == ""  # no progress bar without a terminal
    data = read_out(out)
    assert data["frames"].shape == (6, 3, 260, 346)
    a = data["attrs"]
    assert a["channels"] == ["frequency", "sae", "lif"]
    assert a["classes"] == ["bottle", "mug"]
    assert (a["width"], a["height"]) == (346, 260)
    assert a["source_dataset"] == "egrasp"
    assert a["window_us"] == a["stride_us"] == 20_000
    assert a["sources"] == ["bottle", "mug"]
    check_frames(data, expected)
    np.testing.assert_array_equal(data["recording"], [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(data["frame_number"], [1, 2, 3, 1, 2, 3])
    np.testing.assert_array_equal(data["t_start_us"], [20_000, 40_000, 60_000] * 2)
    np.testing.assert_array_equal(data["t_end_us"] - data["t_start_us"], [20_000] * 6)
    meta = read_meta(out)
    assert meta.n_labelled == 6 and meta.frame_shape == (3, 260, 346)


def test_egrasp_folder_names_any_case_aliases_and_eight_number_lines(tmp_path):
    expected = make_egrasp(tmp_path, objects=("7", "12"), frames=2,
                           channel_dirs=("Freq", "SAE", "Lif"), notes="Labels", style="corners8")
    import_egrasp(tmp_path, tmp_path / "out.h5", ImportOptions(quiet=True))
    data = read_out(tmp_path / "out.h5")
    assert data["attrs"]["channels"] == ["frequency", "sae", "lif"]
    assert data["attrs"]["classes"] == ["7", "12"]  # numeric ids in natural order
    assert data["attrs"]["annotation_formats"] == ["corners8"]
    check_frames(data, expected)


def test_egrasp_channels_option_selects_and_orders_folders(tmp_path):
    expected = make_egrasp(tmp_path, frames=2)
    import_egrasp(tmp_path, tmp_path / "out.h5", ImportOptions(channels=("lif", "frequency")))
    data = read_out(tmp_path / "out.h5")
    assert data["attrs"]["channels"] == ["lif", "frequency"]
    by_src = {s.replace("/lif/", "/frequency/"): i for i, s in enumerate(data["source_frame"])}
    for src, (_, pixels, _, _) in expected.items():
        np.testing.assert_array_equal(data["frames"][by_src[src]], pixels[[2, 0]])


def test_egrasp_custom_channel_folder_and_layout_checks(tmp_path):
    expected = make_egrasp(tmp_path, objects=("mug",), frames=1,
                           channel_dirs=("frequency", "Polarity"))
    import_egrasp(tmp_path, tmp_path / "a.h5", ImportOptions(channels=("FREQ", "polarity")))
    data = read_out(tmp_path / "a.h5")
    assert data["attrs"]["channels"] == ["frequency", "polarity"]
    check_frames(data, expected)
    with pytest.raises(FormatError, match=r"mug: no channel folder for lif \(found frequency"):
        import_egrasp(tmp_path, tmp_path / "b.h5", ImportOptions(channels=("frequency", "lif")))
    write_image(tmp_path / "cup" / "images" / "000001.png", random_image(346, 260))
    write_rects(tmp_path / "cup" / "images" / "000001.txt", frame_rects(0, "cornell"), "cornell")
    with pytest.raises(FormatError, match=r"mug: frames are channel folders frequency, "
                                          r"but those of .*cup are image files"):
        import_egrasp(tmp_path, tmp_path / "c.h5")


def test_egrasp_colour_images_in_sequences_with_label_boxes(tmp_path):
    expected = {}
    for obj in ("cup", "box"):
        for seq in ("seq1", "seq2"):
            for k in range(2):
                bgr = random_image(346, 260, 3)
                rel = f"{obj}/{seq}/images/{k:04d}.png"
                write_image(tmp_path / rel, bgr)
                rects = frame_rects(k, "labelbox", n=2)
                write_rects(tmp_path / obj / seq / "grasps" / f"{k:04d}.txt", rects, "labelbox",
                            label="ignored")
                expected[rel] = (obj, bgr[:, :, ::-1].transpose(2, 0, 1), rects, k)
    import_egrasp(tmp_path, tmp_path / "out.h5",
                  ImportOptions(channels=("frequency", "sae", "lif"), quiet=True))
    data = read_out(tmp_path / "out.h5")
    assert data["attrs"]["channels"] == ["frequency", "sae", "lif"]  # names for R, G, B
    assert data["attrs"]["classes"] == ["box", "cup"]
    assert data["attrs"]["sources"] == ["box/seq1", "box/seq2", "cup/seq1", "cup/seq2"]
    np.testing.assert_array_equal(data["recording"], [0, 0, 1, 1, 2, 2, 3, 3])
    check_frames(data, expected)
    # default names of a colour image's planes; red is the first plane
    import_egrasp(tmp_path, tmp_path / "rgb.h5")
    rgb = read_out(tmp_path / "rgb.h5")
    assert rgb["attrs"]["channels"] == ["red", "green", "blue"]
    # --grayscale: one plane, OpenCV's conversion of the colour image
    import_egrasp(tmp_path, tmp_path / "gray.h5", ImportOptions(grayscale=True))
    gray = read_out(tmp_path / "gray.h5")
    assert gray["attrs"]["channels"] == ["gray"] and gray["frames"].shape == (8, 1, 260, 346)
    src = gray["source_frame"][0]
    want = cv2.cvtColor(cv2.imread(str(tmp_path / src)), cv2.COLOR_BGR2GRAY)
    np.testing.assert_array_equal(gray["frames"][0, 0], want)


def test_egrasp_encoding_first_layout(tmp_path):
    expected = {}
    for obj in ("pen", "cup"):
        for k in range(2):
            planes = [random_image(346, 260) for _ in range(3)]
            for d, img in zip(("frequency", "SAE", "lif"), planes, strict=True):
                write_image(tmp_path / d / obj / f"{k:06d}.png", img)
            rects = frame_rects(k, "cornell", n=2)
            write_rects(tmp_path / "Annotations" / obj / f"{k:06d}.txt", rects, "cornell")
            expected[f"frequency/{obj}/{k:06d}.png"] = (obj, np.stack(planes), rects, k)
    import_egrasp(tmp_path, tmp_path / "out.h5")
    data = read_out(tmp_path / "out.h5")
    assert data["attrs"]["channels"] == ["frequency", "sae", "lif"]
    assert data["attrs"]["classes"] == ["cup", "pen"]
    assert data["attrs"]["sources"] == ["frequency/cup", "frequency/pen"]
    check_frames(data, expected)
    (tmp_path / "lif" / "pen" / "000001.png").unlink()
    with pytest.raises(FormatError, match=r"frequency/pen/000001.png: frame 1 has no image in "
                                          r"channel folder .*lif/pen"):
        import_egrasp(tmp_path, tmp_path / "out2.h5")


def test_egrasp_classes_txt_fixes_the_order_and_must_list_every_class(tmp_path):
    make_egrasp(tmp_path, frames=1)
    (tmp_path / "classes.txt").write_text("spoon\nmug\nbottle\n")
    import_egrasp(tmp_path, tmp_path / "out.h5")
    data = read_out(tmp_path / "out.h5")
    assert data["attrs"]["classes"] == ["spoon", "mug", "bottle"]
    np.testing.assert_array_equal(data["labels/class_id"], [2, 1])  # bottle, mug
    (tmp_path / "classes.txt").write_text("spoon\nmug\n")
    with pytest.raises(FormatError, match=r"bottle.*class 'bottle' is not listed in .*classes.txt"):
        import_egrasp(tmp_path, tmp_path / "out2.h5")
    assert not (tmp_path / "out2.h5").exists()


def make_neurograsp(root: Path, n=4, size=(320, 240), style="cornell", images="Images_dvs_bg",
                    notes="Annotations_dvs", objects=None, channel_dirs=None, grasps=3):
    """Neuro-Grasp layout; returns first-image path -> (class, (C,H,W), rects, number)."""
    expected = {}
    groups = [(o, f"{images}/{o}", f"{notes}/{o}") for o in objects] if objects else [
        (None, images, notes)]
    for obj, img_dir, note_dir in groups:
        for k in range(n):
            name = f"{k:06d}"
            cls = obj or f"{k % 2 * 10 + 3}"
            if channel_dirs:
                planes = [random_image(*size) for _ in channel_dirs]
                for d, img in zip(channel_dirs, planes, strict=True):
                    write_image(root / img_dir / d / f"{name}.png", img)
                rel, pixels = f"{img_dir}/{channel_dirs[0]}/{name}.png", np.stack(planes)
            else:
                img = random_image(*size)
                rel, pixels = f"{img_dir}/{name}.png", img[None]
                write_image(root / rel, img)
            rects = frame_rects(k, style, n=grasps)
            write_rects(root / note_dir / f"{name}.txt", rects, style, label=cls)
            expected[rel] = (cls, pixels, rects, k)
    return expected


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_neurograsp_cornell_several_grasps_classes_from_frame_classes_csv(tmp_path):
    expected = make_neurograsp(tmp_path)
    (tmp_path / "Images_rgb").mkdir()  # RGB images beside: Images_dvs_bg is preferred
    write_image(tmp_path / "Images_rgb" / "000000.png", random_image(32, 24, 3))
    (tmp_path / "frame_classes.csv").write_text("frame,class\n0,3\n000001,13\n2.png,3\n3,13\n")
    out = tmp_path / "ng.h5"
    proc = run_cli("import", "neurograsp", tmp_path, out, "--quiet", check=True)
    assert proc.stdout == "" and proc.stderr == ""
    data = read_out(out)
    a = data["attrs"]
    assert a["source_dataset"] == "neurograsp" and (a["width"], a["height"]) == (320, 240)
    assert a["channels"] == ["gray"] and a["classes"] == ["3", "13"]
    assert "window_us" not in a and "stride_us" not in a
    np.testing.assert_array_equal(data["t_start_us"], [-1] * 4)
    np.testing.assert_array_equal(np.diff(data["labels/grasp_offsets"]), [3] * 4)
    check_frames(data, expected)


def test_neurograsp_label_lines_give_classes_and_window_option(tmp_path):
    expected = make_neurograsp(tmp_path, n=3, style="labelbox", notes="Annotations",
                               size=(346, 260))
    import_neurograsp(tmp_path, tmp_path / "out.h5", ImportOptions(window_us=5000))
    data = read_out(tmp_path / "out.h5")
    assert data["attrs"]["classes"] == ["3", "13"]
    assert data["attrs"]["window_us"] == 5000
    np.testing.assert_array_equal(data["t_start_us"], [0, 5000, 10000])
    np.testing.assert_array_equal(data["t_end_us"], [5000, 10000, 15000])
    check_frames(data, expected)


def test_neurograsp_object_folders_and_channel_folders(tmp_path):
    expected = make_neurograsp(tmp_path, n=2, style="corners8", objects=("pen", "ball"),
                               channel_dirs=("FREQUENCY", "sae", "LIF"), grasps=2)
    import_neurograsp(tmp_path, tmp_path / "out.h5", ImportOptions(size=(320, 240)))
    data = read_out(tmp_path / "out.h5")
    assert data["attrs"]["channels"] == ["frequency", "sae", "lif"]
    assert data["attrs"]["classes"] == ["ball", "pen"]
    assert data["attrs"]["sources"] == ["Images_dvs_bg/ball", "Images_dvs_bg/pen"]
    check_frames(data, expected)


def test_neurograsp_image_and_annotation_folder_options(tmp_path):
    make_neurograsp(tmp_path, n=2, images="events", notes="rects_a", style="labelbox")
    (tmp_path / "rects_b").mkdir()
    import_neurograsp(tmp_path, tmp_path / "out.h5", images="EVENTS", annotations="rects_a")
    assert read_meta(tmp_path / "out.h5").n_labelled == 2
    with pytest.raises(FormatError, match="no Images\\* folder"):
        import_neurograsp(tmp_path, tmp_path / "out2.h5")


def test_unannotated_frames_fail_unless_allowed(tmp_path):
    make_egrasp(tmp_path, objects=("mug",), frames=3)
    (tmp_path / "mug" / "annotations" / "000002.txt").unlink()
    (tmp_path / "mug" / "annotations" / "000003.txt").write_text("\n")
    with pytest.raises(FormatError, match="000002.png: no annotation file for this frame"):
        import_egrasp(tmp_path, tmp_path / "out.h5")
    import_egrasp(tmp_path, tmp_path / "out.h5", ImportOptions(allow_unlabelled=True))
    data = read_out(tmp_path / "out.h5")
    np.testing.assert_array_equal(data["labels/class_id"], [0, -1, -1])
    assert np.isnan(data["labels/bbox"][1:]).all() and not np.isnan(data["labels/bbox"][0]).any()
    np.testing.assert_array_equal(data["labels/grasp_offsets"], [0, 1, 1, 1])


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_existing_output_needs_force(tmp_path):
    make_egrasp(tmp_path / "rel", objects=("mug",), frames=1)
    out = tmp_path / "out.h5"
    out.write_bytes(b"old")
    assert_clean_error(run_cli("import", "egrasp", tmp_path / "rel", out), "already exists")
    assert out.read_bytes() == b"old"
    run_cli("import", "egrasp", tmp_path / "rel", out, "--force", check=True)
    assert read_meta(out).n_frames == 1


def _break(root: Path, case: str) -> str:
    """Spoil one file of a good E-Grasp release; returns the name the error must carry."""
    notes, sae = root / "mug" / "annotations", root / "mug" / "sae"
    if case == "values":
        (notes / "000002.txt").write_text("1 2\n3 4 5\n")
        return "000002.txt: line 2: 3 values"
    if case == "non-numeric":
        (notes / "000002.txt").write_text("1 2 3 4 5 6 7 eight\n")
        return "000002.txt: line 1: value 'eight' is not a number"
    if case == "incomplete":
        (notes / "000001.txt").write_text("1 2\n3 4\n5 6\n")
        return "000001.txt: line 3: incomplete rectangle"
    if case == "unreadable":
        (sae / "000002.png").write_bytes(b"\x89PNG not really")
        return "sae/000002.png: not a readable image"
    if case == "truncated":
        data = (sae / "000003.png").read_bytes()
        (sae / "000003.png").write_bytes(data[:len(data) // 2])
        return "sae/000003.png: not a readable image (libpng error"
    if case == "channel-size":
        write_image(sae / "000003.png", random_image(320, 240))
        return "sae/000003.png: 320 x 240 image; 000003.png of the same frame is 346 x 260"
    if case == "frame-size":
        for d in ("frequency", "sae", "lif"):
            write_image(root / "mug" / d / "000003.png", random_image(320, 240))
        return "lif/000003.png: 3-channel 320 x 240 frame"
    if case == "missing-channel":
        (root / "mug" / "lif" / "000002.png").unlink()
        return "frequency/000002.png: frame 2 has no image in channel folder"
    if case == "no-annotation":
        (notes / "000003.txt").unlink()
        return "frequency/000003.png: no annotation file"
    if case == "orphan-annotation":
        (notes / "000009.txt").write_text("1 2 3 4 5 6 7 8\n")
        return "000009.txt: annotation file has no frame image"
    if case == "outside":
        (notes / "000001.txt").write_text("400 10 440 10 440 30 400 30\n")
        return "000001.txt: line 1: rectangle centre (420.0, 20.0) lies outside the 346 x 260"
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["values", "non-numeric", "incomplete", "unreadable", "truncated",
                                  "channel-size", "frame-size", "missing-channel", "no-annotation",
                                  "orphan-annotation", "outside"])
def test_malformed_release_exit_2_names_the_file_and_leaves_no_output(tmp_path, case):
    rel = tmp_path / "rel"
    make_egrasp(rel, objects=("mug",), frames=3)
    needle = _break(rel, case)
    out = tmp_path / "out" / "frames.h5"
    proc = run_cli("import", "egrasp", rel, out)
    assert_clean_error(proc, needle)
    assert not out.exists()
    assert not out.parent.exists() or not any(out.parent.iterdir())


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_malformed_neurograsp_label_mismatch_through_cli(tmp_path):
    make_neurograsp(tmp_path / "rel", n=2, style="labelbox")
    bad = tmp_path / "rel" / "Annotations_dvs" / "000001.txt"
    bad.write_text("3 10 10 50 50\n4 20 20 60 60\n")
    out = tmp_path / "out.h5"
    assert_clean_error(run_cli("import", "neurograsp", tmp_path / "rel", out),
                       f"{bad}: line 2: label '4' differs")
    assert not out.exists()
    bad.write_text("10 10\n50 10\n50 50\n10 50\n")  # no class anywhere for this frame
    assert_clean_error(run_cli("import", "neurograsp", tmp_path / "rel", out),
                       f"{bad}: no class for this frame")
    bad.write_text("3 10 10 50 50\n")
    assert_clean_error(run_cli("import", "neurograsp", tmp_path / "rel", out, "--size", "346x260"),
                       "320 x 240 frame; --size asks for 346 x 260")


def _stderr_on_a_terminal(*args) -> tuple[int, str]:
    """Run the CLI with stderr on a pseudo-terminal; returns (exit status, what it wrote there)."""
    import fcntl
    import os
    import pty
    import select
    import struct
    import subprocess
    import termios

    from conftest import EVGRASP

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # 100 columns
    chunks = []
    try:
        proc = subprocess.Popen([str(EVGRASP), *map(str, args)], stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=slave)
        os.close(slave)
        while True:  # read until the child's side closes (EIO) or it is gone and drained
            if select.select([master], [], [], 0.5)[0]:
                try:
                    data = os.read(master, 65536)
                except OSError:
                    break
                if not data:
                    break
                chunks.append(data)
            elif proc.poll() is not None:
                break
        proc.wait(timeout=120)
    finally:
        os.close(master)
    return proc.returncode, b"".join(chunks).decode(errors="replace")


@pytest.mark.slow  # CLI subprocesses (--durations: over 1.2 s)
def test_progress_bar_on_a_terminal_only_and_quiet_silences_it(tmp_path):
    make_egrasp(tmp_path / "rel", objects=("mug",), frames=2)
    rc, err = _stderr_on_a_terminal("import", "egrasp", tmp_path / "rel", tmp_path / "a.h5")
    assert rc == 0 and "import egrasp:" in err and "/2 [" in err, err
    rc, err = _stderr_on_a_terminal("import", "egrasp", tmp_path / "rel", tmp_path / "b.h5",
                                    "--quiet")
    assert rc == 0 and err == "", err
