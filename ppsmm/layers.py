"""Small network pieces shared by the encoders and the methods (torch only, a contract-level module)."""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn.utils import parametrize


def mlp(inputs: int, hidden: int, layers: int, outputs: int) -> nn.Sequential:
    """`(..., inputs) -> (..., outputs)`: `layers` hidden blocks of Linear + LayerNorm + ReLU, then a Linear.

    LayerNorm rather than BatchNorm, so a sample's output never depends on the rest of its batch.
    """
    blocks: list[nn.Module] = []
    for _ in range(layers):
        blocks += [nn.Linear(inputs, hidden), nn.LayerNorm(hidden), nn.ReLU()]
        inputs = hidden
    return nn.Sequential(*blocks, nn.Linear(inputs, outputs))


class LowRankDelta(nn.Module):
    """Parametrization `W -> W + scale * B A` of a weight of shape `(out, *rest)`: A `(r, *rest)`, B `(out, r)` for a
    matrix, `(out, r, 1, 1)` for a conv kernel (peft's shapes); the product is taken over the flattened `rest`.
    B starts at zero and A as peft / nn.Linear initialise it (Kaiming-uniform over fan-in `prod(rest)`), so the
    parametrized weight starts as `W + 0`, which is `W` bit for bit. Used by LoRA-MM's adapters
    (`ppsmm.methods.lora_mm.lora`) and PPS's low-rank task delta (`ppsmm.methods.pps.recipes`)."""

    def __init__(self, shape: tuple[int, ...], rank: int, alpha: float):
        super().__init__()
        out_features, rest = shape[0], tuple(shape[1:])
        self.lora_A = nn.Parameter(torch.empty(rank, *rest))
        nn.init.kaiming_uniform_(self.lora_A, a=math.sqrt(5))
        self.lora_B = nn.Parameter(torch.zeros(out_features, rank, *(1,) * (len(rest) - 1)))
        self.scale = alpha / rank

    def forward(self, weight: torch.Tensor) -> torch.Tensor:
        delta = self.lora_B.flatten(1) @ self.lora_A.flatten(1)
        return weight + delta.view_as(weight).to(weight.dtype) * self.scale


def add_low_rank(owner: nn.Module, name: str, rank: int, alpha: float) -> LowRankDelta:
    """Parametrize `owner.<name>` as `W + (alpha / rank) B A` (`torch.nn.utils.parametrize`): the weight is computed
    at each access, `W` itself (`owner.parametrizations.<name>.original`) is never written. Returns the delta."""
    delta = LowRankDelta(tuple(getattr(owner, name).shape), rank, alpha)
    parametrize.register_parametrization(owner, name, delta)
    return delta


def merged_state_dict(module: nn.Module) -> dict[str, torch.Tensor]:
    """`module.state_dict()` with every parametrized weight saved as its value under its plain name
    (`<owner>.<name>`) and the parametrizations' own tensors (`original`, a low-rank delta's A and B) left out: the
    weights the same module without parametrizations loads. A module without any is its `state_dict()` as is."""
    state = module.state_dict()
    if not any(parametrize.is_parametrized(m) for m in module.modules()):
        return state
    out = {}
    with torch.no_grad():
        for key, tensor in state.items():
            owner, found, rest = key.rpartition("parametrizations.")
            if not found:
                out[key] = tensor
            elif rest.endswith(".original"):  # one entry per parametrized weight; its A and B are left out
                name = rest[: -len(".original")]
                out[owner + name] = getattr(module.get_submodule(owner.rstrip(".")), name).detach()
    return out
