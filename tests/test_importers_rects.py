"""Grasp-rectangle annotation files: the three variants and every way a file can be wrong."""

from __future__ import annotations

import numpy as np
import pytest

from evgrasp.errors import FormatError
from evgrasp.importers.rects import box_to_rect, check_inside, parse_grasp_file

R1 = [[10, 20], [50, 20], [50, 40], [10, 40]]
R2 = [[100.5, 80.25], [130, 95], [120, 115], [90.5, 100.25]]


def write(tmp_path, text, name="000001.txt"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_cornell_four_xy_lines_per_rectangle(tmp_path):
    lines = [f"{x} {y}" for x, y in R1 + R2]
    g = parse_grasp_file(write(tmp_path, "\n".join(lines) + "\n"))
    assert g.kind == "cornell" and g.label is None
    np.testing.assert_array_equal(g.rects, np.array([R1, R2], np.float32))
    assert g.lines == [1, 5]


def test_eight_numbers_per_line_with_commas_comments_and_blank_lines(tmp_path):
    text = ("# x1 y1 x2 y2 x3 y3 x4 y4\n"
            + " ".join(str(v) for p in R1 for v in p) + "\n\n"
            + ",".join(str(v) for p in R2 for v in p) + ",\n")
    g = parse_grasp_file(write(tmp_path, "\ufeff" + text))
    assert g.kind == "corners8"
    np.testing.assert_array_equal(g.rects, np.array([R1, R2], np.float32))
    assert g.lines == [2, 4]


def test_label_box_lines_become_four_corner_rectangles(tmp_path):
    g = parse_grasp_file(write(tmp_path, "mug 50 40 10 20\nmug 0 0 5 6\n"))
    assert g.kind == "labelbox" and g.label == "mug"
    np.testing.assert_array_equal(g.rects[0], np.array(R1, np.float32))
    np.testing.assert_array_equal(g.rects[1], [[0, 0], [5, 0], [5, 6], [0, 6]])


def test_box_to_rect_orders_corners_around_the_box():
    np.testing.assert_array_equal(box_to_rect(50, 20, 10, 40), np.array(R1, np.float32))


def test_empty_file_has_no_rectangles(tmp_path):
    g = parse_grasp_file(write(tmp_path, "\n# nothing\n"))
    assert g.kind == "empty" and g.rects.shape == (0, 4, 2)


@pytest.mark.parametrize(("text", "needle"), [
    ("1 2\n3 4 5\n", "line 2: 3 values"),
    ("1 2 3\n", "line 1: 3 values"),
    ("1 2\n3 4\n5 6\n7 8\n9 10\n11 12\n", "line 6: incomplete rectangle (2 of 4"),
    ("1 2\n3 x\n5 6\n7 8\n", "line 2: value 'x' is not a number"),
    ("1 2 3 4 5 6 7 nan\n", "line 1: value 'nan' is not a finite number"),
    ("mug 1 2 3 4\nmug 1 2 3\n", "line 2: 4 values"),
    ("mug 1 2 3 4\n\ncup 1 2 3 4\n", "line 3: label 'cup' differs"),
    ("mug 1 2 1 4\n", "line 1: rectangle has zero area"),
])
def test_malformed_files_name_file_and_line(tmp_path, text, needle):
    path = write(tmp_path, text)
    with pytest.raises(FormatError) as info:
        parse_grasp_file(path)
    assert str(info.value).startswith(str(path)), info.value
    assert needle in str(info.value), info.value


def test_undecodable_file_is_a_format_error(tmp_path):
    path = tmp_path / "bad.txt"
    path.write_bytes(b"\xff\xfe\x00\x81 1 2\n")
    with pytest.raises(FormatError, match="cannot read annotation file"):
        parse_grasp_file(path)


def test_rectangle_centre_must_be_inside_the_frame(tmp_path):
    g = parse_grasp_file(write(tmp_path, "300 10 340 10 340 30 300 30\n"))
    check_inside(g, 346, 260)
    with pytest.raises(FormatError, match=r"line 1: rectangle centre \(320.0, 20.0\) lies outside "
                                          r"the 240 x 180 frame"):
        check_inside(g, 240, 180)
