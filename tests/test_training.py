"""The resumable training loop: a run interrupted mid-way and resumed ends bit-identical to an uninterrupted one."""
import dataclasses

import pytest
import torch

from ppsmm.checkpoint import CheckpointError, load_tensors, save_tensors
from ppsmm.training import TrainConfig, train


def _problem():
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    w = torch.tensor([[1.0], [-2.0], [0.5]])

    def loss_fn(step, g):
        x = torch.randn(32, 3, generator=g)
        return ((model(x) - x @ w) ** 2).mean(), {}

    return model, loss_fn


CFG = TrainConfig(steps=30, batch_size=32, lr=1e-2, warmup=5, checkpoint_every=10, log_every=5, bf16=False)


def _killed_at(loss_fn, at: int):
    """`loss_fn` that raises KeyboardInterrupt at step `at`, as if the run were killed there."""
    def dying(step, g):
        if step == at:
            raise KeyboardInterrupt
        return loss_fn(step, g)
    return dying


def test_loss_decreases_and_progress_is_written(tmp_path):
    model, loss_fn = _problem()
    first = loss_fn(0, torch.Generator().manual_seed(5))[0].item()
    progress = train(model, loss_fn, CFG, tmp_path)
    assert progress["step"] == 30 and progress["final_loss"] < 0.5 * first
    assert (tmp_path / "losses.jsonl").read_text().count("\n") == 6


def test_a_stopped_stretch_is_left_out_of_the_training_seconds_and_resumes_kept_apart(tmp_path):
    import json
    import time

    model, loss_fn = _problem()

    def stopped_at_20(step, g):  # to the loop's clock a stop is one step far longer than the others
        if step == 20:
            time.sleep(0.6)
        return loss_fn(step, g)

    begun = time.time()
    progress = train(model, stopped_at_20, dataclasses.replace(CFG, steps=25), tmp_path)
    wall = time.time() - begun
    assert progress["paused_seconds"] >= 0.5 and progress["seconds"] <= wall - 0.5
    assert progress["machines"][next(iter(progress["machines"]))]["seconds"] == pytest.approx(progress["seconds"],
                                                                                             abs=0.1)
    saved = json.loads((tmp_path / "progress.json").read_text())
    assert saved["steps"] == 25 and saved["paused_seconds"] == round(progress["paused_seconds"], 1)
    assert saved["recent"]["steps"] == 5 and 0 <= saved["recent"]["seconds"] <= saved["seconds"]  # since step 20
    resumed = train(model, loss_fn, CFG, tmp_path)  # 5 more steps: the stop stays counted apart
    assert resumed["paused_seconds"] >= saved["paused_seconds"] and resumed["steps"] == 30
    assert resumed["seconds"] >= saved["seconds"]


def test_interrupted_run_resumes_to_the_same_weights(tmp_path):
    model, loss_fn = _problem()
    train(model, loss_fn, CFG, tmp_path / "straight")

    model2, loss_fn2 = _problem()

    dying = _killed_at(loss_fn2, 17)  # as if killed between checkpoints 10 and 20

    with pytest.raises(KeyboardInterrupt):
        train(model2, dying, CFG, tmp_path / "resumed")
    model3, loss_fn3 = _problem()  # a fresh process: new model, same command
    train(model3, loss_fn3, CFG, tmp_path / "resumed")
    for a, b in zip(model.state_dict().values(), model3.state_dict().values()):
        assert torch.equal(a, b)


def test_finished_run_is_not_retrained(tmp_path):
    model, loss_fn = _problem()
    train(model, loss_fn, CFG, tmp_path)
    calls = []
    model2, _ = _problem()
    train(model2, lambda s, g: calls.append(s), CFG, tmp_path)
    assert calls == []
    assert torch.equal(model.state_dict()["0.weight"], model2.state_dict()["0.weight"])


def test_corrupted_checkpoint_is_a_clear_error(tmp_path):
    path = tmp_path / "w.safetensors"
    save_tensors(path, {"a": torch.ones(100)})
    path.write_bytes(path.read_bytes()[:50])
    with pytest.raises(CheckpointError, match="truncated or corrupted"):
        load_tensors(path)
    with pytest.raises(CheckpointError, match="not found"):
        load_tensors(tmp_path / "missing.safetensors")


def test_bad_train_config_values_are_clear_errors():
    for field, value, expected in (("steps", 0, ">= 1"), ("batch_size", -4, ">= 1"), ("seed", -1, ">= 0"),
                                   ("lr", float("nan"), "> 0"), ("steps", True, ">= 1")):
        with pytest.raises(ValueError, match=rf"train\.{field}: expected .*{expected}.*got {value!r}"):
            TrainConfig(**{field: value})


def _checkpoint_at(out, fail_at):
    model, loss_fn = _problem()
    with pytest.raises(KeyboardInterrupt):
        train(model, _killed_at(loss_fn, fail_at), CFG, out)


def test_checkpoint_files_of_different_steps_are_detected_on_resume(tmp_path):
    import json

    _checkpoint_at(tmp_path / "at20", 25)
    _checkpoint_at(tmp_path / "torn", 15)
    manifest = json.loads((tmp_path / "torn" / "progress.json").read_text())
    assert manifest["step"] == 10 and {e["step"] for e in manifest["files"].values()} == {10}
    # Weights of step 20 beside the optimizer and progress of step 10.
    (tmp_path / "torn" / manifest["files"]["weights"]["name"]).write_bytes(
        (tmp_path / "at20" / "weights-0000020.safetensors").read_bytes())
    model, loss_fn = _problem()
    with pytest.raises(CheckpointError, match="inconsistent checkpoint: progress.json is of step 10 but "
                                              "weights-0000010.safetensors holds step 20"):
        train(model, loss_fn, CFG, tmp_path / "torn")


KILLED_TRAINER = """
import sys, time
import torch
torch.set_num_threads(1)
from tests.test_training import CFG, _problem
from ppsmm.training import train
model, loss_fn = _problem()
def slow(step, g):
    time.sleep(0.05)
    return loss_fn(step, g)
train(model, slow, CFG, sys.argv[1])
"""


def test_training_killed_with_sigkill_resumes_to_the_same_weights(tmp_path):
    import json
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    model, loss_fn = _problem()
    train(model, loss_fn, CFG, tmp_path / "straight")
    out = tmp_path / "killed"
    root = Path(__file__).resolve().parent.parent
    proc = subprocess.Popen([sys.executable, "-c", KILLED_TRAINER, str(out)], cwd=root)
    deadline = time.time() + 120
    while time.time() < deadline:  # kill between checkpoints 10 and 20, after the loss of step 15 is logged
        if (out / "progress.json").exists() and json.loads((out / "progress.json").read_text())["step"] >= 10:
            time.sleep(0.35)
            break
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    model2, loss_fn2 = _problem()
    assert train(model2, loss_fn2, CFG, out)["step"] == 30
    for a, b in zip(model.state_dict().values(), model2.state_dict().values()):
        assert torch.equal(a, b)
    assert sorted(p.name for p in out.glob("*.safetensors")) == ["optimizer-0000030.safetensors",
                                                                 "weights-0000030.safetensors"]
    steps = [json.loads(line)["step"] for line in (out / "losses.jsonl").read_text().splitlines()]
    assert steps == [5, 10, 15, 20, 25, 30]  # rows logged after the checkpoint a kill fell back to are not doubled


# ----- per-stage learning rate

def test_stage_lr_default_bad_values_and_json_round_trip():
    import json

    cfg = TrainConfig()
    assert cfg.stage_lr == {"task": 9e-4} and cfg.lr == 3e-4
    assert cfg.lr_for("task") == 9e-4 and cfg.lr_for("specialist") == 3e-4 and cfg.for_stage("task").lr == 9e-4
    assert TrainConfig().stage_lr is not TrainConfig().stage_lr  # no mapping shared between configs
    for value in (0, -1e-3, float("inf"), "fast", True):
        with pytest.raises(ValueError, match=rf"train\.stage_lr\.task: expected a finite number > 0, got {value!r}"):
            TrainConfig(stage_lr={"task": value})
    with pytest.raises(ValueError, match="train.stage_lr: expected a mapping"):
        TrainConfig(stage_lr=[("task", 1e-3)])
    with pytest.raises(ValueError, match=r"train\.snapshot_steps: expected a tuple of integers >= 1, got \(0,\)"):
        TrainConfig(snapshot_steps=(0,))
    custom = TrainConfig(steps=7, stage_lr={"task": 1e-3, "reference": 2e-4}, snapshot_steps=(2, 5))
    assert TrainConfig.from_dict(json.loads(json.dumps(custom.to_dict()))) == custom
    with pytest.raises(ValueError, match=r"train: unknown keys \['stage_lrs'\]"):
        TrainConfig.from_dict({"stage_lrs": {}})


def test_stage_lr_is_settable_with_set():
    from ppsmm import overrides

    sections = overrides.apply_all({"train": TrainConfig()}, overrides.parse_sets(["train.stage_lr.task=1e-3",
                                                                                   "train.stage_lr.reference=2e-4"]))
    assert sections["train"].stage_lr == {"task": 1e-3, "reference": 2e-4}
    with pytest.raises(ValueError, match=r"train\.stage_lr\.task: expected a finite number > 0, got 0"):
        overrides.apply_all({"train": TrainConfig()}, overrides.parse_sets(["train.stage_lr.task=0"]))


def test_train_stage_trains_each_stage_at_its_own_peak_lr(tmp_path):
    """`ppsmm.methods.shared.train_stage` hands `train` the stage's lr: the first logged step (warm-up of one step
    reaches the peak) and the saved stage config show it."""
    import json
    from types import SimpleNamespace

    from ppsmm.methods.shared import train_stage

    cfg = TrainConfig(steps=2, warmup=1, log_every=1, checkpoint_every=1, bf16=False, stage_lr={"task": 9e-4})
    ctx = SimpleNamespace(run_dir=tmp_path, task="t", train=cfg, stage_seconds={}, device=torch.device("cpu"),
                          curves=lambda stage: None)  # `RunContext.curves` of `--log none`
    for stage, expected in (("task", 9e-4), ("specialist", 3e-4)):
        model, loss_fn = _problem()
        train_stage(ctx, stage, lambda m=model: m, lambda m, f=loss_fn: f, lambda d, m: {})
        first = json.loads((tmp_path / stage / "losses.jsonl").read_text().splitlines()[0])
        meta = json.loads((tmp_path / stage / "model" / "config.json").read_text())["meta"]
        assert first["lr"] == pytest.approx(expected) and meta["lr"] == pytest.approx(expected)


# ----- snapshots (the bench's budget axis)

SNAP = TrainConfig(steps=30, batch_size=32, lr=1e-2, warmup=5, checkpoint_every=10, log_every=5, bf16=False,
                   snapshot_steps=(12, 20, 99))


def _recording(loss_fn, model, seen):
    """`loss_fn` that records the weights it sees before each step: after `step` updates."""
    def loss(step, g):
        seen[step] = {k: v.clone() for k, v in model.state_dict().items()}
        return loss_fn(step, g)
    return loss


def test_snapshots_hold_the_weights_at_their_steps_and_are_checked_on_load(tmp_path):
    from ppsmm.train_checkpoint import load_snapshot, snapshot_steps

    model, loss_fn = _problem()
    seen = {}
    train(model, _recording(loss_fn, model, seen), SNAP, tmp_path)
    assert snapshot_steps(tmp_path) == [12, 20]  # 99 lies past the last step
    for step in (12, 20):
        fresh, _ = _problem()
        load_snapshot(fresh, tmp_path, step)
        assert all(torch.equal(fresh.state_dict()[k], v) for k, v in seen[step].items())
    with pytest.raises(CheckpointError, match=r"snapshot of step 5: expected one of \[12, 20\]"):
        load_snapshot(_problem()[0], tmp_path, 5)
    path = tmp_path / "snapshots" / "weights-0000020.safetensors"
    path.write_bytes((tmp_path / "snapshots" / "weights-0000012.safetensors").read_bytes())
    with pytest.raises(CheckpointError, match="inconsistent snapshot: snapshots.json is of step 20 but "
                                              "weights-0000020.safetensors holds step 12"):
        load_snapshot(_problem()[0], tmp_path, 20)


def test_an_interrupted_run_writes_the_same_snapshots(tmp_path):
    import json

    from ppsmm.train_checkpoint import load_snapshot, snapshot_steps

    model, loss_fn = _problem()
    train(model, loss_fn, SNAP, tmp_path / "straight")
    model2, loss_fn2 = _problem()

    dying = _killed_at(loss_fn2, 17)  # after snapshot 12 (checkpointed with it), before snapshot 20

    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        train(model2, dying, SNAP, out)
    assert json.loads((out / "progress.json").read_text())["step"] == 12 and snapshot_steps(out) == [12]
    # As if a kill fell between a later snapshot and its checkpoint: a listed snapshot past the checkpoint.
    (out / "snapshots" / "weights-0000020.safetensors").write_bytes(b"torn")
    manifest = json.loads((out / "snapshots" / "snapshots.json").read_text())
    manifest["20"] = {"name": "weights-0000020.safetensors", "step": 20, "sha256": "0" * 64}
    (out / "snapshots" / "snapshots.json").write_text(json.dumps(manifest))
    model3, loss_fn3 = _problem()
    train(model3, loss_fn3, SNAP, out)
    assert snapshot_steps(out) == [12, 20]
    for step in (12, 20):
        a, b = _problem()[0], _problem()[0]
        load_snapshot(a, tmp_path / "straight", step), load_snapshot(b, out, step)
        assert all(torch.equal(a.state_dict()[k], v) for k, v in b.state_dict().items())


def test_first_step_is_counted_in_flops_and_kept_across_a_resume(tmp_path):
    # By hand, 2 FLOPs per multiply-add at batch 32: forward 3->16 (3072), x @ w (192), 16->1 (1024); backward the
    # 16->1 layer's input and weight gradients (1024 + 1024) and the 3->16 layer's weight gradient (3072; its input
    # needs none, nor does the constant w).
    counted = dataclasses.replace(CFG, count_flops=True)
    model, loss_fn = _problem()
    assert "flops_per_step" not in train(model, loss_fn, CFG, tmp_path / "uncounted")  # off by default
    model, loss_fn = _problem()
    progress = train(model, loss_fn, counted, tmp_path / "straight")
    assert progress["flops_per_step"] == 3072 + 192 + 1024 + 1024 + 1024 + 3072
    model2, loss_fn2 = _problem()
    with pytest.raises(KeyboardInterrupt):
        train(model2, _killed_at(loss_fn2, 15), counted, tmp_path / "resumed")
    model3, loss_fn3 = _problem()
    assert train(model3, loss_fn3, counted, tmp_path / "resumed")["flops_per_step"] == progress["flops_per_step"]


def test_a_run_resumed_on_another_machine_counts_its_steps_per_machine(tmp_path, monkeypatch):
    from ppsmm import training
    from ppsmm.machine import describe, host

    model, loss_fn = _problem()
    with monkeypatch.context() as m:
        m.setattr(training, "describe", lambda machine: "the first machine")
        with pytest.raises(KeyboardInterrupt):  # killed at step 15: the checkpoint of step 10 stands
            train(model, _killed_at(loss_fn, 15), CFG, tmp_path)
    model2, loss_fn2 = _problem()
    machines = train(model2, loss_fn2, CFG, tmp_path)["machines"]
    assert list(machines) == ["the first machine", describe(host())]
    assert machines["the first machine"]["steps"] == 10 and machines[describe(host())]["steps"] == 20
    assert all(entry["seconds"] >= 0 for entry in machines.values())


def test_the_fused_optimizer_takes_the_parameter_by_parameter_step_up_to_rounding():
    """`make_optimizer` fuses AdamW on float32 CPU parameters (a measured speed-up); its update is AdamW's."""
    from ppsmm.training import make_optimizer

    runs = []
    for fused in (True, False):
        model, loss_fn = _problem()
        params = list(model.parameters())
        opt = make_optimizer(params, 1e-2, 1e-4) if fused else torch.optim.AdamW(params, lr=1e-2,
                                                                                  weight_decay=1e-4)
        assert bool(opt.defaults.get("fused")) == fused
        for step in range(20):
            loss, _ = loss_fn(step, torch.Generator().manual_seed(step))
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        runs.append(torch.cat([p.detach().flatten() for p in params]))
    assert torch.allclose(runs[0], runs[1], rtol=1e-5, atol=1e-6)
    assert not make_optimizer([torch.nn.Parameter(torch.ones(2, dtype=torch.float64))], 1e-3, 0.0).defaults.get("fused")
