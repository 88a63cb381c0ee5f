"""Data-parallel training across processes (`torchrun --nproc_per_node N -m ppsmm.commands.train ...`).

Every rank runs the same command with the same seeds, so every rank draws the same global batch from the same
per-step generator (`ppsmm.training.step_generator`) and keeps only its own contiguous slice of rows (`shard`).
Gradients are averaged over ranks before clipping, so clipping, AdamW and the learning-rate schedule see what one
process with the whole global batch would see (equal to it up to float summation order). Rank 0 alone writes
checkpoints, snapshots and logs; the others read the same checkpoint on resume.

Why not `torch.nn.parallel.DistributedDataParallel` itself: its reducer is armed by the wrapper's `forward()`, but
our loss functions call the policy's own methods (`condition`, `velocity`) rather than `forward`. We do what its
reducer does, once per step over one flattened bucket: all-reduce the gradients and divide by the world size;
parameters are broadcast from rank 0 at the start as it does. gloo on CPU, nccl on GPU.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Callable, Sequence, TypeVar

import numpy as np
import torch

from ppsmm.precision import resolve_device

T = TypeVar("T", torch.Tensor, np.ndarray)
R = TypeVar("R")
TORCHRUN_VARIABLES = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")
_shard_calls = 0  # how often `shard` split a batch since the last `reset_shard_count` (see `check_sharded`)


@dataclass(frozen=True)
class World:
    """This process's place in the process group: `rank` of `size`, `device` its compute device."""

    rank: int
    size: int
    device: torch.device

    @property
    def is_writer(self) -> bool:
        """Rank 0 writes checkpoints, snapshots and logs."""
        return self.rank == 0


def launched_by_torchrun() -> bool:
    """True when the environment names a process group (torchrun sets RANK, WORLD_SIZE, MASTER_ADDR, ...)."""
    return "WORLD_SIZE" in os.environ and "RANK" in os.environ


def init(device: str | torch.device | None = "auto") -> World:
    """Join the process group torchrun described in the environment (gloo for cpu, nccl for cuda; on cuda each
    rank takes the GPU of its LOCAL_RANK). A clear error when the variables are missing."""
    import torch.distributed as dist

    missing = [v for v in TORCHRUN_VARIABLES if v not in os.environ]
    if missing:
        raise ValueError(f"--ddp: expected the process-group variables {', '.join(TORCHRUN_VARIABLES)} that "
                         f"torchrun sets, got {', '.join(missing)} unset; launch with `torchrun --nproc_per_node N "
                         "-m ppsmm.commands.train ...`")
    resolved = resolve_device(device)
    if resolved.type == "cuda":
        resolved = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
        torch.cuda.set_device(resolved)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if resolved.type == "cuda" else "gloo")
    return World(dist.get_rank(), dist.get_world_size(), resolved)


def current() -> World | None:
    """The process group this process has joined, or None when it trains alone."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return None
    backend = dist.get_backend()
    device = torch.device("cuda", torch.cuda.current_device()) if backend == "nccl" else torch.device("cpu")
    return World(dist.get_rank(), dist.get_world_size(), device)


def is_writer() -> bool:
    """True on the rank that writes files (rank 0), and when training alone."""
    world = current()
    return world is None or world.is_writer


def world_size() -> int:
    """The number of ranks training together (1 alone)."""
    world = current()
    return 1 if world is None else world.size


def shutdown() -> None:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


# ----- the batch: every rank draws the global batch, then keeps its rows

def shard(batch: T) -> T:
    """This rank's contiguous slice of a global batch `(B, ...)` -> `(B / size, ...)`; the batch itself when
    training alone. A loss function calls it on every per-sample tensor it drew (indices, noise, times), after
    drawing the whole global batch, so the ranks' slices together are exactly one process's batch."""
    global _shard_calls
    world = current()
    if world is None:
        return batch
    rows = len(batch)
    if rows % world.size:
        raise ValueError(f"train.batch_size: expected a multiple of the {world.size} ranks (each rank takes an "
                         f"equal slice of the global batch), got {rows}")
    _shard_calls += 1
    per_rank = rows // world.size
    return batch[world.rank * per_rank:(world.rank + 1) * per_rank]


def reset_shard_count() -> None:
    global _shard_calls
    _shard_calls = 0


def check_sharded(world: World) -> None:
    """Warn (on rank 0) when a step's loss function never called `shard`: each rank then computed the whole global
    batch. The result is still exactly one process's (equal gradients, averaged), only not any faster."""
    if _shard_calls == 0 and world.is_writer:
        warnings.warn(f"distributed training on {world.size} ranks: the loss function does not split its batch "
                      "with ppsmm.distributed.shard, so every rank computes the whole global batch (same result, "
                      "no speed-up)", stacklevel=2)


# ----- gradients and parameters

def average_gradients(params: Sequence[torch.nn.Parameter], loss: torch.Tensor) -> float:
    """All-reduce the gradients of `params` (one flattened bucket) and divide by the world size; returns the
    ranks' mean loss, for the log. A parameter without a gradient on this rank contributes zeros."""
    import torch.distributed as dist

    world = current()
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    bucket = torch.cat([g.reshape(-1).float() for g in grads] + [loss.detach().float().reshape(1)])
    dist.all_reduce(bucket)
    bucket /= world.size
    offset = 0
    for p, g in zip(params, grads):
        n = g.numel()
        p.grad = bucket[offset:offset + n].view_as(g).to(g.dtype)
        offset += n
    return float(bucket[-1])


def mean_over_ranks(values: torch.Tensor) -> torch.Tensor:
    """The ranks' mean of `values` (float32, on this rank's communication device: cuda under nccl), returned on
    the device of `values`; `values` itself when training alone. E.g. DSRL's losses, so every rank sees the same
    divergence test and rank 0 logs the global batch's loss."""
    import torch.distributed as dist

    world = current()
    if world is None:
        return values
    bucket = values.detach().float().to(world.device).clone()
    dist.all_reduce(bucket)
    return (bucket / world.size).to(values.device)


def broadcast_parameters(module: torch.nn.Module) -> None:
    """Rank 0's parameters and buffers on every rank (as DistributedDataParallel does at construction)."""
    import torch.distributed as dist

    with torch.no_grad():
        for tensor in (*module.parameters(), *module.buffers()):
            dist.broadcast(tensor.data, src=0)


def barrier() -> None:
    import torch.distributed as dist

    if current() is not None:
        dist.barrier()


def writer_first(compute_or_load: Callable[[], R]) -> R:
    """Run a function that computes a cached file if it is missing and reads it otherwise (the base's
    trajectories, chunks or rollouts of a run): rank 0 first, then, once its file exists, the other ranks, which
    read it. So one rank writes it, and every rank gets the same content. Alone: just the call."""
    world = current()
    if world is None:
        return compute_or_load()
    result = compute_or_load() if world.is_writer else None
    barrier()
    return result if world.is_writer else compute_or_load()
