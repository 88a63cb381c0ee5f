"""Proxy policies: the same architecture for reference and task proxy (paper App. "Network Details")."""
from __future__ import annotations

import copy
from typing import Mapping

from ppsmm.bases.interface import BasePolicy
from ppsmm.fusion import DEFAULT_ENCODERS
from ppsmm.models.action_expert import ExpertConfig
from ppsmm.models.flow_policy import FlowPolicy, PolicyConfig
from ppsmm.specs import SensorSpec, check_compatible

# Default proxy: ~1/5 of our 4M-parameter base, as the authors' proxies are a small fraction of pi0.5.
DEFAULT_PROXY = PolicyConfig(encoders=dict(DEFAULT_ENCODERS), token_dim=128, expert=ExpertConfig(width=128, depth=3))


def build_proxy(task_specs: Mapping[str, SensorSpec], base: BasePolicy, config: PolicyConfig = DEFAULT_PROXY,
                name: str = "proxy") -> FlowPolicy:
    """A proxy over the task's sensors with the base's action spec and schedule, checked against (A1)."""
    proxy = FlowPolicy(task_specs, base.action_spec, config, base.schedule)
    check_compatible("base", base.action_spec, base.schedule, name, proxy.action_spec, proxy.schedule)
    return proxy


def copy_proxy(reference: FlowPolicy) -> FlowPolicy:
    """Stage 2 starts from an exact copy of the reference (paper Alg. 1, line 2)."""
    task = copy.deepcopy(reference)
    for p in task.parameters():
        p.requires_grad_(True)
    return task
