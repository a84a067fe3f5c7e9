"""The KITTI devkit's colour maps at known values, against a literal transcription of its loops, and the figure."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from msfnet_caffe.visualize import (
    ERROR_COLOR_BINS,
    FIG4_LABELS,
    as_uint8_image,
    compose_figure,
    disparity_to_color,
    error_to_color,
    figure_panels,
    write_figure,
    write_image,
)

BLACK, BLUE, RED, MAGENTA, GREEN, WHITE = (0, 0, 0), (0, 0, 255), (255, 0, 0), (255, 0, 255), (0, 255, 0), (255,) * 3


def devkit_false_color(d: float, max_val: float) -> tuple[int, int, int]:
    """``DisparityImage::writeFalseColors`` for one pixel, step by step in the devkit's float32 / double types."""
    f32 = np.float32
    table = [[0, 0, 0, 114], [0, 0, 1, 185], [1, 0, 0, 114], [1, 0, 1, 174],
             [0, 1, 0, 114], [0, 1, 1, 185], [1, 1, 0, 114], [1, 1, 1, 0]]
    total = f32(0)
    for row in table:
        total = f32(total + f32(row[3]))
    weights, cumsum = [f32(0)] * 8, [f32(0)] * 8
    for i in range(7):
        weights[i] = f32(total / f32(table[i][3]))
        cumsum[i + 1] = f32(cumsum[i] + f32(f32(table[i][3]) / total))
    val = min(max(f32(f32(d) / f32(max_val)), f32(0)), f32(1))
    i = 0
    while i < 7 and not val < cumsum[i + 1]:
        i += 1
    assert i < 7, "the devkit is undefined at val == 1"
    w = f32(1.0 - float(f32(f32(val - cumsum[i]) * weights[i])))
    return tuple(int((float(f32(w * f32(table[i][c]))) + (1.0 - float(w)) * table[i + 1][c]) * 255.0)
                 for c in range(3))


def test_disparity_colors_at_the_maps_breakpoints():
    values = np.array([[0.0, 114.0, 299.0, 413.0, 587.0, 1000.0, 57.0, 1500.0, math.inf, math.nan, -1.0]])
    colors = disparity_to_color(values, max_disparity=1000)
    assert colors.dtype == np.uint8 and colors.shape == (1, 11, 3)
    expected = [BLACK, BLUE, RED, MAGENTA, GREEN, WHITE, (0, 0, 127), WHITE, WHITE, BLACK, BLACK]
    assert [tuple(c) for c in colors[0]] == expected


def test_disparity_colors_match_the_devkit_bit_for_bit():
    rng = np.random.default_rng(11)
    values = np.concatenate([rng.uniform(-5, 95, 300), np.arange(0, 90, 0.5)]).astype(np.float32)
    colors = disparity_to_color(values.reshape(1, -1), max_disparity=90.0)
    for value, color in zip(values, colors[0]):
        if value < 90:
            assert tuple(color) == devkit_false_color(value, 90.0), value


def test_disparity_color_default_maximum_and_layouts():
    disparity = torch.tensor([[[[0.0, 25.0, 50.0], [math.nan, 10.0, 50.0]]]])  # (1, 1, H, W)
    colors = disparity_to_color(disparity)
    np.testing.assert_array_equal(colors, disparity_to_color(disparity[0, 0].numpy(), max_disparity=50.0))
    assert tuple(colors[0, 2]) == WHITE
    # Below 1 px the devkit scales by 1 (max(maxDisp, 1)).
    assert tuple(disparity_to_color(np.array([[0.114]]))[0, 0]) == BLUE
    with pytest.raises(ValueError, match="max_disparity must be a positive"):
        disparity_to_color(np.zeros((2, 2)), max_disparity=0)
    with pytest.raises(ValueError, match="one disparity map"):
        disparity_to_color(np.zeros((2, 2, 2)))


def single_centre(error: float, gt_value: float = 100.0, occluded: bool = False, log_colors: bool = True):
    gt = np.zeros((5, 5), np.float32)
    gt[2, 2] = gt_value
    noc = np.zeros_like(gt) if occluded else gt
    return error_to_color(gt + error, gt, noc, log_colors=log_colors)


@pytest.mark.parametrize("error, bin_index", [
    (0.0, 0), (0.3, 0), (0.3125, 1), (0.6, 1), (1.25, 3), (2.5, 4), (4.99, 4), (5.0, 5), (9.99, 5), (10.0, 6),
    (30.0, 7), (40.0, 8), (79.0, 8), (80.0, 9), (1000.0, 9), (math.nan, 9), (math.inf, 9),
])
def test_error_colors_by_log_bins(error, bin_index):
    # gt = 100: n = min(e / 3, 20·e / 100) = e / 5; the bins' lower ends are inclusive, n >= 1 is a D1 outlier.
    image = single_centre(error)
    assert image.dtype == np.uint8 and image.shape == (5, 5, 3)
    colour = ERROR_COLOR_BINS[bin_index][2:]
    assert (image[1:4, 1:4] == colour).all()  # the centre paints its 3×3 block
    assert (image[0] == 0).all() and (image[4] == 0).all() and (image[:, 0] == 0).all() and (image[:, 4] == 0).all()


def test_error_colors_three_pixel_rule_for_small_disparities():
    # gt = 10: n = min(e / 3, 2·e) = e / 3 for e > 0, so the 3 px rule decides: e = 3 is n = 1.
    assert tuple(single_centre(3.0, 10.0)[2, 2]) == ERROR_COLOR_BINS[5][2:]
    assert tuple(single_centre(2.99, 10.0)[2, 2]) == ERROR_COLOR_BINS[4][2:]


def test_error_colors_occluded_are_halved_and_the_linear_scheme():
    assert tuple(single_centre(5.0, occluded=True)[2, 2]) == (127, 112, 72)  # trunc((254, 224, 144) / 2)
    assert tuple(single_centre(2.5, log_colors=False)[2, 2]) == (127, 127, 127)
    assert tuple(single_centre(9.0, log_colors=False)[2, 2]) == (255, 255, 255)
    assert tuple(single_centre(2.5, occluded=True, log_colors=False)[2, 2]) == (127, 0, 0)


def test_error_image_overlapping_blocks_take_the_later_centre():
    gt = np.zeros((5, 6), np.float32)
    gt[2, 2] = gt[2, 3] = 100.0
    pred = gt.copy()
    pred[2, 3] += 90.0  # the right centre: n = 18, the last bin
    image = error_to_color(pred, gt)
    first, last = ERROR_COLOR_BINS[0][2:], ERROR_COLOR_BINS[9][2:]
    assert (image[1:4, 1] == first).all()
    assert (image[1:4, 2:5] == last).all()  # columns 2 and 3 are covered by both, the later wins
    border = np.zeros((4, 4), np.float32)
    border[0, 0] = border[3, 1] = 10.0  # border pixels are never centres
    assert not error_to_color(border, border).any()


def test_error_image_bad_shapes():
    with pytest.raises(ValueError, match="disparity and gt differ in shape"):
        error_to_color(np.zeros((3, 4)), np.zeros((3, 5)))
    with pytest.raises(ValueError, match="gt_noc and gt differ in shape"):
        error_to_color(np.zeros((3, 4)), np.zeros((3, 4)), np.zeros((4, 4)))


def test_as_uint8_image_layouts_and_ranges():
    chw = torch.tensor([[[0.0, 1.0]], [[0.5, 0.25]], [[1.0, 0.0]]])  # (3, 1, 2)
    image = as_uint8_image(chw)
    assert image.shape == (1, 2, 3) and image.dtype == np.uint8
    np.testing.assert_array_equal(image[0], [[0, 128, 255], [255, 64, 0]])
    assert as_uint8_image(np.zeros((4, 5), np.uint8)).shape == (4, 5, 1)
    with pytest.raises(ValueError, match=r"in \[0, 1\] .*got values in \[255, 255\]"):
        as_uint8_image(np.full((2, 2), 255.0, np.float32))
    with pytest.raises(ValueError, match="NaN"):
        as_uint8_image(np.full((2, 2), math.nan))
    with pytest.raises(TypeError, match="dtype uint16"):
        as_uint8_image(np.zeros((2, 2), np.uint16))
    with pytest.raises(ValueError, match="grey or 3-channel"):
        as_uint8_image(np.zeros((2, 2, 4), np.uint8))


def test_figure_panels_compose_and_write(tmp_path):
    rng = np.random.default_rng(5)
    left = rng.integers(0, 256, (12, 20, 3), dtype=np.uint8)
    gt = rng.uniform(1, 30, (12, 20)).astype(np.float32)
    panels = figure_panels(left, gt + 1.0, gt)
    assert len(panels) == 3 and all(p.shape == (12, 20, 3) and p.dtype == np.uint8 for p in panels)
    np.testing.assert_array_equal(panels[1], disparity_to_color(gt + 1.0, float(gt.max())))
    assert len(figure_panels(left, gt)) == 2
    figure = compose_figure([panels, panels[:2]], labels=FIG4_LABELS, gap=3)
    header = figure.shape[0] - 2 * 12 - 2 * 3
    assert header > 0 and figure.shape[1] == 3 * 20 + 2 * 3
    np.testing.assert_array_equal(figure[header + 3:header + 15, 23:43], panels[1])
    assert (figure[-12:, 46:] == 255).all()  # the shorter row is padded white
    assert (figure[:header] < 255).any()  # the labels are drawn
    path = tmp_path / "fig4.png"
    write_figure(path, [panels])
    read = cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1]
    np.testing.assert_array_equal(read[-12:], compose_figure([panels], labels=FIG4_LABELS)[-12:])
    assert [p.name for p in tmp_path.iterdir()] == ["fig4.png"]  # no temporary file left


def test_figure_errors(tmp_path):
    with pytest.raises(ValueError, match="row 0 mixes panel heights"):
        compose_figure([[np.zeros((4, 4, 3), np.uint8), np.zeros((5, 4, 3), np.uint8)]])
    with pytest.raises(ValueError, match="left image"):
        figure_panels(np.zeros((4, 4), np.uint8), np.zeros((4, 5)))
    with pytest.raises(ValueError, match="cannot write this format|failed to encode"):
        write_image(tmp_path / "figure.unknown", np.zeros((2, 2, 3), np.uint8))
    with pytest.raises(ValueError, match="expected a uint8"):
        write_image(tmp_path / "figure.png", np.zeros((2, 2, 3)))
    assert not list(tmp_path.iterdir())
