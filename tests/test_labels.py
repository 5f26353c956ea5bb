"""The shared labels module: classes.txt and the window -> label rule of REFERENCE section 3."""

from __future__ import annotations

import numpy as np
import pytest

from evgrasp.errors import FormatError
from evgrasp.labels import read_classes_txt, read_labels_csv, rect_to_bbox, write_labels_csv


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
