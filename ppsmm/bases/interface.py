"""The query-only base contract (paper Sec. 3): velocities in, velocities out; no weights, no gradients."""
from __future__ import annotations

import abc
from typing import Any, Mapping, Sequence

import numpy as np
import torch

from ppsmm import flow
from ppsmm.machine import float_path
from ppsmm.flow import VelocityFn
from ppsmm.models.flow_policy import ActionNormalizer
from ppsmm.specs import ActionSpec, FlowSchedule, SensorSpec

Context = Any
"""What `encode` returns and `velocity` consumes: encoded observation tokens locally, a handle remotely."""


class BasePolicy(abc.ABC):
    """A frozen flow-matching policy queried for velocities in its normalised action space `(B, H, A)`.

    Attributes:
        action_spec, schedule: the shared action representation and flow schedule (assumption A1).
        sensor_specs: the observation keys the base reads (RGB + state for ours).
        action_mean, action_std: `(A,)` affine map from the normalised representation to physical actions; part of
            the action representation every proxy must share, not of the weights.
        source: what `make_base` was given to build this base (a checkpoint folder or `ws://HOST:PORT`).
        schemes: the spec prefixes (`ws` for `ws://...`) `make_base` routes to this class; empty for folders.
    """

    action_spec: ActionSpec
    schedule: FlowSchedule
    sensor_specs: dict[str, SensorSpec]
    action_mean: np.ndarray
    action_std: np.ndarray
    source: str
    schemes: tuple[str, ...] = ()
    bf16: bool = False
    """Whether the base computes under bf16 autocast (a served base: as its server does, read from its metadata).
    Methods that wrap the base run their own networks in the same precision (`ppsmm.precision`)."""
    serves_own_precision: bool = False
    """True for a base whose precision is its own, not the command's: a served base's is its server's, a lerobot
    VLA's its checkpoint's (`bf16` is read from it, not set by `from_spec`; `make_base` refuses another)."""
    precision_owner: str = "the server"
    """Who sets a `serves_own_precision` base's precision, as `make_base`'s refusal names it."""
    precision_remedy: str = "restart it with `ppsmm serve-base --precision {precision}`, or "
    """How such a base would compute in `{precision}`, for the same refusal ("" where it cannot)."""
    movable: bool = False
    """Whether `to(device)` moves the base's networks (a local checkpoint): `make_base` then places it on the
    command's `--device`. A served base computes where its server put it, a lerobot VLA where its config says."""

    def to(self, device: torch.device | str) -> "BasePolicy":
        """Move the networks to `device` (a `movable` base); any other base is left where it computes."""
        return self

    @classmethod
    def from_spec(cls, spec: str, bf16: bool = False) -> "BasePolicy":
        """Build the base a `make_base` spec names (a folder, or a URL of one of `schemes`)."""
        raise NotImplementedError(f"{cls.__name__} cannot be built from a spec")

    @abc.abstractmethod
    def fingerprint(self) -> str:
        """A stable identity of the weights (hex sha256); equal for equal weights, cheap after the first call."""

    def machine(self) -> dict[str, Any] | None:
        """Where the base's networks compute (`ppsmm.machine.float_path`): its `device` in this process, in the
        precision its `bf16` asks for; a served base reports its server's (None from a server that does not)."""
        return float_path(getattr(self, "device", "cpu"), self.bf16)

    @abc.abstractmethod
    def encode(self, obs: Mapping[str, np.ndarray | torch.Tensor], instruction: Sequence[str]) -> Context:
        """Encode a batched observation `{key: (B, ...)}` and B instructions once per chunk."""

    @abc.abstractmethod
    def velocity_from(self, x: torch.Tensor, k: torch.Tensor, context: Context) -> torch.Tensor:
        """`v_base(x (B, H, A), k (B,), context) -> (B, H, A)` float32."""

    def velocity(self, x: torch.Tensor, k: torch.Tensor, obs: Mapping[str, Any], instruction: Sequence[str]) -> torch.Tensor:
        """The docs/design.md contract `velocity(x, k, obs)`: encodes `obs` on every call (prefer `velocity_fn`)."""
        return self.velocity_from(x, k, self.encode(obs, instruction))

    def velocity_fn(self, obs: Mapping[str, Any], instruction: Sequence[str]) -> VelocityFn:
        """`v(x, k)` for one chunk's observations, encoding them once."""
        context = self.encode(obs, instruction)
        return lambda x, k: self.velocity_from(x, k, context)

    def sample(self, obs: Mapping[str, Any], instruction: Sequence[str], noise: torch.Tensor) -> torch.Tensor:
        """The base's own clean chunk `(B, H, A)` (normalised) for `noise`, with its own sampler."""
        return flow.sample(self.velocity_fn(obs, instruction), noise, self.schedule.denoising_steps)

    @property
    def normalizer(self) -> ActionNormalizer:
        """The affine map between the base's normalised action representation and physical actions: every method
        trains and acts in it, and saves it with what it trains."""
        return ActionNormalizer(torch.as_tensor(self.action_mean), torch.as_tensor(self.action_std))

    def to_physical(self, x: torch.Tensor) -> torch.Tensor:
        """A normalised chunk `(B, H, A)` as physical actions."""
        return self.normalizer.unnormalize(x)
