"""Stage-2 recipes (`pps.task.recipe`, `pps.task.anchor`): what each lets the task proxy change from the
reference, checked on trained tiny runs, and set from the command line."""
from __future__ import annotations

import dataclasses
import json

import pytest
import torch

from ppsmm.bases import LocalBase
from ppsmm.checkpoint import load_tensors
from ppsmm.cli import main
from ppsmm.data import load_dataset
from ppsmm.methods import RunContext, train_run
from ppsmm.methods.common import create_method
from ppsmm.methods.pps.recipes import TaskStageConfig, anchored, apply_recipe, pathway_parameters
from ppsmm.methods.shared import build_proxy, copy_proxy
from ppsmm.training import TrainConfig

TINY = TrainConfig(steps=3, batch_size=4, warmup=1, checkpoint_every=3, log_every=1, lr=3e-2, seed=3,
                   stage_lr={"task": 3e-2})


@pytest.fixture(scope="module")
def tiny(tiny_base, phone_demos):
    return LocalBase(tiny_base), load_dataset(phone_demos)


def _run(tiny, run_dir, overrides):
    base, data = tiny
    train_run("pps", RunContext("phone", data, base, run_dir, TINY), {"instruction": data.instruction},
              method=create_method("pps", overrides))
    return {stage: load_tensors(run_dir / stage / "model" / "model.safetensors") for stage in ("reference", "task")}


def _changed(weights) -> set[str]:
    ref, task = weights["reference"], weights["task"]
    return {name for name in task if not torch.equal(task[name], ref[name])}


def test_the_pathway_recipe_trains_only_the_new_sensor_and_the_token_fusion(tiny, tmp_path):
    changed = _changed(_run(tiny, tmp_path / "run", {"task.recipe": "pathway"}))
    assert changed and all(n.startswith(("obs_encoder.encoders.audio/mics", "obs_encoder.projections",
                                         "obs_encoder.key_embedding")) for n in changed), sorted(changed)
    assert any(n.startswith("obs_encoder.encoders.audio/mics") for n in changed)
    full = _changed(_run(tiny, tmp_path / "full", {}))
    assert any(n.startswith("expert.") for n in full)  # the paper's recipe moves the expert too


@pytest.mark.slow  # two more tiny PPS trainings; the anchor's term itself is checked by hand below
def test_an_anchor_keeps_the_task_proxy_nearer_the_reference(tiny, tmp_path):
    def distance(weights):
        return sum(float(((weights["task"][n] - weights["reference"][n]) ** 2).sum()) for n in weights["task"])

    free, held = _run(tiny, tmp_path / "free", {}), _run(tiny, tmp_path / "held", {"task.anchor": 1e4})
    assert distance(held) < distance(free)


def test_the_anchor_term_is_half_its_weight_times_the_squared_distance_by_hand(tiny):
    base, data = tiny
    torch.manual_seed(0)
    reference = build_proxy(data.sensor_specs, base)
    policy = copy_proxy(reference)
    with torch.no_grad():
        next(policy.expert.parameters()).add_(1.0)  # one tensor moved by exactly 1 per element
    moved = next(policy.expert.parameters()).numel()
    loss, info = anchored(lambda step, g: (torch.zeros(()), {}), policy, reference, 0.2)(0, torch.Generator())
    assert info["anchor"] == pytest.approx(0.5 * 0.2 * moved) and float(loss.detach()) == pytest.approx(info["anchor"])


def test_pathway_parameters_name_the_new_encoder_and_fusion_only(tiny):
    base, data = tiny
    policy = apply_recipe(build_proxy(data.sensor_specs, base), TaskStageConfig(recipe="pathway"), ["audio/mics"])
    trained = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert trained == set(pathway_parameters(policy, ["audio/mics"])) and trained
    assert not any(n.startswith("expert.") or ".rgb/" in n for n in trained)
    with pytest.raises(ValueError, match="expected a proxy that reads a sensor the base does not"):
        apply_recipe(build_proxy(data.sensor_specs, base), TaskStageConfig(recipe="pathway"), ["audio/none"])


def test_a_recipe_from_the_command_line_is_recorded_and_a_bad_one_is_named(tiny_base, phone_demos, tmp_path, capsys):
    args = ["train", "--task", "phone", "--method", "pps", "--data", str(phone_demos), "--base", str(tiny_base),
            "--steps", "1", "--set", "train.batch_size=4"]
    assert main([*args, "--out", str(tmp_path / "r"), "--set", "pps.task.recipe=pathway"]) == 0
    assert json.loads((tmp_path / "r" / "run.json").read_text())["method_config"]["task"] == {"recipe": "pathway"}
    assert main([*args, "--out", str(tmp_path / "bad"), "--set", "pps.task.recipe=partial"]) == 2
    assert "pps.task.recipe: expected one of full, pathway, lowrank, got 'partial'" in capsys.readouterr().err


def test_the_anchor_leaves_a_frozen_backbone_untouched(tiny, tmp_path):
    """Its features are cached: an anchored stage that moved it (weight decay on a zero gradient) would train on
    features of other weights than it saves."""
    weights = _run(tiny, tmp_path / "held", {"task.anchor": 1.0})
    backbone = [n for n in weights["task"] if ".backbone." in n]
    assert backbone and all(torch.equal(weights["task"][n], weights["reference"][n]) for n in backbone)


# ----- `lowrank`: the reference plus a low-rank delta on the expert and the token projections

LOWRANK = TaskStageConfig(recipe="lowrank")


def _random_observation(policy, batch: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    out = {}
    for key in policy.obs_encoder.keys:
        spec = policy.specs[key]
        out[key] = (torch.randint(0, 256, (batch, *spec.shape), generator=g, dtype=torch.uint8)
                    if spec.dtype == "uint8" else torch.randn(batch, *spec.shape, generator=g))
    return out


def _velocity(policy, seed: int = 0, batch: int = 3, grad: bool = False) -> torch.Tensor:
    """On random inputs; `grad`: with autograd on, as in a training step (torch's matmul picks its kernel by
    whether the weight requires a gradient, so a no-grad call of a training-mode policy is no training step)."""
    g = torch.Generator().manual_seed(seed + 1)
    spec = policy.action_spec
    x, k = torch.randn(batch, spec.horizon, spec.dim, generator=g), torch.rand(batch, generator=g)
    with torch.set_grad_enabled(grad):
        return policy.velocity(x, k, policy.condition(_random_observation(policy, batch, seed))).detach()


@pytest.fixture(scope="module")
def reference(tiny):
    base, data = tiny
    torch.manual_seed(0)
    return build_proxy(data.sensor_specs, base).eval()


def _lowrank(reference, config: TaskStageConfig = LOWRANK):
    return apply_recipe(copy_proxy(reference), config, ["audio/mics"]).eval()


def _move_the_delta(policy) -> None:
    """B = 0 at the start: random B so the delta is not zero."""
    g = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if name.endswith("lora_B"):
                p.copy_(0.05 * torch.randn(p.shape, generator=g))


@pytest.mark.parametrize("bad, message", [
    (dict(rank=0), "pps.task.rank: expected an integer from 1 to 1024, got 0"),
    (dict(rank=2.5), "pps.task.rank: expected an integer from 1 to 1024, got 2.5"),
    (dict(rank=True), "pps.task.rank: expected an integer from 1 to 1024, got True"),
    (dict(alpha=-1.0), "pps.task.alpha: expected a number > 0 (or null: the rank), got -1.0"),
    (dict(recipe="lora"), "pps.task.recipe: expected one of full, pathway, lowrank, got 'lora'"),
])
def test_a_bad_lowrank_setting_names_the_key_what_it_expects_and_what_it_got(bad, message):
    with pytest.raises(ValueError) as err:
        TaskStageConfig(**{"recipe": "lowrank", **bad})
    assert str(err.value) == message


@pytest.mark.parametrize("config, message", [
    (TaskStageConfig(rank=16), "pps.task.rank: read by pps.task.recipe=lowrank only; expected the default 8 with "
                               "recipe 'full', got 16"),
    (TaskStageConfig(recipe="pathway", alpha=4), "pps.task.alpha: read by pps.task.recipe=lowrank only"),
    (TaskStageConfig(recipe="lowrank", anchor=0.01), "pps.task.anchor: expected 0 with pps.task.recipe=lowrank"),
])
def test_a_lowrank_option_on_another_recipe_or_an_anchor_on_lowrank_is_refused(config, message):
    """Checked across fields only when the recipe is applied, so `--set` may give recipe and rank in any order."""
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        config.check()


def test_only_a_set_rank_or_alpha_enters_the_run_key():
    from ppsmm.provenance import config_key

    assert config_key(LOWRANK) == {"recipe": "lowrank"} and config_key(TaskStageConfig()) == {}
    assert config_key(TaskStageConfig(recipe="lowrank", rank=4, alpha=16)) == {"recipe": "lowrank", "rank": 4,
                                                                                 "alpha": 16.0}


def test_the_lowrank_task_proxy_starts_as_the_reference_bit_for_bit(reference):
    task = _lowrank(reference)
    try:
        for training in (False, True):  # eval: the inference path; training: the path the first step takes
            task.train(training), reference.train(training)
            for seed in range(3):
                assert torch.equal(_velocity(task, seed, grad=training), _velocity(reference, seed, grad=training))
    finally:
        reference.eval()


def test_lowrank_trains_only_its_delta_and_the_new_sensor_s_encoder(reference):
    from ppsmm.methods.pps.recipes import is_task_delta, low_rank_targets
    from ppsmm.methods.shared import trained_parameters

    task = _lowrank(reference)
    trained = {n for n, p in task.named_parameters() if p.requires_grad}
    deltas = {n for n in trained if is_task_delta(n)}
    adapted = {f"{name}.parametrizations.{weight}" for name, _, weight in low_rank_targets(task)}
    assert {n.rsplit(".", 2)[0] for n in deltas} == adapted and len(deltas) == 2 * len(adapted)  # an A and a B each
    assert any(".self_attn" in n for n in adapted) and any(".linear1" in n for n in adapted)
    assert trained - deltas and all(n.startswith("obs_encoder.encoders.audio/mics.") for n in trained - deltas)
    size = {n: p.numel() for n, p in task.named_parameters()}
    audio = sum(v for n, v in size.items() if n.startswith("obs_encoder.encoders.audio/mics."))
    assert trained_parameters(task) == audio + sum(size[n] for n in deltas) < trained_parameters(copy_proxy(reference))


def test_a_saved_lowrank_task_proxy_and_its_snapshot_load_as_plain_flow_policies(reference, tmp_path):
    from ppsmm.models.flow_policy import ActionNormalizer
    from ppsmm.policy_io import load_policy, save_policy
    from ppsmm.train_checkpoint import load_snapshot, write_snapshot

    task = _lowrank(reference)
    _move_the_delta(task)
    before = _velocity(task)
    assert not torch.allclose(before, _velocity(reference))
    save_policy(tmp_path / "model", task, ActionNormalizer(torch.zeros(4), torch.ones(4)))
    loaded = load_policy(tmp_path / "model")[0]
    assert not any("lora_" in n or "parametrizations" in n for n in loaded.state_dict())
    assert torch.allclose(_velocity(loaded), before, rtol=0, atol=1e-6)
    write_snapshot(task, 5, tmp_path / "stage")  # the budget axis's snapshots are merged too
    plain = load_snapshot(copy_proxy(reference).eval(), tmp_path / "stage", 5)
    assert torch.allclose(_velocity(plain), before, rtol=0, atol=1e-6)
    assert any("lora_B" in n for n in task.state_dict())  # while a resume checkpoint keeps the delta itself


def test_a_killed_lowrank_stage_resumes_from_its_checkpointed_delta(reference, tmp_path):
    """The resume checkpoint holds W, A and B (not the merged weights): a stage killed after step 1 ends as one
    that never stopped."""
    from ppsmm.training import train

    g = torch.Generator().manual_seed(7)
    x, k = torch.randn(2, reference.action_spec.horizon, reference.action_spec.dim, generator=g), torch.rand(2)
    cond = torch.randn(2, reference.obs_encoder.token_count, reference.config.token_dim, generator=g)  # the expert's

    def fresh():
        torch.manual_seed(11)  # the same A for every build, as `train_stage` seeds before building
        task = _lowrank(reference)
        return task, lambda step, g: (task.velocity(x, k, cond).pow(2).mean(), {})

    cfg = TrainConfig(steps=2, batch_size=2, warmup=1, checkpoint_every=1, log_every=1, lr=1e-2)
    straight, loss = fresh()
    train(straight, loss, cfg, tmp_path / "straight")
    killed, loss = fresh()
    train(killed, loss, dataclasses.replace(cfg, steps=1), tmp_path / "killed")
    resumed, loss = fresh()
    train(resumed, loss, cfg, tmp_path / "killed")
    ours, theirs = resumed.saved_state(), straight.saved_state()
    assert set(ours) == set(theirs) and all(torch.equal(ours[n], theirs[n]) for n in ours)
    assert not all(torch.equal(ours[n], t) for n, t in reference.state_dict().items())


def test_ppsmm_train_with_the_lowrank_recipe_records_it_and_its_trained_parameters(tiny, tiny_base, phone_demos,
                                                                                   tmp_path, capsys):
    """Tiny end to end from the command line; the task stage's snapshot loads as the plain proxy too, and is it."""
    from ppsmm.methods.pps.method import PPS
    from ppsmm.methods.pps.recipes import low_rank_targets
    from ppsmm.policy_io import load_policy

    args = ["train", "--task", "phone", "--method", "pps", "--data", str(phone_demos), "--base", str(tiny_base),
            "--steps", "1", "--set", "train.batch_size=4", "--set", "train.snapshot_steps=[1]"]
    run = tmp_path / "r"
    assert main([*args, "--out", str(run), "--set", "pps.task.recipe=lowrank", "--set", "pps.task.rank=4"]) == 0
    assert json.loads((run / "run.json").read_text())["method_config"]["task"] == {"recipe": "lowrank", "rank": 4}
    counts = PPS().trainable_parameters(run)
    assert counts["task"] < counts["reference"]
    assert json.loads((run / "task" / "model" / "config.json").read_text())["meta"]["trainable_parameters"] == \
        counts["task"]
    weights = {stage: load_tensors(run / stage / "model" / "model.safetensors") for stage in ("reference", "task")}
    changed = _changed(weights)  # the merged delta moved the adapted weights; no bias, norm or other encoder
    adapted = {f"{name}.{weight}" for name, _, weight in low_rank_targets(load_policy(run / "task" / "model")[0])}
    audio = {n for n in changed if n.startswith("obs_encoder.encoders.audio/mics.")}
    assert audio and changed - audio and changed - audio <= adapted, sorted(changed - audio - adapted)
    task, _ = PPS().proxies(run, tiny[0], checkpoint=1)  # the snapshot of the last step: the saved model
    assert all(torch.equal(t, weights["task"][n]) for n, t in task.state_dict().items())
    assert main([*args, "--out", str(tmp_path / "bad"), "--set", "pps.task.rank=0"]) == 2
    assert "pps.task.rank: expected an integer from 1 to 1024, got 0" in capsys.readouterr().err


@pytest.mark.parametrize("recipe", ["lowrank", "pathway"])
def test_a_frozen_backbone_inside_the_new_sensor_s_encoder_stays_frozen(reference, recipe):
    # A pretrained backbone frozen by its encoder (`freeze_backbone`, e.g. the point cloud's `suite-cloud`) is not
    # trained again by the recipes that train the new sensor's encoder in full.
    proxy = copy_proxy(reference)
    params = dict(proxy.named_parameters())
    audio = sorted(n for n in params if n.startswith("obs_encoder.encoders.audio/mics."))
    params[audio[0]].requires_grad_(False)
    apply_recipe(proxy, TaskStageConfig(recipe=recipe), ["audio/mics"])
    assert not params[audio[0]].requires_grad
    assert all(params[n].requires_grad for n in audio[1:])


def test_stage_two_keeps_what_an_encoder_froze_frozen():
    """The task proxy trains every weight but those its encoders hold frozen: the RGB backbones and, on a point
    cloud, the object tokens' backbone and the detector shipped with it, as in stage 1 and every other method."""
    from ppsmm.methods.context import DEFAULT_PROXY
    from ppsmm.models.flow_policy import FlowPolicy
    from ppsmm.registry import TASKS
    from ppsmm.specs import ActionSpec

    cls = TASKS.get("marble")
    reference = FlowPolicy(dict(cls.specs_for(cls.Config())), ActionSpec(), DEFAULT_PROXY)
    cloud = reference.obs_encoder.encoders["pointcloud/front"]
    assert not any(p.requires_grad for p in cloud.detector.parameters())  # frozen with its backbone
    reference.requires_grad_(False)  # e.g. as loaded for evaluation
    task = copy_proxy(reference)
    frozen = {id(p) for e in task.obs_encoder.encoders.values() if getattr(e, "freeze_backbone", False)
              for m in e.frozen_modules() for p in m.parameters()}
    encoders = task.obs_encoder.encoders
    assert {id(p) for p in encoders["pointcloud/front"].detector.parameters()} <= frozen
    assert {id(p) for p in encoders["rgb/front"].backbone.parameters()} <= frozen
    assert all(p.requires_grad == (id(p) not in frozen) for p in task.parameters())
    assert any(p.requires_grad for p in encoders["pointcloud/front"].proj.parameters())
