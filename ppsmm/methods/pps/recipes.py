"""Stage-2 recipes: how far the task proxy may move from the reference it starts as (`pps.task.*`).

The paper's argument (Sec. 4) needs the two proxies to share their error, so that `v_task - v_ref` carries what the
demos and the new sensor add and little else. Measured on our bench (docs/design.md section 6): a task proxy
fine-tuned in full for 20,000 steps drifts far from the reference (held-out cosine 0.81 on Phone, 0.34 on Marble)
and its residual spoils grasps the base makes on its own. A recipe limits that drift:

- `full`: every weight the reference trains is trained again (the paper; the default).
- `pathway`: only the new sensors' encoders and the fusion of the observation tokens (every key's projection and
  the key embeddings) are trained; the action expert and the encoders of the base's own sensors stay the
  reference's, so the task proxy differs from it only through what the new sensor tells.
- `lowrank` (`rank` 8, `alpha` = rank by default): the reference plus a low-rank delta (LoRA, Hu et al. 2022),
  `W + (alpha / rank) B A`, on every linear map of the action expert (input and output layers, time fusion, each
  block's attention in-/out-projections and MLP) and of the token projections; the new sensors' encoders train in
  full, everything else (the base's sensors' encoders, biases, norms, positions, key embeddings) stays the
  reference's. B = 0 at the start, so the task proxy starts as the reference bit for bit. It lies between
  `pathway`, whose frozen expert learned a fourteenth of the full recipe's audio sensitivity
  (results/recipe-validation), and `full`: the expert moves, but along `rank` directions per layer. The delta is
  merged into plain weights whenever the task proxy is saved or snapshotted (`FlowPolicy.saved_state`), so it
  loads as an ordinary FlowPolicy; the stage records how many parameters it trained (`meta.trainable_parameters`).
- an anchor (`anchor > 0`, L2-SP): `anchor / 2 * ||theta - theta_ref||^2` over the trained weights is added to
  the flow-matching loss, pulling the task proxy back towards the reference everywhere the demos do not push
  (not with `lowrank`, whose delta is already held to a low rank).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Iterable

import torch
from torch import nn

from ppsmm.feature_cache import frozen_backbone_ids
from ppsmm.layers import add_low_rank
from ppsmm.models.flow_policy import FlowPolicy
from ppsmm.provenance import KEYED_WHEN_SET

RECIPES = ("full", "pathway", "lowrank")
MAX_RANK = 1024  # the proxies' widest linear map is 512 (the expert's MLP): a rank beyond it adds nothing
LossFn = Callable[[int, torch.Generator], tuple[torch.Tensor, dict]]


@dataclass(frozen=True)
class TaskStageConfig:
    """Attributes:
        recipe: `full`, `pathway` or `lowrank` (module docstring).
        anchor: the L2-SP weight towards the reference (0: none).
        rank: the rank of `lowrank`'s delta per linear map.
        alpha: `lowrank`'s scale numerator, the delta is `(alpha / rank) B A` (None: `rank`, a scale of 1, as
            LoRA-MM's adapters).
    All are keyed only when set, so runs of the default recipe keep their keys. Each field checks its own value
    here; `check` the combination (so `--set` may give them in any order)."""

    recipe: str = field(default="full", metadata={KEYED_WHEN_SET: True})
    anchor: float = field(default=0.0, metadata={KEYED_WHEN_SET: True})
    rank: int = field(default=8, metadata={KEYED_WHEN_SET: True})
    alpha: float | None = field(default=None, metadata={KEYED_WHEN_SET: True})

    def __post_init__(self) -> None:
        if self.recipe not in RECIPES:
            raise ValueError(f"pps.task.recipe: expected one of {', '.join(RECIPES)}, got {self.recipe!r}")
        if isinstance(self.anchor, bool) or not isinstance(self.anchor, (int, float)) or not 0 <= self.anchor < 1e6:
            raise ValueError(f"pps.task.anchor: expected a number >= 0, got {self.anchor!r}")
        if isinstance(self.rank, bool) or not isinstance(self.rank, int) or not 1 <= self.rank <= MAX_RANK:
            raise ValueError(f"pps.task.rank: expected an integer from 1 to {MAX_RANK}, got {self.rank!r}")
        alpha = self.alpha
        if alpha is not None and (isinstance(alpha, bool) or not isinstance(alpha, (int, float))
                                  or not 0 < alpha < 1e6):
            raise ValueError(f"pps.task.alpha: expected a number > 0 (or null: the rank), got {alpha!r}")
        if alpha is not None:  # 16 and 16.0 are one run: one key
            object.__setattr__(self, "alpha", float(alpha))

    def check(self) -> "TaskStageConfig":
        """The checks across fields: `rank` and `alpha` only with `lowrank` (elsewhere they would change the run's
        key and nothing else), and no anchor on a low-rank delta."""
        if self.recipe != "lowrank":
            defaults = {f.name: f.default for f in dataclasses.fields(self)}
            for name in ("rank", "alpha"):
                if getattr(self, name) != defaults[name]:
                    raise ValueError(f"pps.task.{name}: read by pps.task.recipe=lowrank only; expected the default "
                                     f"{defaults[name]} with recipe {self.recipe!r}, got {getattr(self, name)!r}")
        elif self.anchor:
            raise ValueError(f"pps.task.anchor: expected 0 with pps.task.recipe=lowrank (its delta is already held "
                             f"to rank {self.rank}), got {self.anchor!r}")
        return self


def new_sensor_keys(specs: Iterable[str], base_specs: Iterable[str]) -> list[str]:
    """The sensor keys of `specs` the base does not read: what the task proxy sees beyond the base."""
    seen = set(base_specs)
    return [k for k in specs if k not in seen]


def pathway_parameters(policy: FlowPolicy, new_keys: Iterable[str]) -> list[str]:
    """Names of the parameters of the new sensors' encoders and of the token fusion (projections, key
    embeddings): what the `pathway` recipe trains."""
    new = set(new_keys)
    names = []
    for name, _ in policy.named_parameters():
        parts = name.split(".")
        if parts[:2] == ["obs_encoder", "projections"] or parts[:2] == ["obs_encoder", "key_embedding"]:
            names.append(name)
        elif _in_new_encoder(name, new):
            names.append(name)
    return names


def _in_new_encoder(name: str, new_keys: set[str]) -> bool:
    parts = name.split(".")
    return parts[:2] == ["obs_encoder", "encoders"] and len(parts) > 2 and parts[2] in new_keys


def low_rank_targets(policy: FlowPolicy) -> list[tuple[str, nn.Module, str]]:
    """`(module name, module, weight name)` of every linear map `lowrank` adapts: the action expert's `nn.Linear`
    layers (the attention's `out_proj` among them) and its attentions' packed in-projections, and the token
    projections (`nn.Identity` where an encoder's width is the token width, as on Phone: nothing to adapt)."""
    out = []
    for name, module in policy.named_modules():
        if not name.startswith(("expert.", "obs_encoder.projections.")):
            continue
        if isinstance(module, nn.Linear):
            out.append((name, module, "weight"))
        elif isinstance(module, nn.MultiheadAttention):
            if not module._qkv_same_embed_dim:
                raise ValueError(f"pps.task.recipe lowrank: expected {name} to pack q/k/v in one in-projection, "
                                 "got separate ones")
            out.append((name, module, "in_proj_weight"))  # read directly by the attention, never via a Linear
    return out


def add_task_delta(policy: FlowPolicy, new_keys: Iterable[str], rank: int, alpha: float | None = None) -> FlowPolicy:
    """The `lowrank` recipe on `policy` (in place; returns it): every weight frozen but the new sensors' encoders,
    then a rank-`rank` delta on each of `low_rank_targets` (B = 0: `policy` computes what it did, bit for bit)."""
    new = set(new_keys)
    for name, p in policy.named_parameters():  # a frozen backbone (`freeze_backbone`) inside one stays frozen
        p.requires_grad_(p.requires_grad and _in_new_encoder(name, new))
    for _, module, weight in low_rank_targets(policy):
        add_low_rank(module, weight, rank, float(rank if alpha is None else alpha))
    return policy


def is_task_delta(name: str) -> bool:
    """A low-rank delta's own parameters (`...parametrizations.<weight>.0.lora_A` / `lora_B`)."""
    return name.endswith((".lora_A", ".lora_B"))


def apply_recipe(policy: FlowPolicy, config: TaskStageConfig, new_keys: Iterable[str]) -> FlowPolicy:
    """Freeze what `config.recipe` keeps at the reference's weights, and add `lowrank`'s delta (in place; returns
    `policy`). A `pathway` recipe for a proxy without a new sensor is a ValueError: it would train nothing of what
    the sensor adds."""
    config.check()
    if config.recipe == "full":
        return policy
    keys = list(new_keys)
    if config.recipe == "lowrank":
        return add_task_delta(policy, keys, config.rank, config.alpha)
    if not [k for k in keys if k in policy.obs_encoder.keys]:
        raise ValueError(f"pps.task.recipe pathway: expected a proxy that reads a sensor the base does not, got keys "
                         f"{sorted(policy.obs_encoder.keys)}")
    trained = set(pathway_parameters(policy, keys))
    for name, p in policy.named_parameters():
        p.requires_grad_(p.requires_grad and name in trained)
    return policy


def anchored(loss_fn: LossFn, policy: FlowPolicy, reference: FlowPolicy, weight: float) -> LossFn:
    """`loss_fn` plus `weight / 2 * ||theta - theta_ref||^2` over `policy`'s trained parameters, frozen backbones
    left out (L2-SP towards `reference`, whose weights are copied once here); the term is logged as `anchor`.
    `weight` 0: `loss_fn`."""
    if weight == 0:
        return loss_fn
    start = {name: p.detach().clone() for name, p in reference.named_parameters()}
    # A frozen backbone is never anchored: its features are cached, so it gets no gradient from the task loss, and a
    # zero gradient from the anchor would let the optimiser's weight decay move it away from the cached features.
    frozen = frozen_backbone_ids(policy)
    anchored_params = [(name, p) for name, p in policy.named_parameters() if p.requires_grad and id(p) not in frozen]

    def with_anchor(step: int, generator: torch.Generator) -> tuple[torch.Tensor, dict]:
        loss, info = loss_fn(step, generator)
        pull = sum((((p - start[name].to(p.device)) ** 2).sum() for name, p in anchored_params),
                   torch.zeros((), device=policy.device))
        term = 0.5 * weight * pull
        return loss + term, {**info, "anchor": float(term.detach())}

    return with_anchor
