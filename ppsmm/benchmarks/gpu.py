"""The prepared device check: what the CUDA path computes and costs, in one short run on a GPU machine.

    python -m ppsmm.benchmarks.gpu --out DIR [--device cuda] [--repeats 20] [--batches 1,100]

Needs torch alone (the core's promise), so it runs on an accelerator image without MuJoCo or lerobot: the
policies are built from the sensor shapes the tasks declare (`SPECS`, checked against the tasks in the tests) with
the shipped base's and the proxies' architectures, random weights. It writes `DIR/gpu.json` and prints it:

- `checks`: the same velocities and steered chunks on the device as on the CPU (max abs difference, fp32), and
  the paired proxy expert against two calls on the device. A check out of tolerance makes the exit code 1.
- `train_step_ms`: median ms of one proxy training step (stage 2's flow-matching loss, batch `--train-batch`, 64
  by default) on the device, fp32 and bf16 autocast, for each task's new sensor (the RGB backbones frozen and
  cached, as the bench trains).
- `chunk_ms`: p50 ms of one chunk (encodings + 10 denoising steps) of the base alone and of PPS steering it, at
  each batch size, for the constant schedule and `interval:0.5,1`, with the ratio to the base.

The CPU never needs it; on a CPU (`--device cpu`) it runs the same code, which is how the tests keep it working.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ppsmm import flow
from ppsmm.benchmarks.train_step import FROZEN, cached_bank, fake_bank
from ppsmm.checkpoint import write_json
from ppsmm.models.action_expert import ExpertConfig
from ppsmm.models.flow_policy import ActionNormalizer, FlowPolicy, PolicyConfig
from ppsmm.plugins import load_builtin_encoders
from ppsmm.specs import ActionSpec, SensorSpec

RGB = {"rgb/front": SensorSpec("rgb", (64, 64, 3), "uint8", 15.0), "rgb/wrist": SensorSpec("rgb", (64, 64, 3), "uint8", 15.0),
       "state/ee": SensorSpec("state", (4,), "float32", 15.0)}
SPECS = {"phone": {**RGB, "audio/mics": SensorSpec("audio", (2, 3200), "float32", 15.0)},
         "marble": {**RGB, "pointcloud/front": SensorSpec("pointcloud", (512, 3), "float32", 15.0)}}
"""Each task's sensors as `tasks` declares them on its defaults (tests/test_gpu_check.py holds them equal)."""
# The shipped base's network (ppsmm/assets/base/config.json) without its instruction token: the MiniLM it reads
# is a package the accelerator image lacks; one conditioning token of 19 changes a chunk's cost by about 5%.
BASE = PolicyConfig(token_dim=256, expert=ExpertConfig(width=256, depth=4, heads=8), keys=tuple(RGB))
TOLERANCE = 1e-3  # max abs difference of fp32 velocities / normalised actions across devices and kernels


def _synced(device: torch.device) -> Callable[[], None]:
    return (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)


def _median_ms(call: Callable[[], Any], repeats: int, device: torch.device, warmup: int = 3) -> float:
    sync = _synced(device)
    for _ in range(warmup):
        call()
    sync()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        sync()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def _proxy(task: str, seed: int) -> FlowPolicy:
    torch.manual_seed(seed)
    return FlowPolicy(SPECS[task], ActionSpec(), FROZEN).eval()


def _base_folder(folder: Path) -> Path:
    """A base checkpoint of the shipped base's shape with random weights, loaded through `LocalBase` as any base."""
    from ppsmm.policy_io import save_policy

    torch.manual_seed(0)
    policy = FlowPolicy(RGB, ActionSpec(), BASE)
    save_policy(folder, policy, ActionNormalizer(torch.zeros(4), torch.ones(4)), {"source": "ppsmm.benchmarks.gpu"})
    return folder


def train_step_ms(task: str, device: torch.device, bf16: bool, repeats: int, batch: int = 64,
                  warmup: int = 3) -> float:
    """Median ms of one frozen-backbone proxy step (forward, backward, fused AdamW) on `device`."""
    from ppsmm.precision import autocast
    from ppsmm.training import make_optimizer

    policy = _proxy(task, 0).train()
    bank = {k: v.to(device) for k, v in cached_bank(policy, fake_bank(policy, 256)).items()}
    policy = policy.to(device)
    opt = make_optimizer([p for p in policy.parameters() if p.requires_grad], 3e-4, 1e-4)
    g = torch.Generator().manual_seed(0)
    spec = policy.action_spec

    def step() -> None:
        idx = torch.randint(0, 256, (batch,), generator=g).to(device)
        a = torch.randn(batch, spec.horizon, spec.dim, generator=g).to(device)
        eps, k = torch.randn(a.shape, generator=g).to(device), flow.sample_time(batch, g).to(device)
        with autocast(device, bf16):
            cond = policy.condition({key: v[idx] for key, v in bank.items()})
            v = policy.velocity(flow.noise_actions(a, eps, k), k, cond)
        loss = (v.float() - flow.velocity_target(a, eps)).square().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return _median_ms(step, repeats, device, warmup)


def _steered(base, task: str, device: torch.device, schedule: str, paired: bool = True):
    from ppsmm.methods.pps.policy import Steered

    return Steered(base, "pick", _proxy(task, 1), _proxy(task, 2), 0.4, bf16=False, paired=paired, device=device,
                   schedule=schedule)


def _observation(proxy: FlowPolicy, batch: int) -> dict[str, np.ndarray]:
    """`batch` synthetic observations of every sensor `proxy` reads (its encoders' `fake_input`, seed 3)."""
    return {k: v.cpu().numpy() for k, v in fake_bank(proxy, batch, seed=3).items()}


def checks(base_dir: Path, device: torch.device) -> dict[str, float]:
    """Max abs differences, device against CPU (fp32), for a proxy's velocity, the base's and a steered chunk, and
    the paired expert against two calls on the device."""
    from ppsmm.bases.local import LocalBase

    out: dict[str, float] = {}
    for task in SPECS:
        cpu_proxy, dev_proxy = _proxy(task, 1), _proxy(task, 1).to(device)
        obs = _observation(cpu_proxy, 4)
        noise = torch.randn(4, 15, 4, generator=torch.Generator().manual_seed(5))
        x, k = noise, torch.full((4,), 0.7)
        with torch.no_grad():
            v_cpu = cpu_proxy.velocity(x, k, cpu_proxy.condition(obs))
            v_dev = dev_proxy.velocity(x, k, dev_proxy.condition(obs)).cpu()
        out[f"{task}: proxy velocity, {device.type} vs cpu"] = float((v_cpu - v_dev).abs().max())
        chunks = {}
        for where in ("cpu", device.type):
            base = LocalBase(base_dir).to(where)
            for paired in (True, False):
                chunks[(where, paired)] = _steered(base, task, torch.device(where), "constant", paired).act(obs, noise)
        out[f"{task}: steered chunk, {device.type} vs cpu"] = float(np.abs(chunks[(device.type, True)]
                                                                          - chunks[("cpu", True)]).max())
        out[f"{task}: paired vs two calls on {device.type}"] = float(np.abs(chunks[(device.type, True)]
                                                                           - chunks[(device.type, False)]).max())
    return out


def chunk_ms(base_dir: Path, device: torch.device, batches: tuple[int, ...], repeats: int, warmup: int = 3) -> dict:
    """`{task: {schedule: {batch_B: {base, pps, ratio}}}}` p50 chunk ms on `device`."""
    from ppsmm.bases.local import LocalBase
    from ppsmm.policies import BaseAlone

    base = LocalBase(base_dir).to(device)
    alone = BaseAlone(base, "pick")
    out: dict = {}
    for task in SPECS:
        for schedule in ("constant", "interval:0.5,1"):
            steered, row = _steered(base, task, device, schedule), {}
            for batch in batches:
                obs = _observation(steered.task_proxy, batch)
                noise = torch.randn(batch, 15, 4, generator=torch.Generator().manual_seed(batch))
                t_base = _median_ms(lambda: alone.act(obs, noise), repeats, device, warmup)
                t_pps = _median_ms(lambda: steered.act(obs, noise), repeats, device, warmup)
                row[f"batch_{batch}"] = {"base_ms": round(t_base, 2), "pps_ms": round(t_pps, 2),
                                         "ratio": round(t_pps / t_base, 3)}
            out.setdefault(task, {})[schedule] = row
    return out


def device_line(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{torch.cuda.get_device_name(device)}, torch {torch.__version__}, CUDA {torch.version.cuda}"
    return f"cpu ({torch.get_num_threads()} threads), torch {torch.__version__}"


def run(out_dir: Path, device: torch.device, repeats: int, batches: tuple[int, ...], train_batch: int = 64,
        warmup: int = 3) -> dict:
    load_builtin_encoders()
    with tempfile.TemporaryDirectory() as tmp:
        base_dir = _base_folder(Path(tmp) / "base")
        result = {"device": device_line(device), "tolerance": TOLERANCE, "checks": checks(base_dir, device),
                  "train_batch": train_batch,
                  "train_step_ms": {task: {name: round(train_step_ms(task, device, bf16, repeats, train_batch,
                                                                     warmup), 2)
                                           for name, bf16 in (("fp32", False), ("bf16", True))} for task in SPECS},
                  "chunk_ms": chunk_ms(base_dir, device, batches, repeats, warmup)}
    result["passed"] = all(v <= TOLERANCE for v in result["checks"].values())
    write_json(out_dir / "gpu.json", result)
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True, help="folder for gpu.json")
    p.add_argument("--device", default="cuda", help="cuda, cuda:N or cpu (default: cuda)")
    p.add_argument("--repeats", type=int, default=20, help="timed calls per figure (default: 20)")
    p.add_argument("--batches", default="1,100", help="chunk batch sizes (default: 1,100)")
    p.add_argument("--train-batch", type=int, default=64, help="training step batch size (default: 64, the bench's)")
    p.add_argument("--warmup", type=int, default=3, help="untimed calls before each figure (default: 3)")
    args = p.parse_args(argv)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        p.error(f"--device {args.device}: CUDA is not available on this machine")
    try:
        batches = tuple(int(b) for b in args.batches.split(","))
    except ValueError:
        p.error(f"--batches: expected a comma list of integers, got {args.batches!r}")
    result = run(args.out, device, args.repeats, batches, args.train_batch, args.warmup)
    print(json.dumps(result, indent=2))
    return 0 if result["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
