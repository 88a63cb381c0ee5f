"""`lerobot:PATH` bases: a lerobot SmolVLA saved offline with random weights, steered through ppsmm's interface.

The policy is lerobot's own SmolVLA code on a reduced configuration (the 2-layer SmolVLM backbone with a tiny vision
tower and a byte-level tokenizer of `ppsmm make-tiny-vlm`, the `vlm_dir` fixture, since nothing can be downloaded), on
the full model's code path: lerobot's preprocessor, the VLM prefix with its KV cache, the cross-attention action
expert, its postprocessor.
"""
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot", reason="lerobot is not installed")

from ppsmm.bases import make_base  # noqa: E402
from ppsmm.bases.lerobot_vla import (LerobotBase, _check_pi_transformers, _tokenizer, _vlm_folder,  # noqa: E402
                                     affine_action_map, check_loaded, parse_spec)
from ppsmm.specs import ActionSpec, SpecError, check_compatible  # noqa: E402

# STEPS: lerobot's default 10, whose grid 1 + i*dt differs from ppsmm's linspace by rounding only.
ACTION_DIM, STATE_DIM, HORIZON, STEPS = 4, 7, 6, 10
IMAGE_HW = (32, 40)  # not square: lerobot resizes with padding to its 32x32 input
INSTRUCTIONS = ["pick up the red cube", "lift the phone"]
STATS = {"observation.state": {"mean": torch.linspace(-1, 1, STATE_DIM), "std": torch.linspace(0.5, 2, STATE_DIM)},
         "action": {"mean": torch.tensor([0.1, -0.2, 0.3, 1.0]), "std": torch.tensor([0.5, 2.0, 1.5, 0.25])}}


def save_smolvla(out, vlm_dir, max_action_dim: int):
    """lerobot's SmolVLA on a reduced config, saved as lerobot saves a trained policy (model + processors)."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    config = SmolVLAConfig(
        vlm_model_name=str(vlm_dir), chunk_size=HORIZON, n_action_steps=HORIZON, num_steps=STEPS,
        max_state_dim=8, max_action_dim=max_action_dim, resize_imgs_with_padding=(32, 32), num_vlm_layers=2,
        device="cpu",
        input_features={"observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, *IMAGE_HW)),
                        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))})
    torch.manual_seed(0)
    policy = SmolVLAPolicy(config)
    with torch.no_grad():
        # lerobot's own sampler also integrates the padded action dimensions, which a stateless ppsmm velocity query
        # feeds as 0; with their input columns at zero they cannot reach the real ones, so its chunk is comparable.
        policy.model.action_in_proj.weight[:, ACTION_DIM:] = 0
    policy.save_pretrained(out)
    pre, post = make_pre_post_processors(config, dataset_stats=STATS)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


@pytest.fixture(scope="module", params=[ACTION_DIM, 6], ids=["unpadded", "padded"])
def saved(request, tmp_path_factory, vlm_dir):
    return save_smolvla(tmp_path_factory.mktemp(f"smolvla{request.param}"), vlm_dir, request.param)


@pytest.fixture(scope="module")
def base(saved, vlm_dir):
    return make_base(f"lerobot:{saved}?vlm={vlm_dir}")


def observation(batch: int = 2, seed: int = 0) -> dict[str, np.ndarray]:
    g = torch.Generator().manual_seed(seed)
    return {"rgb/front": torch.randint(0, 256, (batch, *IMAGE_HW, 3), dtype=torch.uint8, generator=g).numpy(),
            "state/ee": torch.randn(batch, STATE_DIM, generator=g).numpy()}


def lerobot_chunk(base: LerobotBase, obs, instructions, noise: torch.Tensor) -> torch.Tensor:
    """lerobot's own answer: its preprocessor, `predict_action_chunk` (sample_actions) and postprocessor."""
    from lerobot.policies.factory import make_pre_post_processors
    from transformers import AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(base.policy.config.vlm_model_name)
    pre, post = make_pre_post_processors(base.policy.config, pretrained_path=str(base.folder),
                                         preprocessor_overrides={"tokenizer_processor": {"tokenizer": tokenizer}})
    batch = pre({"observation.images.front": torch.from_numpy(obs["rgb/front"]).permute(0, 3, 1, 2) / 255.0,
                 "observation.state": torch.from_numpy(obs["state/ee"]), "task": list(instructions)})
    padded = torch.nn.functional.pad(noise, (0, base.max_action_dim - ACTION_DIM), value=0.7)
    return post(base.policy.predict_action_chunk(batch, noise=padded))


def test_make_base_reads_the_lerobot_folder(base, saved):
    assert isinstance(base, LerobotBase) and base.kind == "smolvla"
    assert base.action_spec == ActionSpec(dim=ACTION_DIM, horizon=HORIZON, execute_steps=HORIZON)
    assert base.schedule.denoising_steps == STEPS and base.schedule.path == "linear"
    assert {k: (s.shape, s.dtype) for k, s in base.sensor_specs.items()} == {
        "rgb/front": ((*IMAGE_HW, 3), "uint8"), "state/ee": ((STATE_DIM,), "float32")}
    # MEAN_STD un-normalisation is x * std + mean: ppsmm's affine map must be exactly the dataset stats.
    np.testing.assert_allclose(base.action_mean, STATS["action"]["mean"].numpy(), rtol=1e-6)
    np.testing.assert_allclose(base.action_std, STATS["action"]["std"].numpy(), rtol=1e-6)
    assert base.fingerprint() == hashlib.sha256((saved / "model.safetensors").read_bytes()).hexdigest()


def test_weights_that_were_not_loaded_are_an_error(base, saved):
    import copy

    check_loaded("lerobot:x", saved, base.policy)
    other = copy.deepcopy(base.policy)
    with torch.no_grad():
        for p in other.parameters():
            p.add_(1.0)
    with pytest.raises(SpecError, match="of model.safetensors was not loaded into lerobot's smolvla policy"):
        check_loaded("lerobot:x", saved, other)


def test_base_sampler_reproduces_lerobots_own_chunk(base):
    """gamma = 0 (the base alone) through ppsmm's Euler sampler == lerobot's sample_actions, in physical units."""
    obs, noise = observation(), torch.randn(2, HORIZON, ACTION_DIM, generator=torch.Generator().manual_seed(1))
    ours = base.to_physical(base.sample(obs, INSTRUCTIONS, noise))
    theirs = lerobot_chunk(base, obs, INSTRUCTIONS, noise)
    assert ours.shape == theirs.shape == (2, HORIZON, ACTION_DIM)
    assert (ours - theirs).abs().max().item() < 1e-5


def test_velocity_queries_are_independent_and_use_the_instruction(base):
    obs = observation()
    g = torch.Generator().manual_seed(2)
    x, k = torch.randn(2, HORIZON, ACTION_DIM, generator=g), torch.rand(2, generator=g)
    context = base.encode(obs, INSTRUCTIONS)
    first = base.velocity_from(x, k, context)
    base.velocity_from(torch.randn(2, HORIZON, ACTION_DIM, generator=g), torch.tensor([0.9, 0.1]), context)
    assert torch.equal(base.velocity_from(x, k, context), first)  # the prefix cache is not consumed by a query
    other = base.velocity_from(x, k, base.encode(obs, ["push the blue marble", "pick up it"]))
    assert (other - first).abs().max() > 1e-4  # the language input reaches the velocity
    with pytest.raises(SpecError, match=r"x must be \(B=2, 6, 4\)"):
        base.velocity_from(x[:, :, :3], k, context)


def test_a1_check_against_a_proxy(base):
    from ppsmm.methods.shared import build_proxy

    proxy = build_proxy(dict(base.sensor_specs), base)  # raises on any (A1) mismatch
    assert proxy.action_spec == base.action_spec
    wrong = ActionSpec(dim=ACTION_DIM, horizon=HORIZON + 1, execute_steps=HORIZON)
    with pytest.raises(SpecError, match=rf"action horizon: base={HORIZON} vs proxy={HORIZON + 1}"):
        check_compatible("base", base.action_spec, base.schedule, "proxy", wrong, proxy.schedule)


def test_lora_mm_does_not_take_it_for_a_ppsmm_checkpoint(base):
    from ppsmm.methods.lora_mm.method import base_path

    with pytest.raises(SpecError, match="lora-mm: needs the base's weights"):
        base_path(base)


def test_reference_proxy_distils_from_it(base, tmp_path):
    """Stage 1 end to end on 20 in-memory frames: base trajectories by velocity queries, then distillation steps."""
    from ppsmm.data import DemoData
    from ppsmm.methods.pps.stages import base_trajectories, distillation_loss
    from ppsmm.methods.shared import build_proxy
    from ppsmm.models.action_expert import ExpertConfig
    from ppsmm.models.flow_policy import PolicyConfig

    n = 20
    specs = dict(base.sensor_specs)
    data = DemoData(observation(n, seed=3), np.random.default_rng(0).normal(size=(n, ACTION_DIM)).astype(np.float32),
                    np.arange(n) // 10, np.arange(n) % 10,
                    {"task": "t", "fps": 15, "sensor_specs": {k: v.to_dict() for k, v in specs.items()},
                     "episodes": [{"success": True, "instruction": INSTRUCTIONS[0]}] * 2})
    traj = base_trajectories(base, data, tmp_path / "traj.safetensors", batch=10)
    assert traj["x"].shape == (n, STEPS, HORIZON, ACTION_DIM) and torch.isfinite(traj["v"]).all()
    torch.manual_seed(0)
    reference = build_proxy(specs, base, PolicyConfig(token_dim=32, expert=ExpertConfig(width=32, depth=1)))
    loss_fn = distillation_loss(reference, data, traj, batch=8)
    opt = torch.optim.Adam(reference.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in reference.parameters()]
    for step in range(3):
        loss, _ = loss_fn(step, torch.Generator().manual_seed(step))
        opt.zero_grad()
        loss.backward()
        opt.step()
        assert torch.isfinite(loss)
    assert any(not torch.equal(a, b) for a, b in zip(before, reference.parameters()))


# ----- what a user must provide, and the failures when it is missing (no SmolVLA build needed)

def test_spec_options_and_missing_files(tmp_path):
    assert parse_spec("lerobot:ckpt/x?vlm=v&tokenizer=t") == (Path("ckpt/x"), {"vlm": "v", "tokenizer": "t"})
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['tokeniser'\]"):
        parse_spec("lerobot:ckpt?tokeniser=t")
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="lacks model.safetensors, policy_preprocessor.json, "
                                                "policy_postprocessor.json"):
        make_base(f"lerobot:{tmp_path}")
    with pytest.raises(FileNotFoundError, match="no such folder"):
        make_base(f"lerobot:{tmp_path / 'absent'}")


def test_missing_tokenizer_names_the_files(tmp_path):
    steps = [{"registry_name": "tokenizer_processor", "config": {"tokenizer_name": "google/paligemma-3b-pt-224"}}]
    (tmp_path / "policy_preprocessor.json").write_text(json.dumps({"steps": steps}))
    with pytest.raises(FileNotFoundError, match=r"'google/paligemma-3b-pt-224', not available offline; give a local "
                                                r"copy as \?tokenizer=DIR, DIR holding tokenizer_config.json"):
        _tokenizer("lerobot:x", tmp_path, "pi0", {})


def test_missing_smolvlm_names_the_files():
    pytest.importorskip("num2words", reason="SmolVLA's processor needs num2words (lerobot[smolvla])")
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    with pytest.raises(FileNotFoundError, match=r"give a local copy of HuggingFaceTB/SmolVLM2-500M-Video-Instruct "
                                                r"as \?vlm=DIR, DIR holding config.json"):
        _vlm_folder("lerobot:x", SmolVLAConfig(), {})


def test_pi0_without_lerobots_transformers_is_a_one_line_error():
    try:
        from transformers.models.siglip import check  # noqa: F401
        pytest.skip("the patched transformers for pi0 is installed")
    except ImportError:
        pass
    with pytest.raises(ImportError, match="lerobot's pi0 needs the patched transformers .* lacks it"):
        _check_pi_transformers("lerobot:x", "pi0")


def test_action_map_is_read_off_lerobots_unnormalizer():
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.processor import AddBatchDimensionProcessorStep, PolicyProcessorPipeline, UnnormalizerProcessorStep
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action

    def pipeline(*steps):
        return PolicyProcessorPipeline(steps=list(steps), to_transition=policy_action_to_transition,
                                       to_output=transition_to_policy_action)

    features = {"action": PolicyFeature(FeatureType.ACTION, (2,))}
    lo, hi = torch.tensor([-1.0, 2.0]), torch.tensor([3.0, 2.5])
    unnorm = UnnormalizerProcessorStep(features=features, norm_map={FeatureType.ACTION: NormalizationMode.MIN_MAX},
                                       stats={"action": {"min": lo, "max": hi}})
    mean, std = affine_action_map(pipeline(unnorm), 2)
    np.testing.assert_allclose(mean, ((lo + hi) / 2).numpy(), rtol=1e-6)  # [-1, 1] -> [min, max]
    np.testing.assert_allclose(std, ((hi - lo) / 2).numpy(), rtol=1e-6)
    with pytest.raises(SpecError, match="step AddBatchDimensionProcessorStep"):
        affine_action_map(pipeline(unnorm, AddBatchDimensionProcessorStep()), 2)


def test_its_precision_is_the_checkpoints_and_another_is_refused(saved, vlm_dir):
    """SmolVLA computes in float32 whatever --precision says: recorded so (eval JSON, serve-base, its machine), and
    `--precision bf16` is refused by name rather than ignored; auto follows the checkpoint."""
    from types import SimpleNamespace

    from ppsmm.bases.lerobot_vla import computes_in_bf16

    spec = f"lerobot:{saved}?vlm={vlm_dir}"
    with pytest.raises(SpecError, match=r"the checkpoint \(lerobot's config `dtype`.*\) computes in fp32, this "
                                        r"command asks for --precision bf16 \(bf16\); pass --precision fp32"):
        make_base(spec, "bf16")
    base = make_base(spec, "auto")
    assert base.bf16 is False and base.machine()["precision"] == "fp32"
    assert computes_in_bf16(SimpleNamespace(dtype="bfloat16")) and not computes_in_bf16(SimpleNamespace())
