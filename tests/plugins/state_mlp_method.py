"""A method defined outside ppsmm (the README's "Adding a method" example): behaviour cloning of the whole action
chunk from the robot state by an MLP. `ppsmm train --method state-mlp --plugin state_mlp_method ...`."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ppsmm import METHODS
from ppsmm.checkpoint import load_state, read_json, save_tensors
from ppsmm.layers import mlp
from ppsmm.methods import LoadOptions, Method, RunContext
from ppsmm.methods.shared import action_batch, masked_mse, observation_batch, random_frames, train_stage
from ppsmm.models.flow_policy import ActionNormalizer
from ppsmm.policies import ChunkPolicy

KEY, STAGE = "state/ee", "mlp"


class StateMLPPolicy(ChunkPolicy):
    """`act(obs, noise)`: the MLP's chunk `(B, H, A)` in physical units; the noise is not used."""

    def __init__(self, net: torch.nn.Module, normalizer: ActionNormalizer, action_spec):
        self.net, self.normalizer, self.action_spec = net.eval(), normalizer, action_spec

    @torch.no_grad()
    def act(self, obs, noise: torch.Tensor) -> np.ndarray:
        x = self.net(torch.as_tensor(obs[KEY]).float()).view(noise.shape)
        return self.normalizer.unnormalize(x).numpy()


@dataclass(frozen=True)
class StateMLPConfig:
    """The method's own options: `--set state-mlp.hidden=128`, recorded in the run and part of its key."""

    hidden: int = 64


@METHODS.register("state-mlp")
class StateMLP(Method):
    """State MLP: behaviour cloning of the action chunk from the robot state alone (a plugin example)."""

    Config = StateMLPConfig

    def train(self, ctx: RunContext) -> None:
        spec, inputs = ctx.base.action_spec, ctx.data.sensor_specs[KEY].shape[0]

        def loss(net: torch.nn.Module):
            def loss_fn(step: int, g: torch.Generator):
                idx = random_frames(ctx.data, ctx.train.batch_size, g)
                target, valid = action_batch(ctx.data, idx, spec.horizon, ctx.normalizer)
                pred = net(observation_batch(ctx.data, idx, [KEY])[KEY]).view(target.shape)
                return masked_mse(pred, target, valid), {}
            return loss_fn

        def save(model_dir: Path, net: torch.nn.Module) -> dict:
            save_tensors(model_dir / "mlp.safetensors", net.state_dict())
            return {"inputs": inputs, "hidden": self.config.hidden,
                    "parameters": sum(p.numel() for p in net.parameters()),
                    "action_mean": ctx.normalizer.mean.tolist(), "action_std": ctx.normalizer.std.tolist()}

        build = lambda: mlp(inputs, self.config.hidden, 2, spec.horizon * spec.dim)  # noqa: E731
        train_stage(ctx, STAGE, build, loss, save)

    def load(self, run_dir: Path, base, instruction: str, options: LoadOptions = LoadOptions()) -> ChunkPolicy:
        model_dir = Path(run_dir) / STAGE / "model"
        cfg, spec = read_json(model_dir / "config.json"), base.action_spec
        net = mlp(cfg["inputs"], cfg["hidden"], 2, spec.horizon * spec.dim)
        load_state(net, model_dir / "mlp.safetensors")
        normalizer = ActionNormalizer(torch.tensor(cfg["action_mean"]), torch.tensor(cfg["action_std"]))
        return StateMLPPolicy(net, normalizer, spec)

    def trainable_parameters(self, run_dir: Path) -> dict[str, int]:
        config = Path(run_dir) / STAGE / "model" / "config.json"
        return {STAGE: read_json(config)["parameters"]} if config.exists() else {}
