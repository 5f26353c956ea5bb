"""The shared labels module: classes.txt and the window -> label rule of docs/formats.md."""

from __future__ import annotations

import numpy as np
import pytest

from evgrasp.errors import FormatError
from evgrasp.labels import (
    HEADER,
    read_classes_txt,
    read_labels_csv,
    rect_to_bbox,
    write_labels_csv,
)


def test_classes_txt_order_bom_blank_lines_and_repeats(tmp_path):
    path = tmp_path / "classes.txt"
    path.write_bytes("\ufeffcup\n\n  pen \nbox\n".encode())
    assert read_classes_txt(path) == ["cup", "pen", "box"]
    path.write_text("cup\npen\ncup\n")
    with pytest.raises(FormatError, match=r"classes.txt: line 3: class 'cup' listed twice"):
        read_classes_txt(path)


def test_window_takes_latest_labels_within_tolerance(tmp_path):
    rect = np.array([[10, 20], [40, 20], [40, 30], [10, 30]], np.float32)
    path = tmp_path / "rec.csv"
    write_labels_csv(path, [1000, 1000, 5000], ["cup", "cup", "pen"], [rect, rect + 1, rect + 2])
    labels = read_labels_csv(path, sensor_size=(346, 260))
    name, rects = labels.for_window(4999, tolerance_us=20_000)
    assert name == "cup" and len(rects) == 2          # two grasps at t = 1000
    name, rects = labels.for_window(5000, tolerance_us=20_000)
    assert name == "pen" and len(rects) == 1          # at or before the window's end
    assert labels.for_window(999)[0] is None           # nothing before the first label
    assert labels.for_window(25_001, tolerance_us=20_000)[0] is None   # too old
    np.testing.assert_array_equal(rect_to_bbox(rect), [[10, 20, 40, 30]])


GOOD = "5,cup,1,2,3,4,5,6,7,8"


@pytest.mark.parametrize(("bad", "needle"), [
    ("9,cup,1,2,3", "expected 10 fields, found 5"),
    ("9.5,cup,1,2,3,4,5,6,7,8", "t_us '9.5' is not an integer"),
    ("99999999999999999999,cup,1,2,3,4,5,6,7,8", "out of the int64 range"),
    ("9, ,1,2,3,4,5,6,7,8", "empty class name"),
    ("9,cup,1,2,x,4,5,6,7,8", "a corner is not a number"),
    ("9,cup,1,2,,4,5,6,7,8", "a corner is not a number"),
    ("9,cup,1,2,nan,4,5,6,7,8", "a corner is not finite"),
    ("9,cup,1,2,3,4,5,6,7,261", "rectangle outside the 346 x 260 sensor"),
    ("9,cup,-0.5,2,3,4,5,6,7,8", "rectangle outside the 346 x 260 sensor"),
])
@pytest.mark.parametrize("bad_row", [2, 5])
def test_the_first_bad_row_is_named_with_its_problem(tmp_path, bad, needle, bad_row):
    """Whole-column checks find that something is wrong; the message names the first bad row
    (file rows, blank lines counted) even with a second bad row after it."""
    lines = [",".join(HEADER)] + [GOOD] * 6
    lines[bad_row - 1] = bad
    lines[6] = "7,cup,1,2,3,4,5,6,7,x"  # a later bad row must not be the one reported
    lines.insert(1, "")  # a blank line is skipped but still counts as a row
    path = tmp_path / "rec.csv"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match=rf"rec.csv: row {bad_row + 1}: .*{needle}"):
        read_labels_csv(path, sensor_size=(346, 260))


def test_labels_equal_a_row_by_row_reading(tmp_path):
    """The column-wise parse gives what a plain per-row parse gives (sorted stably by time)."""
    rng = np.random.default_rng(3)
    n = 500
    t = rng.integers(0, 50, n) * 1000
    names = [f"c{k}" for k in rng.integers(0, 4, n)]
    corners = rng.uniform(0, 260, (n, 8)).round(2)
    lines = [",".join(HEADER)]
    for i in range(n):
        pad = " " if i % 7 == 0 else ""
        lines.append(",".join([f"{pad}{t[i]}{pad}", f"{pad}{names[i]}",
                               *(f"{pad}{v}" for v in corners[i])]))
    path = tmp_path / "rec.csv"
    path.write_text("\n".join(lines) + "\n\n")
    got = read_labels_csv(path, sensor_size=(346, 260))
    order = sorted(range(n), key=lambda i: t[i])  # Python's sort is stable
    np.testing.assert_array_equal(got.t_us, t[order])
    assert got.class_names == [names[i] for i in order]
    np.testing.assert_array_equal(got.rects, corners[order].reshape(-1, 4, 2).astype(np.float32))
    assert got.rects.dtype == np.float32 and got.t_us.dtype == np.int64
    empty = tmp_path / "empty.csv"
    empty.write_text(",".join(HEADER) + "\n")
    assert len(read_labels_csv(empty, sensor_size=(346, 260))) == 0
