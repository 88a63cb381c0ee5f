"""Stage-2 recipes: how far the task proxy may move from the reference it starts as (`pps.task.*`).

The paper's argument (Sec. 4) needs the two proxies to share their error, so that `v_task - v_ref` carries what the
demos and the new sensor add and little else. Measured on our bench (docs/design.md section 6): a task proxy
fine-tuned in full for 20,000 steps drifts far from the reference (held-out cosine 0.81 on Phone, 0.34 on Marble)
and its residual spoils grasps the base makes on its own. A recipe limits that drift:

- `full`: every weight the reference trains is trained again (the paper; the default).
- `pathway`: only the new sensors' encoders and the fusion of the observation tokens (every key's projection and
  the key embeddings) are trained; the action expert and the encoders of the base's own sensors stay the
  reference's, so the task proxy differs from it only through what the new sensor tells.
- an anchor (`anchor > 0`, L2-SP): `anchor / 2 * ||theta - theta_ref||^2` over the trained weights is added to
  the flow-matching loss, pulling the task proxy back towards the reference everywhere the demos do not push.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterable

import torch

from ppsmm.feature_cache import frozen_encoders
from ppsmm.models.flow_policy import FlowPolicy
from ppsmm.provenance import KEYED_WHEN_SET

RECIPES = ("full", "pathway")
LossFn = Callable[[int, torch.Generator], tuple[torch.Tensor, dict]]


@dataclass(frozen=True)
class TaskStageConfig:
    """Attributes:
        recipe: `full` or `pathway` (module docstring).
        anchor: the L2-SP weight towards the reference (0: none).
    Both are keyed only when set, so runs of the default recipe keep their keys."""

    recipe: str = field(default="full", metadata={KEYED_WHEN_SET: True})
    anchor: float = field(default=0.0, metadata={KEYED_WHEN_SET: True})

    def __post_init__(self) -> None:
        if self.recipe not in RECIPES:
            raise ValueError(f"pps.task.recipe: expected one of {', '.join(RECIPES)}, got {self.recipe!r}")
        if isinstance(self.anchor, bool) or not isinstance(self.anchor, (int, float)) or not 0 <= self.anchor < 1e6:
            raise ValueError(f"pps.task.anchor: expected a number >= 0, got {self.anchor!r}")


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
        elif parts[:2] == ["obs_encoder", "encoders"] and len(parts) > 2 and parts[2] in new:
            names.append(name)
    return names


def apply_recipe(policy: FlowPolicy, config: TaskStageConfig, new_keys: Iterable[str]) -> FlowPolicy:
    """Freeze what `config.recipe` keeps at the reference's weights (in place; returns `policy`). A `pathway`
    recipe for a proxy without a new sensor is a ValueError: it would train nothing of what the sensor adds."""
    if config.recipe == "full":
        return policy
    keys = list(new_keys)
    if not [k for k in keys if k in policy.obs_encoder.keys]:
        raise ValueError(f"pps.task.recipe pathway: expected a proxy that reads a sensor the base does not, got keys "
                         f"{sorted(policy.obs_encoder.keys)}")
    trained = set(pathway_parameters(policy, keys))
    for name, p in policy.named_parameters():
        p.requires_grad_(name in trained)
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
    frozen = {id(p) for e in frozen_encoders(policy).values() for p in e.backbone.parameters()}
    anchored_params = [(name, p) for name, p in policy.named_parameters() if p.requires_grad and id(p) not in frozen]

    def with_anchor(step: int, generator: torch.Generator) -> tuple[torch.Tensor, dict]:
        loss, info = loss_fn(step, generator)
        pull = sum((((p - start[name].to(p.device)) ** 2).sum() for name, p in anchored_params),
                   torch.zeros((), device=policy.device))
        term = 0.5 * weight * pull
        return loss + term, {**info, "anchor": float(term.detach())}

    return with_anchor
