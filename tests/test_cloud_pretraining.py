"""The point-cloud backbone: its heat-map target, the encoder's pretrained/frozen per-point MLP, and a tiny
collect -> train -> export -> load round trip through the shipped-backbone loader."""
from __future__ import annotations

import math

import pytest
import torch
from safetensors.torch import save_file

import encoders  # noqa: F401  (registers the encoders)
from encoders.pointcloud import PointCloudEncoder
from ppsmm import cloud_pretraining as cp
from ppsmm.registry import ENCODERS
from ppsmm.specs import SpecError


def test_heat_map_peaks_on_each_marble_and_ignores_padding():
    cells = cp.cell_centres()
    assert cells.shape == (cp.GRID * cp.GRID, 2)
    a, b = cells[17], cells[200]
    marbles = torch.tensor([[[*a, 0.0], [*b, 0.0], [*cells[100], 0.0]]])  # the third is padding
    heat = cp.heat_map(marbles, torch.tensor([[1.0, 1.0, 0.0]]), cells)[0]
    assert heat[17] == pytest.approx(1.0) and heat[200] == pytest.approx(1.0)
    # one cell away along x (3.75 cm): exp(-d^2 / (2 sigma^2)), computed by hand
    dx = float(cells[17 + cp.GRID, 0] - cells[17, 0])
    assert heat[17 + cp.GRID] == pytest.approx(math.exp(-dx ** 2 / (2 * cp.SIGMA ** 2)), rel=1e-5)
    assert heat[100] < 1e-6  # the padded marble lights nothing
    assert torch.equal(heat, cp.heat_map(marbles[:, :2], torch.ones(1, 2), cells)[0])


def _mlp_file(tmp_path, encoder: PointCloudEncoder, scale: float = 2.0):
    path = tmp_path / "cloud.safetensors"
    save_file({k: (v * scale).contiguous() for k, v in encoder.point_mlp.state_dict().items()}, str(path))
    return path


def test_encoder_loads_and_freezes_a_backbone(tmp_path):
    torch.manual_seed(0)
    source = PointCloudEncoder((64, 3))
    path = _mlp_file(tmp_path, source)
    enc = PointCloudEncoder((64, 3), backbone=str(path), freeze_backbone=True)
    for k, v in enc.point_mlp.state_dict().items():
        assert torch.equal(v, source.point_mlp.state_dict()[k] * 2.0), k
    assert not any(p.requires_grad for p in enc.point_mlp.parameters())
    assert all(p.requires_grad for p in enc.proj.parameters())
    x = enc.fake_input(3).requires_grad_(True)
    enc(x).sum().backward()
    assert x.grad is None and all(p.grad is not None for p in enc.proj.parameters())


def test_encoder_backbone_errors_name_the_problem(tmp_path):
    path = _mlp_file(tmp_path, PointCloudEncoder((64, 3)))
    with pytest.raises(ValueError, match=r"does not fit input_shape \(64, 6\)"):
        PointCloudEncoder((64, 6), backbone=str(path))
    with pytest.raises(SpecError, match="expected NAME/CAMERA"):
        PointCloudEncoder((64, 3), backbone="no-such-backbone/front")


@pytest.fixture(scope="module")
def tiny_clouds(tmp_path_factory):
    """A run folder holding the collected clouds of 2 layouts per task (collected once for both encoders)."""
    pytest.importorskip("mujoco")
    run = tmp_path_factory.mktemp("clouds")
    cp.collect(run, 2, 2)
    return run / "data"


@pytest.mark.parametrize("encoder", sorted(cp.BACKBONE_PARTS))
def test_tiny_pretraining_round_trip(tmp_path, monkeypatch, encoder, tiny_clouds):
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "data").symlink_to(tiny_clouds)  # what `collect` wrote is read back, not collected again
    cfg = cp.TrainConfig(steps=3, batch_size=4, warmup=1, checkpoint_every=3, log_every=1)
    summary = cp.pretrain(tmp_path / "run", layouts=2, frames=2, cfg=cfg, encoder=encoder)
    assert summary["frames"] >= 2 * len(cp.CLOUD_TASKS) and summary["held_out_frames"] >= 0
    data = cp.collect(tmp_path / "run", 2, 2)
    assert data.clouds.shape[1:] == (cp.NUM_POINTS, 3) and data.marbles.shape[1:] == (cp.MAX_MARBLES, 3)
    marble_tasks = data.marble_mask.sum(1) > 0
    assert marble_tasks.any() and (~marble_tasks).any()  # the block task has no marbles
    out = tmp_path / "backbones" / "tiny-cloud"
    info = cp.export(tmp_path / "run", out, "tiny-cloud")
    assert info["cameras"] == (["front"] if encoder == "pointcloud" else ["front", "front-detector"])
    assert (out / "MODEL_CARD.md").is_file()
    import ppsmm.backbones
    from safetensors.torch import load_file

    monkeypatch.setattr(ppsmm.backbones, "BACKBONE_DIR", tmp_path / "backbones")
    enc = ENCODERS.get(encoder)((cp.NUM_POINTS, 3), backbone="tiny-cloud/front", freeze_backbone=True)
    part = cp.BACKBONE_PARTS[encoder]

    state = load_file(str(tmp_path / "run" / "model.safetensors"))
    for k, v in getattr(enc, part).state_dict().items():
        assert torch.equal(v, state[f"encoder.{part}.{k}"]), k
    assert not any(p.requires_grad for p in getattr(enc, part).parameters())


@pytest.mark.parametrize("encoder", sorted(cp.BACKBONE_PARTS))
def test_a_frozen_cloud_backbone_takes_its_cached_features_in_place_of_the_cloud(encoder):
    # The feature cache (`ppsmm.feature_cache`) computes a frozen backbone's features once per dataset frame.
    torch.manual_seed(0)
    enc = ENCODERS.get(encoder)((64, 3), freeze_backbone=True).eval()
    cloud = enc.fake_input(3)
    features = enc.backbone_features(cloud)
    assert enc.is_feature_map(features) and not enc.is_feature_map(cloud)
    assert torch.equal(enc(features), enc(cloud))
    assert not ENCODERS.get(encoder)((64, 3)).is_feature_map(features)  # a trained backbone reads clouds only
