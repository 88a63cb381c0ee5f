"""The Residual, LoRA-MM and DSRL baselines: each trains a few steps on tiny data and acts; their invariants."""
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ppsmm.bases import LocalBase
from ppsmm.data import load_dataset
from ppsmm.methods.common import RunContext
from ppsmm.methods.dsrl.data import load_transitions
from ppsmm.methods.dsrl.method import DSRL, DSRLConfig, NoiseSteered, load_agent
from ppsmm.methods.dsrl.train import DivergenceMonitor, RLConfig
from ppsmm.methods.lora_mm.lora import frozen_state, is_adapter
from ppsmm.methods.lora_mm.method import LoRAMM, LoRATuned, load_lora_mm
from ppsmm.methods.residual.method import Residual
from ppsmm.methods.residual.policy import ResidualOnBase
from ppsmm.methods.shared import build_proxy
from ppsmm.policies import BaseAlone
from ppsmm.training import TrainConfig

TINY = TrainConfig(steps=2, batch_size=4, warmup=1, checkpoint_every=1)


@pytest.fixture(scope="module")
def tiny(tiny_base, phone_demos):
    return tiny_base, load_dataset(phone_demos)


def context(tiny, run_dir: Path, train: TrainConfig = TINY) -> RunContext:
    base_dir, data = tiny
    return RunContext(task="phone", data=data, base=LocalBase(base_dir), run_dir=run_dir, train=train)


def first_frames(ctx: RunContext, n: int = 3) -> dict:
    return ctx.data.observation(np.arange(n))


def check_chunk(a: np.ndarray, batch: int = 3) -> None:
    assert a.shape == (batch, 15, 4) and a.dtype == np.float32 and np.isfinite(a).all()


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_residual_trains_and_acts(tiny, tmp_path):
    ctx = context(tiny, tmp_path / "run")
    Residual().train(ctx)
    policy = Residual().load(ctx.run_dir, ctx.base, ctx.data.instruction)
    check_chunk(policy.act(first_frames(ctx), torch.randn(3, 15, 4)))
    assert (ctx.run_dir / "base_chunks.safetensors").exists()


def test_residual_zero_correction_reproduces_base(tiny, tmp_path):
    ctx = context(tiny, tmp_path / "run")
    model = Residual().build(ctx)
    noise, obs = torch.randn(3, 15, 4, generator=torch.Generator().manual_seed(1)), first_frames(ctx)
    corrected = ResidualOnBase(ctx.base, ctx.data.instruction, model).act(obs, noise)
    base = BaseAlone(ctx.base, ctx.data.instruction).act(obs, noise)
    assert not np.array_equal(corrected, base)  # a random correction moves the chunk ...
    with torch.no_grad():
        model.proxy.expert.action_out.weight.zero_()
        model.proxy.expert.action_out.bias.zero_()
    assert np.array_equal(ResidualOnBase(ctx.base, ctx.data.instruction, model).act(obs, noise), base)  # ... zero doesn't


def test_lora_mm_budget_frozen_base_and_saved_adapters_only(tiny, tmp_path):
    ctx = context(tiny, tmp_path / "run")
    weights = ctx.base.path / "model.safetensors"
    disk_before = sha(weights)
    memory_before = {k: v.clone() for k, v in ctx.base.policy.state_dict().items()}
    LoRAMM().train(ctx)
    assert sha(weights) == disk_before
    assert all(torch.equal(memory_before[k], v) for k, v in ctx.base.policy.state_dict().items())
    policy, cfg = load_lora_mm(ctx.run_dir / "lora_mm" / "model")
    budget = build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy).trainable_parameters()
    counts = policy.trainable_counts()
    assert cfg["proxy_budget"] == budget and abs(counts["total"] - budget) <= 0.1 * budget
    assert counts["adapters"] > 0 and counts["new_encoder"] > 0
    trainable = [n for n, p in policy.named_parameters() if p.requires_grad]
    assert all(is_adapter(n) or n.startswith("new_encoder.") for n in trainable)
    assert any(is_adapter(n) and "self_attn" in n for n in trainable)  # the attention is adapted too
    frozen = frozen_state(policy.base)  # the adapted copy's frozen tensors, under the checkpoint's names
    assert set(frozen) == set(memory_before)
    assert all(torch.equal(frozen[k].float(), memory_before[k].float()) for k in frozen)
    saved = policy.state_dict()
    assert saved and all(is_adapter(n) or n.startswith("new_encoder.") for n in saved)
    assert any(float(t.abs().sum()) > 0 for n, t in saved.items() if "lora_B" in n)  # training moved the adapters
    chunk = LoRAMM().load(ctx.run_dir, ctx.base, ctx.data.instruction).act(first_frames(ctx), torch.randn(3, 15, 4))
    check_chunk(chunk)


def test_lora_tuned_base_has_no_new_encoder_and_matches_the_budget(tiny, tmp_path):
    ctx = context(tiny, tmp_path / "run")
    LoRATuned().train(ctx)
    policy, cfg = load_lora_mm(ctx.run_dir / "lora_mm" / "model")
    budget = build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy).trainable_parameters()
    assert policy.new_encoder is None and cfg["new_specs"] == {}
    assert policy.trainable_counts()["new_encoder"] == 0 and abs(policy.trainable_counts()["total"] - budget) <= 0.1 * budget
    assert sorted(policy.obs_keys) == sorted(ctx.base.sensor_specs)
    check_chunk(LoRATuned().load(ctx.run_dir, ctx.base, ctx.data.instruction).act(first_frames(ctx),
                                                                                        torch.randn(3, 15, 4)))


def test_lora_mm_gradients_reach_every_adapter(tiny, tmp_path):
    ctx = context(tiny, tmp_path / "run")
    policy = LoRAMM().builder(ctx)(rank=2)
    for n, p in policy.named_parameters():
        if "lora_B" in n:
            torch.nn.init.normal_(p, std=0.01)  # B = 0 at init would block the gradient into A
    obs = {k: torch.from_numpy(v) for k, v in first_frames(ctx, 2).items()}
    cond = policy.condition(obs, [ctx.data.instruction] * 2)
    policy.velocity(torch.randn(2, 15, 4), torch.rand(2), cond).pow(2).mean().backward()
    silent = [n for n, p in policy.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.any())]
    assert not silent


def test_peft_attention_wrappers_are_not_usable_here():
    """Why the attention gets our own parametrization (ppsmm/methods/lora_mm/lora.py): peft's MultiheadAttention LoRA
    drifts the frozen in-projection; a peft LoRA on out_proj alone is bypassed by F.multi_head_attention_forward."""
    from peft import LoraConfig, inject_adapter_in_model

    def layer():
        return torch.nn.TransformerEncoder(torch.nn.TransformerEncoderLayer(16, 2, 32, 0.0, batch_first=True),
                                           1, enable_nested_tensor=False)

    torch.manual_seed(0)
    m = inject_adapter_in_model(LoraConfig(r=2, lora_alpha=2, target_modules=["self_attn"]), layer())
    before = {k: v.clone() for k, v in m.state_dict().items() if "lora" not in k}
    for n, p in m.named_parameters():
        if "lora_B" in n:
            torch.nn.init.normal_(p, std=0.1)
    opt = torch.optim.SGD([p for p in m.parameters() if p.requires_grad], lr=0.1)
    for _ in range(3):
        opt.zero_grad()
        m(torch.randn(2, 5, 16)).pow(2).mean().backward()
        opt.step()
    assert any(not torch.equal(v, m.state_dict()[k]) for k, v in before.items())
    m = inject_adapter_in_model(LoraConfig(r=2, lora_alpha=2, target_modules=["out_proj"]), layer())
    with pytest.raises(RuntimeError, match="does not require grad"):
        m(torch.randn(2, 5, 16)).pow(2).mean().backward()


def test_conv_adapters_compute_peft_s_conv_lora_and_load_its_saved_adapters():
    """The encoders' conv adapters are a parametrized kernel W + (alpha / r) B A (ppsmm/methods/lora_mm/lora.py): the
    same function as peft's conv LoRA (a second r-channel conv, then a 1x1 one), gradients included, and adapters
    saved by peft's layers (LoRA-MM v1 runs) load under the new names."""
    from peft import LoraConfig, inject_adapter_in_model
    from torch.nn.utils import parametrize

    from ppsmm.layers import LowRankDelta
    from ppsmm.methods.lora_mm.lora import upgrade_peft_conv_names

    def net():
        torch.manual_seed(0)
        return torch.nn.Sequential(torch.nn.Conv2d(3, 8, 5, stride=2, padding=2), torch.nn.ReLU(),
                                   torch.nn.Conv2d(8, 4, 3, padding=1))

    peft_net = inject_adapter_in_model(LoraConfig(r=6, lora_alpha=3, target_modules=["0", "2"]), net())
    for n, p in peft_net.named_parameters():
        if "lora_" in n:
            torch.nn.init.normal_(p, std=0.1)  # B = 0 at init would make any two adapters agree
    ours = net()
    for i in (0, 2):
        parametrize.register_parametrization(ours[i], "weight", LowRankDelta(tuple(ours[i].weight.shape), 6, 3.0))
    saved = {n: t for n, t in peft_net.state_dict().items() if "lora_" in n}
    loaded = ours.load_state_dict(upgrade_peft_conv_names(saved), strict=False)
    assert not loaded.unexpected_keys and all("lora_" not in n for n in loaded.missing_keys)
    x = torch.randn(2, 3, 16, 16)
    torch.testing.assert_close(ours(x), peft_net(x), rtol=1e-5, atol=1e-5)
    ours(x).square().sum().backward()
    peft_net(x).square().sum().backward()
    grads = {n: p.grad for n, p in peft_net.named_parameters() if "lora_" in n}
    for n, p in ours.named_parameters():
        if "lora_" in n:
            part, index = n.rsplit(".", 1)[-1], n.split(".", 1)[0]
            torch.testing.assert_close(p.grad, grads[f"{index}.{part}.default.weight"], rtol=1e-4, atol=1e-5)


@pytest.fixture(scope="module")
def dsrl_run(tiny, tmp_path_factory):
    ctx = context(tiny, tmp_path_factory.mktemp("dsrl") / "run", TrainConfig(steps=3, batch_size=4))
    DSRL(DSRLConfig(rollouts=1, task_overrides={"max_steps": 16})).train(ctx)
    return ctx


def test_dsrl_trains_stores_rollouts_and_acts(dsrl_run):
    ctx = dsrl_run
    tr = load_transitions(ctx.run_dir / "rollouts.npz")  # allow_pickle=False inside
    assert len(tr) == 2 and tr.actions.shape == (2, 15, 4) and tr.done[-1] == 1.0
    assert set(tr.obs) == set(ctx.proxy_specs()) and "audio/mics" in tr.obs
    policy = DSRL().load(ctx.run_dir, ctx.base, ctx.data.instruction)
    for mode in ("sample", "mean"):
        policy.mode = mode
        check_chunk(policy.act(first_frames(ctx), torch.randn(3, 15, 4)))


def test_dsrl_actor_noise_shape_bound_and_identity(dsrl_run):
    ctx = dsrl_run
    agent = load_agent(ctx.run_dir / "dsrl" / "model")
    obs, noise = first_frames(ctx), torch.randn(3, 15, 4, generator=torch.Generator().manual_seed(2))
    steered = NoiseSteered(ctx.base, ctx.data.instruction, agent)
    w = steered.noise(obs, noise)
    assert w.shape == (3, 15, 4) and w.abs().max() <= agent.config.action_magnitude
    assert not torch.equal(w, noise)
    identity = NoiseSteered(ctx.base, ctx.data.instruction, agent, mode="identity")
    assert np.array_equal(identity.act(obs, noise), BaseAlone(ctx.base, ctx.data.instruction).act(obs, noise))


def test_dsrl_divergence_monitor():
    cfg = RLConfig(warmup=2, smoothing=0.0, divergence_factor=10.0, loss_floor=1e-3)
    monitor = DivergenceMonitor(cfg)
    assert [monitor.update(x) for x in (5.0, 1.0, 0.5, 0.2, 1.5)] == [False] * 5
    assert monitor.update(2.5)  # > 10 x the running minimum 0.2
    assert DivergenceMonitor(cfg).update(float("nan"))


@pytest.mark.slow
def test_dsrl_keeps_the_last_checkpoint_before_divergence(dsrl_run, tmp_path):
    from ppsmm.methods.dsrl.method import offline_data
    from ppsmm.methods.dsrl.nets import DSRLAgent
    from ppsmm.methods.dsrl.train import BaseDecoder, train_dsrl

    ctx = dsrl_run
    data = offline_data(ctx, DSRLConfig())  # the rollouts are already in the run dir
    agent = DSRLAgent(ctx.proxy_specs(), ctx.proxy, ctx.base.action_spec)

    def poison(step, out):
        if step == 4:
            out["td"] = out["td"] * float("nan")

    result = train_dsrl(agent, BaseDecoder(ctx.base, data, ctx.data.instruction), data, 8, 4, 3e-4,
                        RLConfig(checkpoint_every=3), tmp_path / "losses.jsonl", on_step=poison)
    assert result.pop("seconds") > 0 and result.pop("paused_seconds") >= 0
    assert result == {"steps_run": 4, "kept_step": 3, "diverged_at": 5}
    assert all(torch.isfinite(v).all() for v in agent.state_dict().values())  # the NaN step was never applied


def test_dsrl_resumes_a_killed_run_as_if_it_had_never_stopped(dsrl_run, tmp_path):
    from ppsmm.methods.dsrl.method import offline_data
    from ppsmm.methods.dsrl.nets import DSRLAgent
    from ppsmm.methods.dsrl.train import BaseDecoder, train_dsrl

    ctx = dsrl_run
    data = offline_data(ctx, DSRLConfig())  # the rollouts are already in the run dir
    decode = BaseDecoder(ctx.base, data, ctx.data.instruction)

    def run(folder: str, on_step=None) -> tuple[DSRLAgent, dict]:
        torch.manual_seed(0)  # initial weights and torch's global generator, alike in every run
        agent = DSRLAgent(ctx.proxy_specs(), ctx.proxy, ctx.base.action_spec)
        result = train_dsrl(agent, decode, data, 4, 4, 3e-4, RLConfig(checkpoint_every=2, warmup=1),
                            tmp_path / folder / "losses.jsonl", on_step=on_step)
        return agent, result

    def kill(step, out):
        if step == 3:  # one step after the checkpoint of step 2 was applied and logged
            raise KeyboardInterrupt

    whole, whole_result = run("whole")
    with pytest.raises(KeyboardInterrupt):
        run("killed", kill)
    log = (tmp_path / "killed" / "losses.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in log] == [1, 2, 3]
    resumed, resumed_result = run("killed")
    for result in (whole_result, resumed_result):
        assert result.pop("seconds") > 0 and result.pop("paused_seconds") >= 0  # a stop left out (train_clock)
    assert resumed_result == whole_result == {"steps_run": 4, "kept_step": 4, "diverged_at": None}
    for name, value in whole.state_dict().items():
        assert torch.equal(resumed.state_dict()[name], value), name
    assert (tmp_path / "killed" / "losses.jsonl").read_text() == (tmp_path / "whole" / "losses.jsonl").read_text()
    assert sorted(p.name for p in (tmp_path / "killed").glob("*.safetensors")) == \
        ["optimizer-0000004.safetensors", "rng-0000004.safetensors", "weights-0000004.safetensors"]


# ----- student augmentation: in training batches, never at evaluation

def _record_inputs(module: torch.nn.Module, seen: list) -> None:
    """Keep each observation dict `module` (an observation encoder) is called with."""
    module.register_forward_pre_hook(lambda m, args: seen.append({k: v.clone() for k, v in args[0].items()}))


def test_lora_mm_augments_its_training_batches_and_not_its_evaluation(tiny, tmp_path):
    from ppsmm.augment import DEFAULT_AUGMENTATION, NO_AUGMENTATION
    from ppsmm.methods.lora_mm.policy import LoRAMMAlone, lora_mm_loss
    from ppsmm.methods.shared import observation_batch, random_frames

    ctx = context(tiny, tmp_path / "run")
    policy = LoRAMM().builder(ctx)(rank=1)
    base_seen, new_seen = [], []
    _record_inputs(policy.base.obs_encoder, base_seen), _record_inputs(policy.new_encoder, new_seen)
    idx = random_frames(ctx.data, 4, torch.Generator().manual_seed(7))  # the loss's first draw from this seed
    clean = observation_batch(ctx.data, idx, policy.obs_keys)
    for augmentation in (NO_AUGMENTATION, DEFAULT_AUGMENTATION):
        lora_mm_loss(policy, ctx.data, 4, ctx.normalizer, augmentation)(0, torch.Generator().manual_seed(7))
    (off_base, on_base), (off_new, on_new) = base_seen, new_seen
    assert torch.equal(off_new["audio/mics"], clean["audio/mics"]) and torch.equal(off_base["rgb/front"], clean["rgb/front"])
    assert not torch.equal(on_new["audio/mics"], clean["audio/mics"])  # the new sensor ...
    assert not torch.equal(on_base["rgb/front"], clean["rgb/front"])  # ... and the RGB the adapted encoders read
    obs = first_frames(ctx)
    LoRAMMAlone(policy, ctx.data.instruction, ctx.normalizer).act(obs, torch.randn(3, 15, 4))
    assert torch.equal(new_seen[-1]["audio/mics"], torch.from_numpy(obs["audio/mics"]))
    assert torch.equal(base_seen[-1]["rgb/front"], torch.from_numpy(obs["rgb/front"]))


def test_dsrl_augments_its_networks_training_batches_and_not_its_evaluation(tiny, tmp_path):
    from ppsmm.augment import DEFAULT_AUGMENTATION, NO_AUGMENTATION
    from ppsmm.methods.dsrl.data import batch, demo_transitions
    from ppsmm.methods.dsrl.nets import DSRLAgent
    from ppsmm.methods.dsrl.train import BaseDecoder, losses

    ctx = context(tiny, tmp_path / "run")
    spec = ctx.base.action_spec
    tr = demo_transitions(ctx.data, sorted(ctx.proxy_specs()), spec.horizon, spec.execute_steps, ctx.normalizer)
    agent = DSRLAgent(ctx.proxy_specs(), ctx.proxy, spec)
    decode = BaseDecoder(ctx.base, tr, ctx.data.instruction)
    online, target = [], []
    _record_inputs(agent.encoder.tokens, online), _record_inputs(agent.target_encoder.tokens, target)
    rows = torch.arange(min(3, len(tr)))
    b = batch(tr, rows.numpy())
    for augmentation in (NO_AUGMENTATION, DEFAULT_AUGMENTATION):
        losses(agent, decode, b, rows, 0.99, False, torch.Generator().manual_seed(3), augmentation)
    for seen, side in ((online, "obs"), (target, "next_obs")):  # Q^A(s, a) reads s; its TD target reads s'
        off, on = seen
        for key in ("rgb/front", "audio/mics"):
            assert torch.equal(off[key], b[side][key]) and not torch.equal(on[key], b[side][key]), (side, key)
    obs = first_frames(ctx)
    NoiseSteered(ctx.base, ctx.data.instruction, agent).act(obs, torch.randn(3, 15, 4))
    assert all(torch.equal(online[-1][k], torch.from_numpy(obs[k])) for k in online[-1])


def test_lora_mm_new_encoder_takes_the_proxys_pretrained_frozen_backbone(tiny_base):
    """LoRA-MM's new-sensor encoder reads the same options as the proxies' (Marble's cloud: the object tokens on
    the shipped `suite-bev` backbone, frozen), so the two start from the same encoder; the frozen backbone is no part
    of its trainable budget, and the run record rebuilds it."""
    from ppsmm.backbones import load_backbone
    from ppsmm.methods.context import DEFAULT_PROXY
    from ppsmm.methods.lora_mm.method import _Builder
    from ppsmm.registry import TASKS

    cls = TASKS.get("marble")
    specs = dict(cls.specs_for(cls.Config()))
    base = LocalBase(tiny_base)
    new = {k: s for k, s in specs.items() if k not in base.sensor_specs}
    assert list(new) == ["pointcloud/front"]
    build = _Builder(base.path.resolve(), new, dict(DEFAULT_PROXY.encoders), 32, dict(DEFAULT_PROXY.encoder_kwargs))
    assert build.encoder_kwargs == {"pointcloud/front": {"backbone": "suite-bev/front", "freeze_backbone": True}}
    policy = build(rank=2)
    encoder = policy.new_encoder.encoders["pointcloud/front"]
    shipped = load_backbone("suite-bev/front")
    backbone = encoder.backbone.state_dict()
    assert backbone.keys() == shipped.keys() and all(torch.equal(backbone[k], shipped[k]) for k in shipped)
    assert not any(p.requires_grad for p in encoder.backbone.parameters())
    trainable = sum(p.numel() for p in policy.new_encoder.parameters() if p.requires_grad)
    assert 0 < policy.trainable_counts()["new_encoder"] == trainable < sum(p.numel() for p in policy.new_encoder.parameters())
    rebuilt = _Builder(build.path, new, build.encoders, 32, json.loads(json.dumps(build.encoder_kwargs)))(rank=2)
    assert torch.equal(rebuilt.new_encoder.encoders["pointcloud/front"].backbone[0].weight, encoder.backbone[0].weight)
    assert _Builder(build.path, new, build.encoders, 32).encoder_kwargs == {}  # a run recorded before: none


def test_lora_mm_can_leave_the_bases_encoders_unadapted_and_matches_the_budget_over_the_rest(tiny, tmp_path):
    """`lora-mm.adapt_encoders=false`: adapters in the transformer layers only (openpi's LoRA leaves the vision
    tower frozen), the rank matched to the same budget over fewer layers, recorded and rebuilt from the run."""
    from ppsmm.methods.lora_mm.method import LoRAMMConfig

    ctx = context(tiny, tmp_path / "run")
    method = LoRAMM(LoRAMMConfig(adapt_encoders=False))
    method.train(ctx)
    policy, cfg = load_lora_mm(ctx.run_dir / "lora_mm" / "model")
    assert cfg["adapt_encoders"] is False
    adapters = [n for n, p in policy.named_parameters() if is_adapter(n)]
    assert adapters and not [n for n in adapters if n.startswith("base.obs_encoder.")]
    assert not any(p.requires_grad for p in policy.base.obs_encoder.parameters())
    budget = build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy).trainable_parameters()
    assert abs(policy.trainable_counts()["total"] - budget) <= 0.1 * budget
    assert cfg["rank"] > LoRAMM().builder(ctx).matched_rank(budget)  # fewer layers: a higher rank
    check_chunk(method.load(ctx.run_dir, ctx.base, ctx.data.instruction).act(first_frames(ctx), torch.randn(3, 15, 4)))
