"""Pretrained proxy backbones and the frozen-feature cache: equal to the live encoder, never stale."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import encoders  # noqa: F401  (registers the built-in encoders)
from ppsmm.backbones import backbone_files, backbone_fingerprint, load_backbone, shipped_backbones
from encoders.rgb import RGBEncoder
from ppsmm.data import DemoData
from ppsmm.feature_cache import CACHE_DIR, frozen_features, with_features
from ppsmm.methods.shared import flow_matching_loss
from ppsmm.models.action_expert import ExpertConfig
from ppsmm.models.flow_policy import ActionNormalizer, FlowPolicy, PolicyConfig
from ppsmm.pretrained_backbone import backbone_tensors
from ppsmm.specs import ActionSpec, SensorSpec, SpecError

SPECS = {"rgb/front": SensorSpec("rgb", (32, 32, 3), "uint8", 15.0), "state/ee": SensorSpec("state", (7,), "float32", 15.0)}


def _data(n: int = 20, seed: int = 0) -> DemoData:
    g = torch.Generator().manual_seed(seed)
    obs = {"rgb/front": torch.randint(0, 256, (n, 32, 32, 3), dtype=torch.uint8, generator=g).numpy(),
           "state/ee": torch.randn(n, 7, generator=g).numpy()}
    return DemoData(obs, torch.randn(n, 4, generator=g).numpy(), (torch.arange(n) // 10).numpy(),
                    (torch.arange(n) % 10).numpy(),
                    {"task": "t", "fps": 15, "sensor_specs": {k: v.to_dict() for k, v in SPECS.items()},
                     "episodes": [{"success": True, "instruction": "do it"}] * 2})


def _policy(freeze: bool = True, backbone: str | None = None, seed: int = 0) -> FlowPolicy:
    torch.manual_seed(seed)
    kwargs = {"rgb": {"freeze_backbone": freeze, **({"backbone": backbone} if backbone else {})}}
    return FlowPolicy(SPECS, ActionSpec(), PolicyConfig(token_dim=32, expert=ExpertConfig(width=32, depth=1),
                                                         encoder_kwargs=kwargs))


def test_cached_features_equal_the_live_frozen_encoder(tmp_path):
    data, policy = _data(), _policy()
    data.root = tmp_path
    features = frozen_features(policy, data)
    assert set(features) == {"rgb/front"} and features["rgb/front"].shape == (20, 128, 4, 4)
    idx = np.array([3, 7, 11])
    raw = {k: torch.from_numpy(v[idx]) for k, v in data.obs.items()}
    with torch.no_grad():
        live = policy.condition(raw)
        cached = policy.condition(with_features({"state/ee": raw["state/ee"]}, features, idx))
    torch.testing.assert_close(cached, live, atol=2e-3, rtol=2e-3)  # float16 storage of the maps
    assert len(list((tmp_path / CACHE_DIR).glob("*.safetensors"))) == 1
    # A run that builds the cache trains on exactly what a later run reads back: same values, same memory layout
    # (a channels-last map gave other kernels, so a fresh run and a resumed one differed in the last bits).
    again = frozen_features(policy, data)["rgb/front"]
    assert torch.equal(again, features["rgb/front"]) and features["rgb/front"].is_contiguous()


def test_stale_caches_are_rebuilt_never_reused(tmp_path):
    data = _data()
    data.root = tmp_path
    first = frozen_features(_policy(seed=0), data)["rgb/front"]
    other = frozen_features(_policy(seed=1), data)["rgb/front"]  # another backbone: a new cache, the old removed
    assert not torch.equal(first, other)
    assert len(list((tmp_path / CACHE_DIR).glob("*.safetensors"))) == 1
    changed = _data(seed=5)  # other data in the same folder
    changed.root = tmp_path
    torch.testing.assert_close(frozen_features(_policy(seed=1), changed)["rgb/front"],
                               frozen_features(_policy(seed=1), _data(seed=5))["rgb/front"])
    again = frozen_features(_policy(seed=0), data)["rgb/front"]
    assert torch.equal(again, first)


def test_cached_augmented_views_are_the_frozen_encoder_on_augmented_frames(tmp_path):
    """`augment.cached_views`: V augmented views per frame, the backbone run live on the same augmented images,
    cached apart from the clean maps (which stay), rebuilt when the augmentation changes; one view per sample."""
    from ppsmm.augment import DEFAULT_AUGMENTATION, NO_AUGMENTATION, augment
    from ppsmm.feature_cache import VIEW_SEED, AugmentedViews

    data, policy = _data(), _policy()
    data.root = tmp_path
    clean = frozen_features(policy, data)["rgb/front"]
    views = dataclasses.replace(DEFAULT_AUGMENTATION, cached_views=3)
    held = frozen_features(policy, data, views)["rgb/front"]
    assert isinstance(held, AugmentedViews) and held.features.shape == (3, 20, 128, 4, 4)
    cached = held.features
    encoder = policy.obs_encoder.encoders["rgb/front"]
    seen = augment({"rgb/front": torch.from_numpy(data.obs["rgb/front"])}, views,
                   torch.Generator().manual_seed(VIEW_SEED + 1))["rgb/front"]
    with torch.no_grad():
        live = encoder.backbone_features(seen)
    torch.testing.assert_close(cached[1].float(), live, atol=2e-3, rtol=2e-3)
    assert not torch.allclose(cached[0].float(), clean.float(), atol=1e-2)  # the views are augmented
    assert len(list((tmp_path / CACHE_DIR).glob("*.safetensors"))) == 2  # the clean cache is kept
    assert torch.equal(frozen_features(policy, data, views)["rgb/front"].features, cached)  # read back, not rebuilt
    other = frozen_features(policy, data, dataclasses.replace(views, rgb_rotate_deg=0.0))["rgb/front"].features
    assert not torch.equal(other, cached) and len(list((tmp_path / CACHE_DIR).glob("*.safetensors"))) == 2
    assert frozen_features(policy, data, dataclasses.replace(NO_AUGMENTATION, cached_views=3))["rgb/front"].dim() == 4
    idx = np.array([2, 2, 5, 9])
    picked = with_features({}, {"rgb/front": held}, idx, torch.Generator().manual_seed(0))["rgb/front"]
    assert picked.shape == (4, 128, 4, 4)
    assert all(any(torch.equal(picked[j], cached[v, i].float()) for v in range(3)) for j, i in enumerate(idx))
    with pytest.raises(ValueError, match=r"'rgb/front' holds 3 augmented views .*expected a generator"):
        with_features({}, {"rgb/front": held}, idx)
    with pytest.raises(SpecError, match=r"augment.cached_views: expected an integer >= 0, got -1"):
        dataclasses.replace(views, cached_views=-1)


def test_training_on_cached_views_draws_views_and_leaves_clean_keys_unchanged(tmp_path):
    """A loss on cached views differs from the clean-cache loss at the same seed; cached_views=0 keys nothing."""
    from ppsmm.augment import DEFAULT_AUGMENTATION
    from ppsmm.provenance import config_key

    data, policy = _data(), _policy()
    data.root = tmp_path
    norm = ActionNormalizer(torch.zeros(4), torch.ones(4))
    losses = [flow_matching_loss(policy, data, 8, norm, augmentation=a)(0, torch.Generator().manual_seed(0))[0]
              for a in (DEFAULT_AUGMENTATION, dataclasses.replace(DEFAULT_AUGMENTATION, cached_views=2))]
    assert torch.isfinite(losses[1]) and not torch.equal(losses[0], losses[1])
    assert "cached_views" not in config_key(DEFAULT_AUGMENTATION)  # earlier runs keep their keys
    assert config_key(dataclasses.replace(DEFAULT_AUGMENTATION, cached_views=2))["cached_views"] == 2


def test_a_fine_tuned_encoder_uses_no_cache():
    assert frozen_features(_policy(freeze=False), _data()) == {}


def test_frozen_training_leaves_the_backbone_and_trains_the_rest():
    data, policy = _data(), _policy()
    before = backbone_fingerprint(policy.obs_encoder.encoders["rgb/front"].backbone)
    loss = flow_matching_loss(policy, data, 8, ActionNormalizer(torch.zeros(4), torch.ones(4)))
    value, _ = loss(0, torch.Generator().manual_seed(0))
    value.backward()
    encoder = policy.obs_encoder.encoders["rgb/front"]
    assert all(p.grad is None for p in encoder.backbone.parameters())
    assert encoder.proj.weight.grad is not None and encoder.proj.weight.grad.abs().sum() > 0
    assert backbone_fingerprint(encoder.backbone) == before


def test_export_and_load_round_trip(tmp_path):
    from safetensors.torch import save_file

    policy = _policy(freeze=False, seed=3)
    tensors = backbone_tensors(policy.state_dict())
    assert {k.split(".", 1)[0] for k in tensors} == {"front"}
    single = {k.split(".", 1)[1]: v for k, v in tensors.items()}
    save_file(single, str(tmp_path / "b.safetensors"))
    encoder = RGBEncoder((32, 32, 3), backbone=str(tmp_path / "b.safetensors"))
    assert backbone_fingerprint(encoder.backbone) == backbone_fingerprint(policy.obs_encoder.encoders["rgb/front"].backbone)


@pytest.mark.parametrize("spec", ["nope/front", "suite", "missing.safetensors"])
def test_bad_backbone_names_are_clear_errors(spec):
    with pytest.raises((SpecError, FileNotFoundError), match="backbone"):
        RGBEncoder((32, 32, 3), backbone=spec)


@pytest.mark.skipif(not shipped_backbones(), reason="no backbone shipped")
def test_shipped_backbone_loads_for_each_camera():
    name = shipped_backbones()[0]
    for camera in ("front", "wrist"):
        state = load_backbone(f"{name}/{camera}")
        encoder = RGBEncoder((64, 64, 3), backbone=f"{name}/{camera}")
        torch.testing.assert_close(encoder.backbone.state_dict(), state)
    with pytest.raises(SpecError, match="camera"):
        load_backbone(f"{name}/side")


def test_a_backbone_file_is_keyed_by_its_bytes_and_a_shipped_name_by_its_name(tmp_path):
    from safetensors.torch import save_file

    name = shipped_backbones()[0]
    state = load_backbone(f"{name}/front")
    path = tmp_path / "mine.safetensors"
    save_file(state, str(path))
    kwargs = {"rgb": {"freeze_backbone": True}, "rgb/front": {"backbone": str(path)},
              "rgb/wrist": {"backbone": f"{name}/wrist"}}
    first = backbone_files(kwargs)
    assert list(first) == [str(path)] and len(first[str(path)]) == 64  # the shipped name is not listed
    assert backbone_files(kwargs) == first
    changed = {k: v + 1e-3 if v.is_floating_point() else v for k, v in state.items()}
    save_file(changed, str(path))
    assert backbone_files(kwargs)[str(path)] != first[str(path)]
    assert backbone_files({"rgb/front": {"backbone": f"{name}/front"}}) == {}
    with pytest.raises(FileNotFoundError, match="gone.safetensors"):
        backbone_files({"rgb/front": {"backbone": str(tmp_path / "gone.safetensors")}})


def test_steering_shares_the_frozen_backbone_and_acts_the_same(local):
    from ppsmm.methods.pps.policy import Steered
    from ppsmm.methods.shared import copy_proxy

    specs = dict(local.sensor_specs)
    config = PolicyConfig(token_dim=32, expert=ExpertConfig(width=32, depth=1),
                          encoder_kwargs={"rgb": {"freeze_backbone": True}})
    torch.manual_seed(0)
    task = FlowPolicy(specs, local.action_spec, config, local.schedule)
    reference = copy_proxy(task)
    with torch.no_grad():
        for p in reference.expert.parameters():
            p.add_(0.05 * torch.randn_like(p))
    steered = Steered(local, "pick", task, reference, 0.7, bf16=False)
    assert set(steered._shared) == {k for k in specs if k.startswith("rgb/")}
    g = torch.Generator().manual_seed(1)
    obs = {k: (torch.randint(0, 256, (3, *s.shape), dtype=torch.uint8, generator=g) if s.dtype == "uint8"
               else torch.randn(3, *s.shape, generator=g)).numpy() for k, s in specs.items()}
    noise = torch.randn(3, local.action_spec.horizon, local.action_spec.dim, generator=g)
    shared = steered.act(obs, noise)
    steered._shared = ()
    np.testing.assert_allclose(shared, steered.act(obs, noise), atol=1e-5)
    fine_tuned = copy_proxy(task)
    fine_tuned.obs_encoder.encoders["rgb/front"].backbone[0][0].weight.data.add_(0.1)
    assert "rgb/front" not in Steered(local, "pick", fine_tuned, reference, 0.7, bf16=False)._shared
