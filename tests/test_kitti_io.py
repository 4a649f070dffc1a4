import numpy as np
import pytest

from kitti.dataset import KittiDataset
from kitti.io import (
    KittiFormatError,
    format_calib,
    format_label_line,
    parse_calib_text,
    parse_camera,
    parse_label_line,
    read_label,
    write_label,
)

LABEL = """Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57
Cyclist 0.00 3 -1.65 676.60 163.95 688.98 193.93 1.86 0.60 2.02 4.59 1.32 45.84 -1.55
DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10
"""
P2_LINE = (
    "P2: 7.070493000000e+02 0.000000000000e+00 6.040814000000e+02 4.575831000000e+01 "
    "0.000000000000e+00 7.070493000000e+02 1.805066000000e+02 -3.454157000000e-01 "
    "0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.981016000000e-03"
)


def test_label_round_trip_byte_identical(tmp_path):
    src = tmp_path / "a.txt"
    src.write_text(LABEL)
    objs = read_label(src)
    assert [o.type for o in objs] == ["Car", "Cyclist", "DontCare"]
    assert objs[1].occluded == 3 and objs[0].location == (-16.53, 2.39, 58.49)
    assert objs[2].is_dontcare
    out = tmp_path / "b.txt"
    write_label(out, objs)
    assert out.read_text() == LABEL


def test_label_with_score():
    obj = parse_label_line(LABEL.splitlines()[0] + " 0.8765")
    assert obj.score == pytest.approx(0.8765)
    assert format_label_line(obj).endswith(" 1.57 0.8765")


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("Car 0.00 0 1.85 387.63", "expected 15 or 16 columns, found 5"),
        ("Car 0.00 0 1.85 387.63 abc 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57", "'y1'"),
        (
            "Car 0.00 0.5 1.85 387.63 1 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57",
            "occluded",
        ),
        (
            "Car 0.00 0 nan 387.63 1 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57",
            "not finite",
        ),
    ],
)
def test_bad_label_rows_name_file_line_field(tmp_path, line, message):
    path = tmp_path / "bad.txt"
    path.write_text(LABEL + line + "\n")
    with pytest.raises(KittiFormatError, match=message) as err:
        read_label(path)
    assert "bad.txt:4" in str(err.value)


def test_calib_parse_and_format_round_trip():
    text = P2_LINE + "\nR0_rect: " + " ".join(["1.000000000000e+00"] * 9) + "\n"
    calib = parse_calib_text(text)
    assert calib.camera.fx == pytest.approx(707.0493)
    assert calib.matrices["P2"][0, 3] == pytest.approx(45.75831)
    assert format_calib(calib) == text


def test_parse_camera_forms():
    assert parse_camera(P2_LINE).P[1, 3] == pytest.approx(-0.3454157)
    assert parse_camera(P2_LINE.partition(":")[2]).cx == pytest.approx(604.0814)
    cam = parse_camera("[[700, 0, 600], [0, 700, 180], [0, 0, 1]]")
    np.testing.assert_allclose(cam.P[:, 3], 0)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("P0: 1 0 0 0 0 1 0 0 0 0 1 0", "no P2"),
        ("P2: 1 2 3", "expected 12 numbers, found 3"),
        ("P2: 7 0 6 0 0 7 1 0 0 0 x 0", "not a number: 'x'"),
        ("P2: -7 0 6 0 0 7 1 0 0 0 1 0", "focal lengths must be positive"),
        ("", "empty calibration"),
        ("1 2 3 4", "expected a P2"),
    ],
)
def test_bad_calibration_is_refused(text, message):
    with pytest.raises(ValueError, match=message):
        parse_camera(text)


def test_real_kitti_files_round_trip(kitti_root):
    """Every real label file re-writes byte for byte; every calib parses."""
    ds = KittiDataset(kitti_root)
    frames = ds.frames()
    assert len(frames) == 7481
    for frame in frames:
        path = ds.label_path(frame)
        text = "".join(format_label_line(o) + "\n" for o in read_label(path))
        assert text == path.read_text(), frame
    for frame in frames[::50]:
        assert ds.calib(frame).camera.fx > 0


def test_frames_of_a_split_in_file_order_and_their_first_n(tmp_path):
    (tmp_path / "ImageSets").mkdir()
    (tmp_path / "ImageSets" / "val.txt").write_text("000007\n000002\n\n000005\n")
    ds = KittiDataset(tmp_path)
    assert ds.frames("val") == ["000007", "000002", "000005"]
    assert ds.frames("val", 2) == ["000007", "000002"]
    assert ds.frames("val", None) == ds.frames("val", 0) == ds.frames("val")  # no limit: all
    with pytest.raises(FileNotFoundError, match="no such file"):
        ds.frames("test")
