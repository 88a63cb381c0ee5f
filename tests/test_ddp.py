"""Data-parallel training (`ppsmm.distributed`): two gloo ranks on CPU, each taking its slice of the same global
batch, end at the weights one process reaches with the whole batch; a DDP run killed mid-way resumes to them.
DSRL's own loop does the same, and a method trained through `train_run` on two ranks has its `run.json` written by
rank 0 alone."""
from __future__ import annotations

import contextlib
import json
import os
import pathlib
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


def _join_group(rank: int, world: int, port: int) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank), OMP_NUM_THREADS="1")
    torch.set_num_threads(1)
    joined = distributed.init("cpu")
    assert (joined.rank, joined.size, joined.device.type) == (rank, world, "cpu")


def _rank(rank: int, world: int, port: int, out: str, delay: float) -> None:
    _join_group(rank, world, port)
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


def test_killed_ddp_run_resumes_to_the_same_weights_as_one_process_and_only_rank0_writes(single, tmp_path):
    """Two gloo ranks, killed mid-way and resumed (one start of two ranks fewer than testing both apart)."""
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
    _assert_close(single, tmp_path / "final-rank1.safetensors")  # the ranks never drift apart
    assert (tmp_path / "losses.jsonl").read_text().count("\n") == CFG.steps // CFG.log_every  # one writer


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

    # Unaugmented: under torchrun each rank augments its own rows, so augmented draws differ from one process's.
    args = ["--task", "phone", "--method", "specialist", "--data", str(phone_demos), "--base", str(tiny_base),
            "--steps", "3", "--set", "train.batch_size=4", "--set", "train.bf16=false", "--set", "augment.enabled=false"]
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
    monkeypatch.setattr(distributed, "mean_over_ranks", lambda v: v)  # no process group: the rank's own count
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
    monkeypatch.setattr(distributed, "mean_over_ranks", lambda v: v)  # no process group: the rank's own count
    loss(0, torch.Generator().manual_seed(3))
    half, part = GLOBAL_BATCH // 2, seen.pop()
    rows = slice(rank * half, (rank + 1) * half)
    assert torch.equal(part[0], whole[0][rows]) and torch.equal(part[1], whole[1][rows])


# ----- DSRL's own loop, and run.json through `train_run`, on two ranks

TINY_POLICY = PolicyConfig(token_dim=16, expert=ExpertConfig(width=16, depth=1, heads=2))
DSRL_STEPS = 6
RUN_CFG = TrainConfig(steps=4, batch_size=GLOBAL_BATCH, lr=3e-3, warmup=1, checkpoint_every=2, log_every=2,
                      bf16=False)


def _base_checkpoint(path: Path) -> Path:
    """A real base checkpoint: a tiny state-only FlowPolicy saved as `ppsmm pretrain-base` saves the base."""
    from ppsmm.models.flow_policy import ActionNormalizer
    from ppsmm.policy_io import save_policy

    save_policy(path, _proxy(), ActionNormalizer(torch.zeros(4), torch.ones(4)))
    return path


def _dsrl(out: Path, base_dir: Path):
    """DSRL's offline loop on fixed synthetic transitions against the tiny base (no augmentation, fp32)."""
    from ppsmm.bases import LocalBase
    from ppsmm.methods.dsrl.data import Transitions
    from ppsmm.methods.dsrl.nets import DSRLAgent, NetConfig
    from ppsmm.methods.dsrl.train import BaseDecoder, RLConfig, train_dsrl

    n, g = 24, torch.Generator().manual_seed(2)
    obs, after = ({"state/ee": torch.randn(n, 7, generator=g).numpy()} for _ in range(2))
    reward, done = ((torch.rand(n, generator=g) < p).float().numpy() for p in (0.3, 0.2))
    tr = Transitions(obs, after, torch.randn(n, 15, 4, generator=g).numpy(), reward, done)
    decode = BaseDecoder(LocalBase(base_dir, bf16=False), tr, "x")
    torch.manual_seed(0)  # initial weights, and the actor's draws from torch's global generator: alike on every rank
    agent = DSRLAgent(SPECS, TINY_POLICY, ActionSpec(), NetConfig(hidden=32))
    train_dsrl(agent, decode, tr, DSRL_STEPS, GLOBAL_BATCH, 1e-3, RLConfig(), out / "losses.jsonl", seed=1, bf16=False)
    return agent


def _specialist(out: Path, base_dir: Path) -> dict:
    """`train_run` of the Specialist on in-memory demos against the tiny base; returns the run.json it left."""
    from ppsmm.augment import NO_AUGMENTATION
    from ppsmm.bases import LocalBase
    from ppsmm.methods import RunContext, train_run

    data = _state_demos(40, torch.Generator().manual_seed(0))
    # Unaugmented: each rank augments its own rows from the step's generator, so augmented draws differ by rank.
    ctx = RunContext("t", data, LocalBase(base_dir, bf16=False), out, RUN_CFG, proxy=TINY_POLICY,
                     augment=NO_AUGMENTATION)
    train_run("specialist", ctx, {"instruction": data.instruction})
    return read_json(out / "run.json")


@contextlib.contextmanager
def _no_writes():
    """Within: a file written through ppsmm's atomic writer (run.json, weights, configs) or opened for writing
    with `Path.open` (logs) raises, so a rank other than 0 that writes fails its job."""
    from ppsmm import checkpoint

    atomic, opener = checkpoint.atomic_write_bytes, pathlib.Path.open

    def refuse(path, *args, **kwargs):
        raise AssertionError(f"rank 1 wrote {path}")

    def read_only(self, mode="r", *args, **kwargs):
        if any(c in mode for c in "wax+"):
            refuse(self)
        return opener(self, mode, *args, **kwargs)

    checkpoint.atomic_write_bytes, pathlib.Path.open = refuse, read_only
    try:
        yield
    finally:
        checkpoint.atomic_write_bytes, pathlib.Path.open = atomic, opener


def _job_rank(rank: int, world: int, port: int, job: str, out: str, base_dir: str) -> None:
    _join_group(rank, world, port)
    with _no_writes() if rank != 0 else contextlib.nullcontext():
        if job == "dsrl":
            state = _dsrl(Path(out), Path(base_dir)).state_dict()
        else:
            info = _specialist(Path(out), Path(base_dir))
            assert info["status"] == "done" and info["fingerprint"], info  # every rank reads rank 0's record
    if job == "dsrl":
        save_tensors(Path(out) / f"final-rank{rank}.safetensors", state)
    distributed.shutdown()


def _run_job(job: str, out: Path, base_dir: Path, world: int = 2) -> None:
    ctx = mp.get_context("spawn")
    port = _free_port()
    procs = [ctx.Process(target=_job_rank, args=(r, world, port, job, str(out), str(base_dir))) for r in range(world)]
    for p in procs:
        p.start()
    _join(procs)


def test_dsrl_on_two_gloo_ranks_matches_one_process_and_only_rank0_logs(tmp_path):
    base_dir = _base_checkpoint(tmp_path / "base")
    single = {k: v.clone() for k, v in _dsrl(tmp_path / "one", base_dir).state_dict().items()}
    _run_job("dsrl", tmp_path / "two", base_dir)
    _assert_close(single, tmp_path / "two" / "final-rank0.safetensors")
    _assert_close(single, tmp_path / "two" / "final-rank1.safetensors")
    one, two = ((tmp_path / d / "losses.jsonl").read_text().splitlines() for d in ("one", "two"))
    assert len(two) == len(one) == DSRL_STEPS
    for a, b in zip(one, two):  # rank 0 logs the global batch's losses: the ranks' means
        a, b = json.loads(a), json.loads(b)
        assert a.keys() == b.keys() and all(abs(a[k] - b[k]) <= 1e-4 * (1 + abs(a[k])) for k in a), (a, b)


def test_train_run_on_two_gloo_ranks_writes_run_json_on_rank0_only(tmp_path):
    """Rank 1 may not write any file (it raises if it does); both ranks end reading the finished run.json, and the
    weights are one process's."""
    base_dir = _base_checkpoint(tmp_path / "base")
    one = _specialist(tmp_path / "one", base_dir)
    _run_job("specialist", tmp_path / "two", base_dir)
    two = read_json(tmp_path / "two" / "run.json")
    assert two["status"] == one["status"] == "done" and two["key"] == one["key"]
    for path in sorted((tmp_path / "one").rglob("model/*.safetensors")):
        _assert_close(load_tensors(path), tmp_path / "two" / path.relative_to(tmp_path / "one"))
