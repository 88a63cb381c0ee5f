"""The height-map point-cloud encoder: its map by hand, and the properties a Marble proxy relies on."""
from __future__ import annotations

import pytest
import torch

import encoders  # noqa: F401  (registers the encoders)
from encoders.pointcloud_bev import HeightMapPointCloudEncoder
from ppsmm.specs import SpecError


def test_height_map_by_hand():
    enc = HeightMapPointCloudEncoder((4, 3), cells=10, x_range=(0.0, 1.0), y_range=(0.0, 2.0), max_height=0.5)
    points = torch.tensor([[[0.05, 0.1, 0.1],    # cell (0, 0), 0.1 / 0.5 = 0.2
                            [0.05, 0.1, 0.3],    # the same cell, taller: 0.6 wins
                            [0.95, 1.9, 0.9],    # cell (9, 9), clipped to max_height: 1.0
                            [1.50, 0.1, 0.2]]])  # off the mapped table: left out
    grid = enc.height_map(points)
    assert grid.shape == (1, 2, 10, 10)
    expected = torch.zeros(2, 10, 10)
    expected[0, 0, 0], expected[0, 9, 9] = 0.6, 1.0
    expected[1, 0, 0] = expected[1, 9, 9] = 1.0
    assert torch.allclose(grid[0], expected)


def test_a_marble_moved_moves_only_its_part_of_the_map_and_order_does_not_matter():
    enc = HeightMapPointCloudEncoder((64, 3)).eval()
    torch.manual_seed(0)
    cloud = enc.fake_input(1) * torch.tensor([1.0, 1.0, 0.08])
    moved = cloud.clone()
    moved[0, :5, :2] += 0.1  # five points (a marble) 10 cm along x and y
    a, b = enc.height_map(cloud), enc.height_map(moved)
    assert 0 < int((a != b).any(1).sum()) <= 10  # at most the 5 cells left and the 5 entered
    shuffled = cloud[:, torch.randperm(64)]
    assert torch.equal(enc(cloud), enc(shuffled))


@pytest.mark.parametrize("option, value, message", [
    ("cells", 4, "cells must be an integer from 8 to 256, got 4"),
    ("x_range", (0.3, -0.3), r"x_range must be \(low, high\) with low < high, got \(0.3, -0.3\)"),
    ("max_height", 0.0, "max_height must be > 0 metres, got 0.0"),
])
def test_bad_options_name_the_option_expected_and_actual(option, value, message):
    with pytest.raises(SpecError, match=message):
        HeightMapPointCloudEncoder((64, 3), **{option: value})
