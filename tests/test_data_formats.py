"""File formats: PFM (both headers, both byte orders, row order), KITTI disparity PNG, label PNGs, images (PNG,
JPEG, grey, BGR order), list files; every bad input is a DataError naming the file."""
from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from msfnet_caffe.data.formats import (
    DataError,
    read_image,
    read_kitti_disparity,
    read_label_png,
    read_list_file,
    read_pfm,
    write_image,
    write_kitti_disparity,
    write_label_png,
    write_list_file,
    write_pfm,
)


def raw_pfm(path, magic, width, height, scale, data: bytes):
    path.write_bytes(f"{magic}\n{width} {height}\n{scale}\n".encode() + data)
    return path


def test_pfm_roundtrip_one_and_three_channels(tmp_path):
    rng = np.random.default_rng(0)
    grey = rng.normal(size=(5, 7)).astype(np.float32)
    colour = rng.normal(size=(4, 6, 3)).astype(np.float32)
    write_pfm(tmp_path / "g.pfm", grey)
    write_pfm(tmp_path / "c.pfm", colour)
    write_pfm(tmp_path / "g1.pfm", grey[:, :, None])
    assert (tmp_path / "g.pfm").read_bytes().startswith(b"Pf\n7 5\n-1.0\n")
    assert (tmp_path / "c.pfm").read_bytes().startswith(b"PF\n6 4\n-1.0\n")
    np.testing.assert_array_equal(read_pfm(tmp_path / "g.pfm"), grey)
    np.testing.assert_array_equal(read_pfm(tmp_path / "g1.pfm"), grey)
    back = read_pfm(tmp_path / "c.pfm")
    assert back.dtype == np.float32 and back.shape == (4, 6, 3) and back.flags.c_contiguous
    np.testing.assert_array_equal(back, colour)
    assert not any(name.endswith(".tmp") for name in os.listdir(tmp_path))  # atomic: no temporary left


def test_pfm_rows_bottom_to_top_and_scale_sign_is_byte_order(tmp_path):
    rows = np.array([[1, 2, 3], [4, 5, 6]], dtype=np.float32)  # top row first
    stored = rows[::-1]  # PFM stores the bottom row first
    little = raw_pfm(tmp_path / "le.pfm", "Pf", 3, 2, "-1.0", stored.astype("<f4").tobytes())
    big = raw_pfm(tmp_path / "be.pfm", "Pf", 3, 2, "1.0", stored.astype(">f4").tobytes())
    scaled = raw_pfm(tmp_path / "s.pfm", "Pf", 3, 2, "-0.5", stored.astype("<f4").tobytes())  # magnitude unused
    for path in (little, big, scaled):
        np.testing.assert_array_equal(read_pfm(path), rows)
    # Whitespace between the header tokens may be any (one line for the size, or several).
    tolerant = tmp_path / "w.pfm"
    tolerant.write_bytes(b"Pf 3\n2 -1\n" + stored.astype("<f4").tobytes())
    np.testing.assert_array_equal(read_pfm(tolerant), rows)


@pytest.mark.parametrize("header, payload, message", [
    (b"P6\n3 2\n255\n", 24, "not a PFM file: starts with b'P6'"),
    (b"Pf\n3\n-1.0\n", 24, "malformed PFM header"),
    (b"Pf\n0 2\n-1.0\n", 0, "PFM size 0x2 is empty"),
    (b"Pf\n3 2\n0\n", 24, "gives no byte order"),
    (b"Pf\n3 2\nabc\n", 24, "PFM scale 'abc' is not a number"),
    (b"Pf\n3 2\n-1.0\n", 23, "truncated: 23 bytes of pixel data for 3x2x1 float32 \\(24 bytes\\)"),
    (b"PF\n3 2\n-1.0\n", 24, "truncated: 24 bytes of pixel data for 3x2x3"),
    (b"Pf\n3 2\n-1.0\n", 28, "has trailing bytes: 28 bytes"),
])
def test_pfm_bad_headers_and_sizes(tmp_path, header, payload, message):
    path = tmp_path / "bad.pfm"
    path.write_bytes(header + bytes(payload))
    with pytest.raises(DataError, match=message) as info:
        read_pfm(path)
    assert str(info.value).startswith(f"{path}: ") and info.value.path == str(path)


def test_missing_empty_and_directory(tmp_path):
    with pytest.raises(DataError, match="no such file") as info:
        read_pfm(tmp_path / "none.pfm")
    assert str(info.value).startswith(str(tmp_path / "none.pfm"))
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(DataError, match="empty.png: is empty"):
        read_image(tmp_path / "empty.png")
    with pytest.raises(DataError, match="is a directory"):
        read_image(tmp_path)


def test_images_colour_grey_jpeg_bgr(tmp_path):
    rng = np.random.default_rng(1)
    colour = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    colour[0, 0] = (255, 0, 0)  # blue in BGR
    write_image(tmp_path / "c.png", colour)
    back = read_image(tmp_path / "c.png")
    assert back.dtype == np.float32 and back.shape == (6, 8, 3)
    np.testing.assert_array_equal(back, colour.astype(np.float32))
    assert tuple(back[0, 0]) == (255, 0, 0)  # BGR order, as OpenCV and Caffe
    grey = rng.integers(0, 256, (5, 4), dtype=np.uint8)
    write_image(tmp_path / "g.png", grey)
    np.testing.assert_array_equal(read_image(tmp_path / "g.png"), np.repeat(grey[:, :, None], 3, 2))
    smooth = np.full((16, 16, 3), 100, dtype=np.uint8)
    write_image(tmp_path / "s.jpg", smooth)
    jpeg = read_image(tmp_path / "s.jpg")
    assert jpeg.shape == (16, 16, 3) and np.abs(jpeg - 100).max() <= 2
    with pytest.raises(ValueError, match="suffix"):
        write_image(tmp_path / "x.bmp", smooth)


def test_truncated_and_corrupt_images(tmp_path):
    image = np.random.default_rng(2).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    write_image(tmp_path / "a.png", image)
    write_image(tmp_path / "a.jpg", image)
    png, jpg = (tmp_path / "a.png").read_bytes(), (tmp_path / "a.jpg").read_bytes()
    (tmp_path / "t.png").write_bytes(png[: len(png) // 2])
    (tmp_path / "t.jpg").write_bytes(jpg[: len(jpg) // 2])
    (tmp_path / "padded.jpg").write_bytes(jpg + b"\x00" * 7)  # zero padding after the end marker is fine
    (tmp_path / "junk.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" + png[-12:])
    (tmp_path / "text.png").write_bytes(b"hello")
    with pytest.raises(DataError, match="t.png: truncated PNG"):
        read_image(tmp_path / "t.png")
    with pytest.raises(DataError, match="t.jpg: truncated JPEG"):
        read_image(tmp_path / "t.jpg")
    assert read_image(tmp_path / "padded.jpg").shape == (32, 32, 3)
    for name in ("junk.png", "text.png"):
        with pytest.raises(DataError, match=f"{name}: cannot be decoded"):
            read_image(tmp_path / name)


def test_kitti_disparity_png(tmp_path):
    disparity = np.array([[0.0, 1 / 256, 10.5], [np.nan, 255.99609375, 3.25]], dtype=np.float32)
    write_kitti_disparity(tmp_path / "d.png", disparity)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(raw, [[0, 1, 2688], [0, 65535, 832]])
    back = read_kitti_disparity(tmp_path / "d.png")
    expected = disparity.copy()
    expected[0, 0] = np.nan  # 0 means no ground truth
    np.testing.assert_array_equal(back, expected)
    cv2.imwrite(str(tmp_path / "u8.png"), np.zeros((2, 2), np.uint8))
    with pytest.raises(DataError, match="u8.png: a KITTI disparity map is a 1-channel uint16 PNG, this one is "
                                        "1-channel uint8"):
        read_kitti_disparity(tmp_path / "u8.png")


def test_label_png(tmp_path):
    labels = np.arange(12, dtype=np.uint8).reshape(3, 4)
    write_label_png(tmp_path / "l.png", labels)
    np.testing.assert_array_equal(read_label_png(tmp_path / "l.png"), labels)
    cv2.imwrite(str(tmp_path / "rgb.png"), np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(DataError, match="rgb.png: a label map is a 1-channel 8- or 16-bit PNG, this one is "
                                        "3-channel"):
        read_label_png(tmp_path / "rgb.png")


def test_list_files(tmp_path):
    write_list_file(tmp_path / "l.txt", ["a/1", "b/2"], header=["made by a test", ""])
    assert (tmp_path / "l.txt").read_text() == "# made by a test\n#\na/1\nb/2\n"
    (tmp_path / "m.txt").write_text("# comment\n\n  x/1  \n#y\nz/2\n")
    assert read_list_file(tmp_path / "m.txt") == [("x/1", 3), ("z/2", 5)]
    (tmp_path / "bin.txt").write_bytes(b"\xff\xfe")
    with pytest.raises(DataError, match="bin.txt: is not UTF-8"):
        read_list_file(tmp_path / "bin.txt")
