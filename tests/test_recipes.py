"""Stage-2 recipes (`pps.task.recipe`, `pps.task.anchor`): what each lets the task proxy change from the
reference, checked on trained tiny runs, and set from the command line."""
from __future__ import annotations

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
    assert "pps.task.recipe: expected one of full, pathway, got 'partial'" in capsys.readouterr().err


def test_the_anchor_leaves_a_frozen_backbone_untouched(tiny, tmp_path):
    """Its features are cached: an anchored stage that moved it (weight decay on a zero gradient) would train on
    features of other weights than it saves."""
    weights = _run(tiny, tmp_path / "held", {"task.anchor": 1.0})
    backbone = [n for n in weights["task"] if ".backbone." in n]
    assert backbone and all(torch.equal(weights["task"][n], weights["reference"][n]) for n in backbone)
