"""Where the trainable networks live: every method trains on `RunContext.device` and its loaded policy runs where
the base runs (actions always CPU numpy); the device is not part of a run's key; frozen-feature caches made on a GPU
never mix with the CPU's. The CUDA-only tests (skipped with a reason on a machine without a GPU) train a tiny PPS on
cuda and compare it, and a steered chunk on cuda, with the same on the CPU."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from ppsmm.bases import LocalBase
from ppsmm.data import load_dataset
from ppsmm.methods import RunContext, load_method_policy, train_run
from ppsmm.methods import shared
from ppsmm.methods.dsrl import method as dsrl_method
from ppsmm.registry import METHODS
from ppsmm.methods.pps.config import PPSConfig
from ppsmm.methods.run_record import train_key
from ppsmm.training import TrainConfig

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="needs a CUDA GPU; this machine has none")
DEVICES = ["cpu", pytest.param("cuda", marks=needs_cuda)]
TINY = TrainConfig(steps=2, batch_size=4, warmup=1, checkpoint_every=1, log_every=1, bf16=False, seed=3)
TRAINED = [name for name in METHODS.names() if METHODS.get(name).needs_training]


@pytest.fixture(scope="module")
def demos(phone_demos):
    return load_dataset(phone_demos)


def parameter_devices(module: nn.Module) -> set[torch.device]:
    return {p.device for p in module.parameters()}


def policy_networks(policy: object) -> dict[str, nn.Module]:
    """The networks a loaded ChunkPolicy holds itself (its attributes), not the base's or its normaliser (which
    maps the CPU chunk to physical actions on the CPU by design)."""
    return {name: value for name, value in vars(policy).items()
            if isinstance(value, nn.Module) and name != "normalizer"}


@pytest.fixture()
def trained_devices(monkeypatch):
    """Records the parameter devices of every module the methods' training loops are given (the real loops run)."""
    seen: list[set[torch.device]] = []

    def watch(loop):
        def run(model, *args, **kwargs):
            seen.append(parameter_devices(model))
            return loop(model, *args, **kwargs)
        return run

    monkeypatch.setattr(shared, "train", watch(shared.train))
    monkeypatch.setattr(dsrl_method, "train_dsrl", watch(dsrl_method.train_dsrl))
    return seen


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", TRAINED)
def test_every_method_trains_and_loads_on_the_context_device(tiny_base, demos, tmp_path, trained_devices, name,
                                                            device):
    device = torch.device(device)
    base = LocalBase(tiny_base, bf16=False).to(device)
    ctx = RunContext("phone", demos, base, tmp_path, TINY, device=device)
    train_run(name, ctx, {"instruction": demos.instruction})
    assert trained_devices and all(d == {device} for d in trained_devices), trained_devices
    policy = load_method_policy(METHODS.get(name)(), tmp_path, base, demos.instruction, steering_strength=0.4)
    networks = policy_networks(policy)
    assert networks, f"{name}: the loaded policy holds no network of its own"
    for what, module in networks.items():
        assert parameter_devices(module) == {device}, f"{name}.{what}: {parameter_devices(module)}"
    spec = base.action_spec
    noise = torch.randn(2, spec.horizon, spec.dim, generator=torch.Generator().manual_seed(0))
    actions = policy.act(demos.observation(np.arange(2)), noise)
    assert isinstance(actions, np.ndarray) and actions.dtype == np.float32 and actions.shape == tuple(noise.shape)


def test_the_device_is_not_part_of_the_run_key(tiny_base, demos, tmp_path):
    base = LocalBase(tiny_base, bf16=False)
    on = {d: RunContext("phone", demos, base, tmp_path, TINY, device=torch.device(d)) for d in ("cpu", "cuda:1")}
    assert RunContext("phone", demos, base, tmp_path, TINY).device == torch.device("cpu")  # the default
    assert train_key("pps", on["cpu"], PPSConfig()) == train_key("pps", on["cuda:1"], PPSConfig())


def test_a_gpu_feature_cache_is_kept_apart_from_the_cpu_one(tmp_path):
    """CPU caches keep the names they always had; a cuda cache carries its device, and neither removes the other
    as stale (their float16 maps differ by rounding, so a CPU run must never read a GPU one)."""
    from ppsmm.feature_cache import _cache_file, _stale_caches

    cpu, cuda = _cache_file(tmp_path, "rgb/front", "0123456789abcdef"), _cache_file(tmp_path, "rgb/front",
                                                                                      "fedcba9876543210", "cuda")
    assert cpu.name == "rgb-features-rgb-front-0123456789abcdef.safetensors"
    assert cuda.name == "rgb-features-rgb-front-cuda-fedcba9876543210.safetensors"
    old_cpu = _cache_file(tmp_path, "rgb/front", "aaaaaaaaaaaaaaaa")
    wrist = _cache_file(tmp_path, "rgb/wrist", "bbbbbbbbbbbbbbbb")
    cpu.parent.mkdir(parents=True)
    for path in (cpu, cuda, old_cpu, wrist):
        path.write_bytes(b"")
    assert _stale_caches(cpu, "rgb/front", "") == [old_cpu]
    assert sorted(_stale_caches(cuda, "rgb/front", "cuda")) == []


# ----- CUDA only: a tiny PPS trained and steered on the GPU against the same on the CPU

def _trained_pps(tiny_base, demos, run_dir: Path, device: str):
    base = LocalBase(tiny_base, bf16=False).to(device)
    train_run("pps", RunContext("phone", demos, base, run_dir, TINY, device=torch.device(device)),
              {"instruction": demos.instruction})
    return base


def _steered_chunk(base, run_dir: Path, demos) -> np.ndarray:
    policy = load_method_policy(METHODS.get("pps")(), run_dir, base, demos.instruction, steering_strength=0.4)
    spec = base.action_spec
    noise = torch.randn(2, spec.horizon, spec.dim, generator=torch.Generator().manual_seed(0))
    return policy.act(demos.observation(np.arange(2)), noise)


@needs_cuda
def test_pps_trained_on_cuda_matches_the_cpu_to_a_loose_tolerance(tiny_base, demos, tmp_path):
    from ppsmm.checkpoint import load_tensors

    _trained_pps(tiny_base, demos, tmp_path / "cpu", "cpu")
    _trained_pps(tiny_base, demos, tmp_path / "cuda", "cuda")
    for stage in ("reference", "task"):
        on_cpu, on_cuda = (load_tensors(tmp_path / d / stage / "model" / "model.safetensors") for d in ("cpu", "cuda"))
        assert all(t.device.type == "cpu" for t in on_cuda.values())  # saved from the GPU as CPU tensors
        for name, value in on_cpu.items():  # 2 AdamW steps: differences are float summation order, amplified
            torch.testing.assert_close(on_cuda[name], value, rtol=0.05, atol=5e-3, msg=f"{stage}.{name}")


@needs_cuda
def test_a_steered_chunk_on_cuda_matches_the_same_run_on_the_cpu(tiny_base, demos, tmp_path):
    """The same trained run loaded beside a base on cuda (proxies follow it) and on the CPU: bf16 autocast in the
    proxies' encoders and, from batch 16, their paired expert, so a loose tolerance."""
    cpu_base = _trained_pps(tiny_base, demos, tmp_path, "cpu")
    on_cpu = _steered_chunk(cpu_base, tmp_path, demos)
    on_cuda = _steered_chunk(LocalBase(tiny_base, bf16=False).to("cuda"), tmp_path, demos)
    assert on_cuda.dtype == np.float32 and on_cuda.shape == on_cpu.shape
    np.testing.assert_allclose(on_cuda, on_cpu, rtol=0.05, atol=0.05)


@needs_cuda
def test_the_in_process_bench_runs_its_base_and_proxies_on_the_device(tiny_base, tmp_path):
    from ppsmm.bench.config import BenchConfig
    from ppsmm.bench.runner import Bench
    from ppsmm.precision import module_device

    bench = Bench(BenchConfig(), tmp_path, tiny_base, device="cuda")
    assert module_device(bench.base.policy).type == "cuda"
