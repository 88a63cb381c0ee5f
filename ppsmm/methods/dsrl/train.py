"""DSRL-NA's offline updates (Wagenmaker et al. 2025, "noise aliasing") and the loop that keeps the last
checkpoint before the RL loss diverges (paper App. "Training Hyperparameters": 1,000 steps, last checkpoint
before divergence).

One step on a batch of transitions `(s, a, r, s', done)`:
1. Q^A(s, a) by TD: `y = r + discount (1 - done) min_i Q^A_target(s', base(s', w'))`, `w' ~ pi^W(s')`.
2. Q^W(s, w) distilled from `min_i Q^A(s, base(s, w))`, on `w ~ N(0, I)` and on `w ~ pi^W(s)` (aliasing: Q^W
   learns the value of a noise through the base action it decodes to).
3. The actor maximises `min_i Q^W(s, w) - alpha log pi^W(w | s)` (SAC), alpha tuned to the target entropy.
The base's clean chunks come from its own sampler (`base.velocity_from` on cached observation encodings).
The networks' observations `s` and `s'` are augmented per batch (DrQ's recipe for image-based actor-critics, and
the student augmentation every proxy-architecture method gets); the base's cached encodings never are.

Batches are drawn on the CPU and moved to the agent's device. Under torchrun (`ppsmm.distributed`) every rank
draws the whole global batch and its noises and keeps its slice (`shard`); gradients are averaged over the ranks
before clipping, the logged losses and the divergence test are the ranks' means, and rank 0 alone writes the log.
With augmentation off this is one process's step on the global batch up to float summation order; with it on, each
rank augments its own rows from the step's generator (as the other methods' losses do), so the draws differ.
"""
from __future__ import annotations

import contextlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch
from tqdm import tqdm

from ppsmm import distributed, flow
from ppsmm.augment import NO_AUGMENTATION, AugmentConfig, augment
from ppsmm.bases.interface import BasePolicy
from ppsmm.checkpoint import load_state, load_tensors
from ppsmm.curves import OpenCurves
from ppsmm.methods.dsrl.data import Transitions, batch
from ppsmm.methods.dsrl.nets import DSRLAgent
from ppsmm.precision import autocast
from ppsmm.train_clock import TrainClock
from ppsmm.train_checkpoint import (MANIFEST, optimizer_tensors, read_checkpoint, restore_optimizer,
                                    truncate_log, write_checkpoint)


class BaseDecoder:
    """`base(s, w)`: the base's clean chunk `(B, H, A)` for noise `w` at transition rows, observation encodings
    computed once per row (the base is queried forward only)."""

    def __init__(self, base: BasePolicy, tr: Transitions, instruction: str, chunk: int = 64):
        self.base, self.steps = base, base.schedule.denoising_steps
        keys = list(base.sensor_specs)
        self.context = {"obs": self._encode(tr.obs, keys, instruction, chunk),
                        "next_obs": self._encode(tr.next_obs, keys, instruction, chunk)}

    def _encode(self, obs: dict[str, np.ndarray], keys: list[str], instruction: str, chunk: int) -> torch.Tensor:
        n = len(next(iter(obs.values())))
        parts = []
        for lo in range(0, n, chunk):
            part = self.base.encode({k: obs[k][lo:lo + chunk] for k in keys}, [instruction] * min(chunk, n - lo))
            if not isinstance(part, torch.Tensor):
                raise TypeError(f"dsrl: expected the base's encode() to return a tensor, got {type(part).__name__}")
            parts.append(part)
        return torch.cat(parts)

    @torch.no_grad()
    def __call__(self, which: str, rows: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        context = self.context[which]
        context = context[rows.to(context.device)]
        return flow.sample(lambda x, k: self.base.velocity_from(x, k, context), w.float(), self.steps)


@dataclass(frozen=True)
class RLConfig:
    """Attributes: discount (per chunk transition, DSRL's 0.99), max_steps (the paper's 1,000), checkpoint_every,
    divergence_factor (critic loss above this multiple of its running minimum = diverged), warmup (steps before the
    running minimum counts), smoothing (EMA of the critic loss), loss_floor (a minimum that small is floored)."""

    discount: float = 0.99
    max_steps: int = 1000
    checkpoint_every: int = 50
    divergence_factor: float = 10.0
    warmup: int = 50
    smoothing: float = 0.9
    loss_floor: float = 1e-3


class DivergenceMonitor:
    """Flags divergence: a non-finite critic loss, or its EMA above `factor x` its running minimum after warm-up."""

    def __init__(self, cfg: RLConfig):
        self.cfg, self.ema, self.best, self.steps = cfg, None, math.inf, 0

    def update(self, loss: float) -> bool:
        if not math.isfinite(loss):
            return True
        self.steps += 1
        s = self.cfg.smoothing
        self.ema = loss if self.ema is None else s * self.ema + (1 - s) * loss
        if self.steps <= self.cfg.warmup:
            return False
        self.best = min(self.best, self.ema)
        return self.ema > self.cfg.divergence_factor * max(self.best, self.cfg.loss_floor)

    def state(self) -> dict[str, Any]:
        """JSON-ready: the running minimum is None until warm-up ends (JSON has no infinity)."""
        return {"ema": self.ema, "best": None if math.isinf(self.best) else self.best, "steps": self.steps}

    def restore(self, state: dict[str, Any]) -> None:
        self.ema, self.steps = state["ema"], int(state["steps"])
        self.best = math.inf if state["best"] is None else float(state["best"])


@contextlib.contextmanager
def frozen(module: torch.nn.Module) -> Iterator[None]:
    """Gradients flow through `module` to its inputs but not into its parameters (the actor's Q^W term)."""
    flags = [p.requires_grad for p in module.parameters()]
    for p in module.parameters():
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, flag in zip(module.parameters(), flags):
            p.requires_grad_(flag)


def _features(agent: DSRLAgent, obs: dict, bf16: bool, target: bool = False) -> torch.Tensor:
    encoder = agent.target_encoder if target else agent.encoder
    obs = {k: obs[k] for k in agent.obs_keys}
    with autocast(encoder.device, bf16):  # the run's key says its precision
        return encoder(obs).float()


def _on(b: dict, device: torch.device) -> dict:
    """A batch (`batch`'s layout) with every tensor on `device`."""
    return {k: ({n: t.to(device) for n, t in v.items()} if isinstance(v, dict) else v.to(device))
            for k, v in b.items()}


def _standard_normal(rows: int, shape: tuple[int, ...], generator: torch.Generator | None = None) -> torch.Tensor:
    """This rank's `(rows, *shape)` slice of a standard-normal draw for the whole global batch, on the CPU, from
    `generator` (None: torch's global one, seeded alike on every rank). Alone it is the plain draw `randn_like`
    made before, so a single process draws exactly what it always did."""
    return distributed.shard(torch.randn(rows * distributed.world_size(), *shape, generator=generator))


def augmented(agent: DSRLAgent, b: dict, augmentation: AugmentConfig, g: torch.Generator) -> dict:
    """The batch with the networks' observations `obs` and `next_obs` (`{key: (B, *shape)}`) augmented,
    independently per row and per side; actions, rewards and the base's encodings are untouched."""
    if not augmentation.enabled:
        return b
    out = dict(b)
    for side in ("obs", "next_obs"):
        out[side] = augment({k: b[side][k] for k in agent.obs_keys}, augmentation, g)
    return out


def losses(agent: DSRLAgent, decode: BaseDecoder, b: dict, rows: torch.Tensor, discount: float, bf16: bool,
           g: torch.Generator, augmentation: AugmentConfig = NO_AUGMENTATION) -> dict[str, torch.Tensor]:
    """The DSRL-NA losses of one batch: `td` (Q^A), `distill` (Q^W), `actor`, `temperature`; `q` is the mean target.
    `augmentation` applies to the networks' observations only (`augmented`)."""
    n, device = len(rows), agent.log_alpha.device
    flat = (agent.actor.shape[0] * agent.actor.shape[1],)  # the actor's Gaussian draws one flat vector per row
    b = _on(augmented(agent, b, augmentation, g), device)
    f = _features(agent, b["obs"], bf16)
    fd = f.detach()  # only the TD loss trains the encoder (DrQ convention: actor and Q^W read detached features)
    alpha = agent.log_alpha.exp().detach()
    with torch.no_grad():
        f_next = _features(agent, b["next_obs"], bf16, target=True)
        w_next, _ = agent.actor.sample(f_next, _standard_normal(n, flat))
        q_next = agent.target_q_action(f_next, decode("next_obs", rows, w_next)).min(0).values
        y = b["reward"] + discount * (1 - b["done"]) * q_next
        w_prior = _standard_normal(n, agent.actor.shape, g).to(device)
        w = torch.cat([w_prior, agent.actor.sample(fd, _standard_normal(n, flat))[0]])
        fd2 = torch.cat([fd, fd])
        q_alias = agent.q_action(fd2, decode("obs", torch.cat([rows, rows]), w)).min(0).values
    td = (agent.q_action(f, b["actions"]) - y).pow(2).mean()
    distill = (agent.q_noise(fd2, w) - q_alias).pow(2).mean()
    w_pi, log_pi = agent.actor.sample(fd, _standard_normal(n, flat))
    with frozen(agent.q_noise):
        actor = (alpha * log_pi - agent.q_noise(fd, w_pi).min(0).values).mean()
    temperature = -(agent.log_alpha * (log_pi.detach() + agent.config.target_entropy)).mean()
    return {"td": td, "distill": distill, "actor": actor, "temperature": temperature, "q": y.mean()}


def optimizers(agent: DSRLAgent, lr: float) -> dict[str, torch.optim.Optimizer]:
    critic = [*agent.encoder.parameters(), *agent.q_action.parameters(), *agent.q_noise.parameters()]
    return {"critic": torch.optim.Adam(critic, lr=lr), "actor": torch.optim.Adam(agent.actor.parameters(), lr=lr),
            "temperature": torch.optim.Adam([agent.log_alpha], lr=lr)}


def _step(agent: DSRLAgent, opts: dict[str, torch.optim.Optimizer], out: dict[str, torch.Tensor],
          grad_clip: float) -> None:
    for opt in opts.values():
        opt.zero_grad(set_to_none=True)
    total = out["td"] + out["distill"] + out["actor"] + out["temperature"]
    total.backward()
    if distributed.current() is not None:  # before clipping, as one process with the global batch would clip
        distributed.average_gradients([p for p in agent.parameters() if p.requires_grad], total)
    for group in ("critic", "actor"):
        torch.nn.utils.clip_grad_norm_(_params(opts[group]), grad_clip)
    for opt in opts.values():
        opt.step()
    agent.update_targets()


def _global_stats(out: dict[str, torch.Tensor]) -> dict[str, float]:
    """The logged values of a step and `monitored` (the critic loss the divergence test reads), as floats: this
    process's alone, the ranks' means under torchrun (one all-reduce), so every rank takes the same decision."""
    names = list(out)
    values = torch.stack([out[k].detach().float() for k in names] + [(out["td"] + out["distill"]).detach()])
    if distributed.current() is not None:
        values = distributed.mean_over_ranks(values)
    return {**{k: float(v) for k, v in zip(names, values)}, "monitored": float(values[-1])}


def snapshot(agent: DSRLAgent) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in agent.state_dict().items()}


def _save_checkpoint(out_dir: Path, agent: DSRLAgent, opts: dict[str, torch.optim.Optimizer],
                     monitor: DivergenceMonitor, step: int, steps: int, clock: TrainClock) -> None:
    """Everything step `step + 1` needs: the agent (targets included), the three optimizers' moments, the
    divergence monitor and torch's global generator (the actor's reparametrisation draws come from it); `steps`,
    the run's planned total, is for `ppsmm bench --status`."""
    moments = {f"{name}/{k}": v for name, opt in opts.items()
               for k, v in optimizer_tensors(opt, _params(opt)).items()}
    write_checkpoint(out_dir, {"step": step, "steps": steps, "seconds": clock.seconds,
                               "paused_seconds": round(clock.paused, 1), "monitor": monitor.state()},
                     {"weights": agent.state_dict(), "optimizer": moments, "rng": {"torch": torch.get_rng_state()}})


def _resume(out_dir: Path, agent: DSRLAgent, opts: dict[str, torch.optim.Optimizer], monitor: DivergenceMonitor,
            tidy: bool) -> dict[str, Any]:
    """Load the checkpoint `_save_checkpoint` left in `out_dir`; returns its progress (`step`, `seconds`)."""
    progress, paths = read_checkpoint(out_dir, tidy)
    load_state(agent, paths["weights"])
    moments = load_tensors(paths["optimizer"])
    for name, opt in opts.items():
        prefix = f"{name}/"
        restore_optimizer(opt, _params(opt), {k[len(prefix):]: v for k, v in moments.items() if k.startswith(prefix)})
    torch.set_rng_state(load_tensors(paths["rng"])["torch"])
    monitor.restore(progress["monitor"])
    return progress


def _params(opt: torch.optim.Optimizer) -> list[torch.nn.Parameter]:
    return [p for group in opt.param_groups for p in group["params"]]


def train_dsrl(agent: DSRLAgent, decode: BaseDecoder, tr: Transitions, steps: int, batch_size: int, lr: float,
               cfg: RLConfig, log_path: Path, seed: int = 0, bf16: bool = True, grad_clip: float = 1.0,
               on_step: Callable[[int, dict], None] | None = None,
               augmentation: AugmentConfig = NO_AUGMENTATION, curves: OpenCurves | None = None) -> dict[str, Any]:
    """Run up to `steps` updates; keep the weights of the last healthy checkpoint (every `checkpoint_every` steps,
    and step 0) before the critic loss diverges. `augmentation`: of the networks' observations (`augmented`).
    `curves` (`ppsmm.curves`): opened at the step training starts from, it gets the rows of `log_path` too.

    Each checkpoint is also written to `log_path.parent` (`ppsmm.train_checkpoint.write_checkpoint`: agent, optimizers,
    monitor, generator), so a killed run resumes from its last checkpoint, drawing what an uninterrupted run
    would, with the log rows after it dropped. Returns `{"steps_run", "kept_step", "diverged_at", "seconds",
    "paused_seconds"}` (`seconds`: of training, the resumed parts included, stops left out: `ppsmm.train_clock`)."""
    opts, monitor = optimizers(agent, lr), DivergenceMonitor(cfg)
    out_dir, writer = log_path.parent, distributed.is_writer()
    progress = {"step": 0, "seconds": 0.0}
    distributed.barrier()  # every rank sees the checkpoint a killed run left
    if (out_dir / MANIFEST).exists():
        progress = _resume(out_dir, agent, opts, monitor, tidy=writer)
    if distributed.current() is not None:
        distributed.broadcast_parameters(agent)  # rank 0's weights everywhere, as DDP does
    clock = TrainClock(progress["seconds"], progress.get("paused_seconds", 0.0))
    kept, kept_step, diverged_at, done = snapshot(agent), progress["step"], None, progress["step"]
    if writer:
        out_dir.mkdir(parents=True, exist_ok=True)
        truncate_log(log_path, done)  # a fresh run (done = 0) empties it
    sink = curves(done) if curves is not None and writer and done < steps else None
    with (log_path.open("a") if writer else contextlib.nullcontext()) as log, \
            (contextlib.closing(sink) if sink is not None else contextlib.nullcontext()):
        for step in tqdm(range(done, steps), desc="dsrl", initial=done, total=steps, dynamic_ncols=True,
                         leave=False, disable=not writer):
            g = torch.Generator().manual_seed(seed * 1_000_003 + step)
            rows = distributed.shard(torch.randint(0, len(tr), (batch_size,), generator=g))  # this rank's rows
            out = losses(agent, decode, batch(tr, rows.numpy()), rows, cfg.discount, bf16, g, augmentation)
            if on_step is not None:
                on_step(step, out)  # a test hook (e.g. to inject a NaN loss)
            stats = _global_stats(out)
            if monitor.update(stats.pop("monitored")):
                diverged_at = step + 1  # 1-based, as in losses.jsonl; this step's update is not applied
                break
            _step(agent, opts, out, grad_clip)
            clock.tick()
            done = step + 1
            if log is not None:
                log.write(json.dumps({"step": step + 1, **stats}) + "\n")
                log.flush()
                if sink is not None:
                    sink.write({"step": step + 1, **stats})
            if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == steps:
                kept, kept_step = snapshot(agent), step + 1
                if writer:
                    _save_checkpoint(out_dir, agent, opts, monitor, step + 1, steps, clock)
    agent.load_state_dict(kept)
    return {"steps_run": done, "kept_step": kept_step, "diverged_at": diverged_at, "seconds": clock.seconds,
            "paused_seconds": clock.paused}
