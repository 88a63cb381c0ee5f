"""The DSRL baseline, offline noise-aliased variant (Wagenmaker et al. 2025; paper Sec. 5, App. "Training
Hyperparameters"; docs/design.md section 1): a latent-noise policy over the frozen base's initial noise, with the
extra modality, trained by offline RL on the demos plus labelled base rollouts.

Authors' prescriptions that override ctx.train: at most 1,000 steps (`min(ctx.train.steps, RLConfig.max_steps)`,
so the bench's 20,000-step budget trains DSRL for 1,000), keeping the last checkpoint before the critic loss
diverges; DSRL-NA's constants (`ppsmm.methods.dsrl.nets`). Same data, batch size and student augmentation
(`ctx.augment`, of the networks' observations) as one PPS stage otherwise; its learning rate is
`ctx.train.lr_for("dsrl")`.
"""
from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppsmm import distributed
from ppsmm.methods.run_record import finished_stage, weight_digests
from ppsmm.bases.interface import BasePolicy
from ppsmm.checkpoint import load_state, read_json, record_timing, save_tensors, write_json
from ppsmm.fusion import to_tensors
from ppsmm.methods.common import LoadOptions, Method, RunContext
from ppsmm.methods.dsrl.data import (ROLLOUT_SEED_START, Transitions, concat, demo_transitions, load_transitions,
                                     rollout_transitions, save_transitions)
from ppsmm.methods.dsrl.nets import DSRLAgent, NetConfig
from ppsmm.methods.dsrl.train import BaseDecoder, RLConfig, train_dsrl
from ppsmm.models.flow_policy import PolicyConfig
from ppsmm.policies import BaseAlone, ChunkPolicy, Obs, policy_device
from ppsmm.registry import METHODS
from ppsmm.specs import ActionSpec, SensorSpec, SpecError, spec_from_dict
from ppsmm.envs import make_task

STAGE, ROLLOUTS = "dsrl", "rollouts.npz"
NOISE_MODES = ("sample", "mean", "identity")


@dataclass(frozen=True)
class DSRLConfig:
    """Attributes: rollouts (base rollouts to collect; None: as many as demo episodes), task_overrides (options of
    the rollout task, e.g. {"max_steps": 16} in tests), nets, rl."""

    rollouts: int | None = None
    task_overrides: dict[str, Any] = field(default_factory=dict)
    nets: NetConfig = NetConfig()
    rl: RLConfig = RLConfig()


def offline_data(ctx: RunContext, config: DSRLConfig) -> Transitions:
    """Demo transitions plus K base rollouts (seeds 500,000+), the rollouts collected once into `run_dir` (under
    torchrun by rank 0, the other ranks reading them)."""
    keys, spec = sorted(ctx.proxy_specs()), ctx.base.action_spec
    path = ctx.run_dir / ROLLOUTS
    distributed.writer_first(lambda: _collect_rollouts(ctx, config, path, keys))
    demos = demo_transitions(ctx.data, keys, spec.horizon, spec.execute_steps, ctx.normalizer)
    return concat([demos, load_transitions(path)])


def _collect_rollouts(ctx: RunContext, config: DSRLConfig, path: Path, keys: list[str]) -> None:
    """The base's labelled rollouts into `path`, unless it exists."""
    if not path.exists():
        count = config.rollouts if config.rollouts is not None else ctx.data.num_episodes
        seeds = range(ROLLOUT_SEED_START, ROLLOUT_SEED_START + count)
        make_env = functools.partial(make_task, ctx.task, **config.task_overrides)
        policy = BaseAlone(ctx.base, ctx.data.instruction)
        start = time.time()
        save_transitions(path, rollout_transitions(make_env, policy, seeds, keys, ctx.normalizer))
        record_timing(ctx.run_dir, "base_rollouts", time.time() - start)


def build_agent(specs: dict[str, SensorSpec], proxy: PolicyConfig, action: ActionSpec, nets: NetConfig) -> DSRLAgent:
    return DSRLAgent(specs, proxy, action, nets)


@METHODS.register("dsrl")
class DSRL(Method):
    """DSRL (offline noise-aliased): a latent-noise actor on Q^W, distilled from a TD critic Q^A, steering the base."""

    stages = (STAGE,)

    Config = DSRLConfig

    def train(self, ctx: RunContext) -> None:
        model_dir = ctx.run_dir / STAGE / "model"
        if finished_stage(model_dir):
            return
        data = offline_data(ctx, self.config)
        torch.manual_seed(ctx.train.seed)
        specs = ctx.proxy_specs()
        agent = build_agent(specs, ctx.proxy, ctx.base.action_spec, self.config.nets).to(ctx.device)
        decode = BaseDecoder(ctx.base, data, ctx.data.instruction)
        steps = min(ctx.train.steps, self.config.rl.max_steps)
        lr = ctx.train.lr_for(STAGE)
        result = train_dsrl(agent, decode, data, steps, ctx.train.batch_size, lr, self.config.rl,
                            ctx.run_dir / STAGE / "losses.jsonl", ctx.train.seed, ctx.train.bf16,
                            augmentation=ctx.augment,  # resumes from its last checkpoint in run_dir/dsrl
                            curves=ctx.curves(STAGE))
        seconds = result.pop("seconds")  # the RL loop's own time, over every resumed part
        ctx.stage_seconds[STAGE] = seconds
        if distributed.is_writer():
            self._save(ctx, agent, data, result, steps, lr, seconds)
        distributed.barrier()  # the stage is saved before any rank moves on

    def _save(self, ctx: RunContext, agent: DSRLAgent, data: Transitions, result: dict, steps: int, lr: float,
              seconds: float) -> None:
        """The agent's weights, then its config (written last: it marks the stage done)."""
        specs, model_dir = ctx.proxy_specs(), ctx.run_dir / STAGE / "model"
        save_tensors(model_dir / "agent.safetensors", agent.state_dict())
        write_json(model_dir / "config.json", {
            "format": "ppsmm.dsrl.v1", "specs": {k: s.to_dict() for k, s in specs.items()},
            "proxy": ctx.proxy.to_dict(), "action_spec": vars(ctx.base.action_spec),
            "nets": dataclasses.asdict(self.config.nets), "transitions": len(data),
            "rewarded": int(data.reward.sum()), "trainable": agent.trainable_counts(), **result,
            "meta": {"stage": STAGE, "task": ctx.task, "steps": steps, "lr": lr, "train_seconds": seconds,
                     "paused_seconds": result.get("paused_seconds"), "weights": weight_digests(model_dir)}})

    def load(self, run_dir: Path, base: BasePolicy, instruction: str,
             options: LoadOptions = LoadOptions()) -> ChunkPolicy:
        return NoiseSteered(base, instruction, load_agent(Path(run_dir) / STAGE / "model"), device=options.device)

    def trainable_parameters(self, run_dir: Path) -> dict[str, int]:
        """Encoder, both critics, actor and temperature, as recorded when the agent was saved (not the targets)."""
        config = Path(run_dir) / STAGE / "model" / "config.json"
        return {STAGE: int(read_json(config)["trainable"]["total"])} if config.exists() else {}


def load_agent(model_dir: Path) -> DSRLAgent:
    cfg = read_json(model_dir / "config.json")
    specs = {k: SensorSpec.from_dict(d) for k, d in cfg["specs"].items()}
    agent = build_agent(specs, PolicyConfig.from_dict(cfg["proxy"]), spec_from_dict(ActionSpec, cfg["action_spec"]),
                        NetConfig(**cfg["nets"]))
    load_state(agent, model_dir / "agent.safetensors")
    return agent.eval()


class NoiseSteered(ChunkPolicy):
    """The base's own sampler from the actor's noise `w (B, H, A)`.

    `mode`: "sample" draws `w` reparametrised with the episode noise as the standard-normal draw (DSRL evaluates
    its stochastic policy); "mean" is the deterministic `m tanh(mu(s))`; "identity" passes the episode noise
    through unchanged, which reproduces the base alone. The agent runs on `device` (default: where the base
    runs); the chunk comes back as CPU numpy.
    """

    def __init__(self, base: BasePolicy, instruction: str, agent: DSRLAgent, mode: str = "sample",
                 device: torch.device | str | None = None):
        if mode not in NOISE_MODES:
            raise SpecError(f"dsrl noise mode: expected one of {NOISE_MODES}, got {mode!r}")
        self.device = policy_device(base, device)
        self.base, self.instruction, self.agent, self.mode = base, instruction, agent.to(self.device).eval(), mode
        self.bf16 = False  # the actor runs in fp32 (a few small layers); the base in its own precision
        self.action_spec = base.action_spec

    @torch.no_grad()
    def noise(self, obs: Obs, noise: torch.Tensor) -> torch.Tensor:
        """The base's initial noise for this chunk, `(B, H, A)`."""
        if self.mode == "identity":
            return noise
        features = self.agent.encoder(to_tensors(obs, keys=self.agent.obs_keys))
        if self.mode == "mean":
            return self.agent.actor.mean(features)
        return self.agent.actor.sample(features, noise)[0]

    @torch.no_grad()
    def act(self, obs: Obs, noise: torch.Tensor) -> np.ndarray:
        x = self.base.sample(obs, [self.instruction] * noise.shape[0], self.noise(obs, noise))
        return self.base.to_physical(x.cpu()).numpy()
