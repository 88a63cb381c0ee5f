"""Data-parallel training (`ppsmm.distributed`): two gloo ranks on CPU, each taking its slice of the same global
batch, end at the weights one process reaches with the whole batch; a DDP run killed mid-way resumes to them."""
from __future__ import annotations

import os
import signal
import socket
import time
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from ppsmm import distributed, flow
from ppsmm.checkpoint import load_tensors, read_json, save_tensors
from ppsmm.models.action_expert import ExpertConfig
from ppsmm.models.flow_policy import FlowPolicy, PolicyConfig
from ppsmm.specs import ActionSpec, SensorSpec
from ppsmm.training import TrainConfig, train

SPECS = {"state/ee": SensorSpec("state", (7,), "float32", 15.0)}
GLOBAL_BATCH = 8
CFG = TrainConfig(steps=12, batch_size=GLOBAL_BATCH, lr=3e-3, warmup=2, checkpoint_every=3, log_every=3, bf16=False)


def _proxy() -> FlowPolicy:
    torch.manual_seed(0)
    return FlowPolicy(SPECS, ActionSpec(), PolicyConfig(token_dim=16, expert=ExpertConfig(width=16, depth=1, heads=2)))


def _flow_matching_loss(policy: FlowPolicy, delay: float = 0.0):
    """Eq. 6 on fixed synthetic demos: the whole global batch is drawn, then each rank keeps its rows (`shard`)."""
    g = torch.Generator().manual_seed(1)
    states, actions = torch.randn(32, 7, generator=g), torch.randn(32, 15, 4, generator=g)

    def loss_fn(step: int, g: torch.Generator):
        time.sleep(delay)  # lets the kill test catch a run between checkpoints
        idx = torch.randint(0, len(states), (GLOBAL_BATCH,), generator=g)
        eps = torch.randn(GLOBAL_BATCH, 15, 4, generator=g)
        k = flow.sample_time(GLOBAL_BATCH, g)
        idx, eps, k = distributed.shard(idx), distributed.shard(eps), distributed.shard(k)
        a = actions[idx]
        pred = policy.velocity(flow.noise_actions(a, eps, k), k, policy.condition({"state/ee": states[idx]}))
        return (pred - flow.velocity_target(a, eps)).pow(2).mean(), {}

    return loss_fn


def _rank(rank: int, world: int, port: int, out: str, delay: float) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank), OMP_NUM_THREADS="1")
    torch.set_num_threads(1)
    joined = distributed.init("cpu")
    assert (joined.rank, joined.size, joined.device.type) == (rank, world, "cpu")
    policy = _proxy()
    train(policy, _flow_matching_loss(policy, delay), CFG, Path(out))
    save_tensors(Path(out) / f"final-rank{rank}.safetensors", policy.state_dict())
    distributed.shutdown()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(out: Path, delay: float = 0.0, world: int = 2):
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_rank, args=(r, world, port, str(out), delay)) for port in [_free_port()]
             for r in range(world)]
    for p in procs:
        p.start()
    return procs


def _join(procs, timeout: float = 120.0) -> None:
    for p in procs:
        p.join(timeout)
        assert p.exitcode == 0, f"rank exited with {p.exitcode}"


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    """One process, the whole global batch."""
    out = tmp_path_factory.mktemp("single")
    policy = _proxy()
    train(policy, _flow_matching_loss(policy), CFG, out)
    return {k: v.clone() for k, v in policy.state_dict().items()}


def _without_key_bias(name: str, value: torch.Tensor) -> torch.Tensor:
    """Attention's key bias has a gradient of exactly zero in exact arithmetic (softmax ignores a constant shift of
    the scores), so what it gets is rounding noise, which AdamW normalises into full-size steps: it differs between
    any two summation orders, one process or two. Its rows (the middle third of `in_proj_bias`) are left out."""
    if not name.endswith("in_proj_bias"):
        return value
    third = len(value) // 3
    return torch.cat([value[:third], value[2 * third:]])


def _assert_close(expected: dict, path: Path) -> None:
    got = load_tensors(path)
    assert set(got) == set(expected)
    for name, value in expected.items():
        torch.testing.assert_close(_without_key_bias(name, got[name]), _without_key_bias(name, value), rtol=1e-4,
                                   atol=1e-5, msg=name)


def test_two_gloo_ranks_match_one_process_and_only_rank0_writes(single, tmp_path):
    _join(_start(tmp_path))
    _assert_close(single, tmp_path / "final-rank0.safetensors")
    _assert_close(single, tmp_path / "final-rank1.safetensors")  # the ranks never drift apart
    assert read_json(tmp_path / "progress.json")["step"] == CFG.steps
    assert (tmp_path / "losses.jsonl").read_text().count("\n") == CFG.steps // CFG.log_every  # one writer


def test_killed_ddp_run_resumes_to_the_same_weights(single, tmp_path):
    procs = _start(tmp_path, delay=0.3)
    deadline = time.time() + 120
    while time.time() < deadline:  # kill -9 both ranks once a checkpoint mid-way exists
        if (tmp_path / "progress.json").exists() and 3 <= read_json(tmp_path / "progress.json")["step"] < 9:
            break
        time.sleep(0.05)
    for p in procs:
        os.kill(p.pid, signal.SIGKILL)
        p.join()
    killed_at = read_json(tmp_path / "progress.json")["step"]
    assert 3 <= killed_at < CFG.steps
    _join(_start(tmp_path))
    assert read_json(tmp_path / "progress.json")["step"] == CFG.steps
    _assert_close(single, tmp_path / "final-rank0.safetensors")


def test_shard_is_the_identity_alone_and_ddp_outside_torchrun_is_a_clear_error(monkeypatch):
    batch = torch.arange(6)
    assert distributed.shard(batch) is batch and distributed.current() is None
    for name in distributed.TORCHRUN_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    with pytest.raises(ValueError, match="torchrun"):
        distributed.init("cpu")


@pytest.mark.slow
def test_torchrun_trains_a_method_through_the_cli_like_one_process(tiny_base, phone_demos, tmp_path):
    """`torchrun --nproc_per_node 2 -m ppsmm.commands.train ...` against `ppsmm train ...` on tiny settings."""
    import subprocess
    import sys

    from ppsmm.cli import main

    args = ["--task", "phone", "--method", "specialist", "--data", str(phone_demos), "--base", str(tiny_base),
            "--steps", "3", "--set", "train.batch_size=4", "--set", "train.bf16=false"]
    assert main(["train", *args, "--out", str(tmp_path / "one")]) == 0
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                    "--master_port", str(_free_port()), "-m", "ppsmm.commands.train", *args,
                    "--out", str(tmp_path / "two")], check=True, env=env, timeout=600)
    one, two = (read_json(tmp_path / d / "run.json") for d in ("one", "two"))
    assert two["ranks"] == 2 and "ranks" not in one
    weights = sorted((tmp_path / "one").rglob("model/*.safetensors"))
    assert weights, "the single-process run saved no model weights"
    for path in weights:
        _assert_close(load_tensors(path), tmp_path / "two" / path.relative_to(tmp_path / "one"))


def _state_demos(n: int, g: torch.Generator):
    """Two in-memory episodes of `n // 2` frames: a random state and action per frame."""
    from ppsmm.data import DemoData

    return DemoData({"state/ee": torch.randn(n, 7, generator=g).numpy()}, torch.randn(n, 4, generator=g).numpy(),
                    (torch.arange(n) // (n // 2)).numpy(), (torch.arange(n) % (n // 2)).numpy(),
                    {"task": "t", "fps": 15, "sensor_specs": {k: v.to_dict() for k, v in SPECS.items()},
                     "episodes": [{"success": True, "instruction": "x"}] * 2})


@pytest.mark.parametrize("rank", [0, 1])
def test_the_methods_losses_take_their_rank_slice_of_the_global_batch(monkeypatch, rank):
    """PPS's stage-2 loss (and every method built on it) draws the whole global batch, then keeps this rank's rows:
    the two ranks' rows together are one process's batch."""
    from ppsmm.methods.shared import flow_matching_loss
    from ppsmm.models.flow_policy import ActionNormalizer

    n, g = 40, torch.Generator().manual_seed(0)
    data = _state_demos(n, g)
    policy, seen = _proxy(), []
    original = policy.condition
    monkeypatch.setattr(policy, "condition", lambda obs, *a: (seen.append(obs["state/ee"]), original(obs, *a))[1])
    loss = flow_matching_loss(policy, data, GLOBAL_BATCH, ActionNormalizer(torch.zeros(4), torch.ones(4)))
    loss(0, torch.Generator().manual_seed(3))
    whole = seen.pop()
    monkeypatch.setattr(distributed, "current", lambda: distributed.World(rank, 2, torch.device("cpu")))
    loss(0, torch.Generator().manual_seed(3))
    half = GLOBAL_BATCH // 2
    assert torch.equal(seen.pop(), whole[rank * half:(rank + 1) * half])


@pytest.mark.parametrize("rank", [0, 1])
def test_the_residual_loss_takes_its_rank_slice_too(monkeypatch, rank):
    from ppsmm.methods.residual.policy import ResidualPolicy, residual_loss
    from ppsmm.models.flow_policy import ActionNormalizer

    n, g = 40, torch.Generator().manual_seed(0)
    data = _state_demos(n, g)
    policy, seen = ResidualPolicy(_proxy()), []
    original = policy.condition
    monkeypatch.setattr(policy, "condition", lambda obs, chunk: (seen.append((obs["state/ee"], chunk)),
                                                                 original(obs, chunk))[1])
    loss = residual_loss(policy, data, torch.randn(n, 15, 4, generator=g), GLOBAL_BATCH,
                         ActionNormalizer(torch.zeros(4), torch.ones(4)))
    loss(0, torch.Generator().manual_seed(3))
    whole = seen.pop()
    monkeypatch.setattr(distributed, "current", lambda: distributed.World(rank, 2, torch.device("cpu")))
    loss(0, torch.Generator().manual_seed(3))
    half, part = GLOBAL_BATCH // 2, seen.pop()
    rows = slice(rank * half, (rank + 1) * half)
    assert torch.equal(part[0], whole[0][rows]) and torch.equal(part[1], whole[1][rows])
