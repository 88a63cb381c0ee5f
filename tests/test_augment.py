"""Student augmentations: deterministic per seed, shapes and dtypes kept, identity at zero magnitude, pluggable."""
from __future__ import annotations

import pytest
import torch

from ppsmm.augment import AUGMENTATIONS, NO_AUGMENTATION, AugmentConfig, augment
from ppsmm.specs import SpecError

ZERO = AugmentConfig(rgb_crop=1.0, rgb_rotate_deg=0.0, rgb_brightness=0.0, rgb_contrast=0.0, rgb_saturation=0.0,
                     pointcloud_jitter=0.0, pointcloud_dropout=0.0, audio_gain_db=0.0, audio_shift=0.0,
                     audio_noise=0.0)


def _batch(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "rgb/front": torch.randint(0, 256, (3, 32, 32, 3), dtype=torch.uint8, generator=g),
        "pointcloud/front": torch.rand(3, 64, 3, generator=g),
        "audio/mics": 0.1 * torch.randn(3, 2, 800, generator=g),
        "state/ee": torch.randn(3, 7, generator=g),
    }


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def test_deterministic_per_seed_and_different_across_seeds():
    obs = _batch()
    a, b = augment(obs, AugmentConfig(), _gen(1)), augment(obs, AugmentConfig(), _gen(1))
    c = augment(obs, AugmentConfig(), _gen(2))
    for key in ("rgb/front", "pointcloud/front", "audio/mics"):
        assert torch.equal(a[key], b[key]), key
        assert not torch.equal(a[key], c[key]), key
        assert not torch.equal(a[key], obs[key]), f"{key} was not augmented"


def test_shapes_and_dtypes_kept_state_untouched():
    obs = _batch()
    out = augment(obs, AugmentConfig(), _gen(0))
    for key, value in obs.items():
        assert out[key].shape == value.shape and out[key].dtype == value.dtype, key
    assert torch.equal(out["state/ee"], obs["state/ee"])


def test_disabled_is_the_identity():
    obs = _batch()
    out = augment(obs, NO_AUGMENTATION, _gen(0))
    assert all(torch.equal(out[k], v) for k, v in obs.items())


def test_zero_magnitudes_are_the_identity():
    obs = _batch()
    out = augment(obs, ZERO, _gen(0))
    # The RGB warp resamples through float: at most one uint8 level of rounding.
    assert (out["rgb/front"].int() - obs["rgb/front"].int()).abs().max() <= 1
    assert torch.equal(out["pointcloud/front"], obs["pointcloud/front"])
    assert torch.allclose(out["audio/mics"], obs["audio/mics"])


def test_pointcloud_dropout_resamples_existing_points():
    obs = _batch()
    cfg = AugmentConfig(pointcloud_jitter=0.0, pointcloud_dropout=0.5)
    out = augment(obs, cfg, _gen(3))["pointcloud/front"]
    for cloud, source in zip(out, obs["pointcloud/front"]):
        # Every output point is one of the cloud's own points, and some slots were refilled (duplicates).
        assert (cloud[:, None] == source[None]).all(-1).any(1).all()
        assert len(torch.unique(cloud, dim=0)) < len(cloud)


def test_audio_shift_is_a_circular_roll_with_common_gain():
    obs = _batch()
    cfg = AugmentConfig(audio_gain_db=6.0, audio_shift=0.25, audio_noise=0.0)
    out = augment(obs, cfg, _gen(4))["audio/mics"]
    for wave, source in zip(out, obs["audio/mics"]):
        ratio = wave.norm(dim=-1) / source.norm(dim=-1)
        assert torch.allclose(ratio[0], ratio[1], rtol=1e-5), "gain must be the same for both mics"
        shifts = [s for s in range(-200, 201) if torch.allclose(torch.roll(source, s, -1) * ratio[0], wave, atol=1e-5)]
        assert shifts, "output is not a circular shift of the input"


def test_plugin_modality_registers_its_own():
    def double(x, config, g):
        return x * config.scale("double", 2.0)

    obs = {"sonar/left": torch.ones(2, 5)}
    with AUGMENTATIONS.temporary("sonar", double):
        out = augment(obs, AugmentConfig(), _gen(0))
    assert torch.equal(out["sonar/left"], 2 * obs["sonar/left"])
    assert "sonar" not in AUGMENTATIONS


def test_plugin_changing_the_shape_is_refused_by_name():
    with AUGMENTATIONS.temporary("sonar", lambda x, c, g: x[:, :2]):
        with pytest.raises(SpecError, match="sonar/left"):
            augment({"sonar/left": torch.ones(2, 5)}, AugmentConfig(), _gen(0))


@pytest.mark.parametrize("key, value", [("rgb_crop", 0.2), ("pointcloud_dropout", 1.0), ("audio_noise", -1.0),
                                        ("rgb_rotate_deg", float("inf"))])
def test_bad_magnitudes_name_the_key(key, value):
    with pytest.raises(SpecError, match=f"augment.{key}"):
        AugmentConfig(**{key: value})


def test_training_losses_augment_the_student_only_when_enabled():
    from ppsmm.data import DemoData
    from ppsmm.methods.shared import flow_matching_loss
    from ppsmm.models.action_expert import ExpertConfig
    from ppsmm.models.flow_policy import ActionNormalizer, FlowPolicy, PolicyConfig
    from ppsmm.specs import ActionSpec, SensorSpec

    import encoders  # noqa: F401

    specs = {"rgb/front": SensorSpec("rgb", (32, 32, 3), "uint8", 15.0), "state/ee": SensorSpec("state", (7,), "float32", 15.0)}
    g = torch.Generator().manual_seed(0)
    n = 20
    obs = {"rgb/front": torch.randint(0, 256, (n, 32, 32, 3), dtype=torch.uint8, generator=g).numpy(),
           "state/ee": torch.randn(n, 7, generator=g).numpy()}
    data = DemoData(obs, torch.randn(n, 4, generator=g).numpy(), (torch.arange(n) // 10).numpy(),
                    (torch.arange(n) % 10).numpy(),
                    {"task": "t", "fps": 15, "sensor_specs": {k: v.to_dict() for k, v in specs.items()},
                     "episodes": [{"success": True, "instruction": "do it"}] * 2})
    torch.manual_seed(0)
    policy = FlowPolicy(specs, ActionSpec(), PolicyConfig(token_dim=32, expert=ExpertConfig(width=32, depth=1)))
    norm = ActionNormalizer(torch.zeros(4), torch.ones(4))
    clean = flow_matching_loss(policy, data, 8, norm)(0, _gen(5))[0]
    off = flow_matching_loss(policy, data, 8, norm, augmentation=NO_AUGMENTATION)(0, _gen(5))[0]
    on = flow_matching_loss(policy, data, 8, norm, augmentation=AugmentConfig())(0, _gen(5))[0]
    assert torch.equal(clean, off)
    assert not torch.equal(clean, on)
