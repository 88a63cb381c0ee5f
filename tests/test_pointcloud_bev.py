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


def _peaks_encoder():
    from encoders.pointcloud_peaks import PeakTokenPointCloudEncoder

    enc = PeakTokenPointCloudEncoder((64, 3), peaks=2, freeze_backbone=True).eval()
    with torch.no_grad():  # marble logits = 10 * channel 0 - 5; cup logits = 10 * channel 1
        enc.detector.weight.zero_(), enc.detector.bias.zero_()
        enc.detector.weight[0, 0], enc.detector.bias[0], enc.detector.weight[1, 1] = 10.0, -5.0, 10.0
    return enc


def test_peak_tokens_sit_on_the_detected_objects_by_hand():
    enc = _peaks_encoder()
    c, side, _ = enc.feature_shape()
    features = torch.zeros(1, c, side, side)
    features[0, 0, 3, 4], features[0, 0, 10, 12] = 1.0, 2.0   # two objects; the second one stronger
    features[0, 0, 10, 13] = 1.0                              # its neighbour: pulls the refined y towards it
    features[0, 1, 7, 7] = 3.0                                # the cup
    cells, refined, score, _, cup = enc.detections(features)
    assert cells.tolist() == [[10 * side + 12, 3 * side + 4]]  # strongest first
    centre = enc.centres.view(side, side, 2)
    assert torch.allclose(refined[0, 1], centre[3, 4], atol=1e-4)  # alone in its window: its own centre
    p = torch.sigmoid(torch.tensor([15.0, 5.0]))
    between = (p[0] * centre[10, 12] + p[1] * centre[10, 13]) / p.sum()
    lo, hi = centre[10, 12, 1], centre[10, 13, 1]
    assert lo < refined[0, 0, 1] < hi and torch.isclose(refined[0, 0, 0], centre[10, 12, 0], atol=1e-3)
    assert torch.isclose(refined[0, 0, 1], between[1], atol=2e-3)  # the other 7 cells of the window weigh ~0.007 each
    assert torch.allclose(score[0], torch.sigmoid(torch.tensor([15.0, 5.0])))
    assert torch.linalg.norm(cup[0] - centre[7, 7]) < 0.02  # the soft arg-max sits near the cup's cell
    tokens = enc(features)
    assert tokens.shape == (1, 3, enc.out_dim)


def test_peak_tokens_follow_their_objects_not_their_order():
    enc = _peaks_encoder()
    c, side, _ = enc.feature_shape()
    a = torch.zeros(1, c, side, side)
    a[0, 0, 3, 4], a[0, 0, 10, 12] = 1.0, 2.0
    b = torch.zeros(1, c, side, side)
    b[0, 0, 3, 4], b[0, 0, 10, 12] = 2.0, 1.0  # the same two objects, the other one stronger now
    ta, tb = enc(a), enc(b)
    assert not torch.allclose(ta[0, 0], tb[0, 0])  # strongest first: the first token moved
    assert torch.allclose(enc.detections(a)[1][0].flip(0), enc.detections(b)[1][0])


def test_another_point_cloud_encoder_under_the_defaults_backbone_names_the_key_and_the_way_out():
    """`--set proxy.encoders.pointcloud=pointcloud` alone keeps the default's `suite-bev` options for the cloud:
    a clear error naming the key, the options and how to clear them, not a traceback from the encoder."""
    import dataclasses

    from ppsmm.methods.context import DEFAULT_PROXY
    from ppsmm.models.flow_policy import FlowPolicy
    from ppsmm.registry import TASKS
    from ppsmm.specs import ActionSpec, SpecError

    cls = TASKS.get("marble")
    specs = dict(cls.specs_for(cls.Config()))
    pointnet = dataclasses.replace(DEFAULT_PROXY, encoders={**DEFAULT_PROXY.encoders, "pointcloud": "pointcloud"})
    with pytest.raises(SpecError, match=r"encoder 'pointcloud' for 'pointcloud/front': PointCloudEncoder: backbone "
                                        r"'suite-bev/front' does not fit .*proxy\.encoder_kwargs\.pointcloud/front=\{\}"):
        FlowPolicy(specs, ActionSpec(), pointnet)
    cleared = dataclasses.replace(pointnet, encoder_kwargs={**DEFAULT_PROXY.encoder_kwargs, "pointcloud/front": {}})
    assert type(FlowPolicy(specs, ActionSpec(), cleared).obs_encoder.encoders["pointcloud/front"]).__name__ == \
        "PointCloudEncoder"
