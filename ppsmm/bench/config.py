"""The benchmark's configuration: one frozen dataclass, stored as JSON beside the results."""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any, Mapping

from ppsmm.models.flow_policy import PolicyConfig
from ppsmm.pps.proxy import DEFAULT_PROXY
from ppsmm.steering import DEFAULT_STEERING_STRENGTH
from ppsmm.training import TrainConfig

ALL_METHODS = ("base", "pps", "specialist", "lora-mm", "dsrl", "residual", "pps-no-ref", "pps-no-vel", "pps-no-tune")
TASK_PROXY = "task-proxy"  # diagnostic: PPS's task proxy sampled on its own (can the proxy do the task at all?)
# The issue's four, plus PPS's task proxy alone: it separates "the proxy breaks under the perturbation" from "the
# combination breaks" when a steered variant collapses (pps-no-ref on Phone: 32% -> 3%).
ROBUSTNESS_METHODS = ("base", "pps", "lora-mm", "pps-no-ref", TASK_PROXY)
SHARED_RUNS = {"pps-no-ref": "pps", TASK_PROXY: "pps"}  # runs shared with another method (inference differs)
GAMMAS = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)


@dataclass(frozen=True)
class BenchConfig:
    """Attributes:
        tasks: cross-modality tasks to compare on.
        methods: methods of the main table (`base` needs no training; `pps-no-ref` reuses PPS's proxies, since
            its training is PPS's and only its inference differs).
        demos: demonstrations per task (collected with seeds 0..demos-1, the same for every method).
        episodes: evaluation episodes per method; episode i uses seed `seed_start + i` for every method.
        train: the budget of every trained stage (the same for every method; DSRL caps its own, see its module).
        proxy: the proxy architecture (PPS, ablations, Specialist, Residual; the LoRA-MM budget).
        gamma: steering strength of the main table; gammas: the PPS sweep.
        robustness: methods evaluated again with the task's perturbation applied mid-rollout.
        perturb_fraction: the perturbation step as a fraction of the mean demo length.
        alignment_frames: demo frames whose steered denoising paths the velocity-alignment study follows.
        steering_frames: observations shown in the steering figure.
        latency_chunks: timed chunks per policy and batch size (after 3 untimed ones).
        latency_batches: batch sizes of the latency measurement.
        num_envs: environments stepped in lockstep during evaluation.
        task_overrides: options of the evaluation tasks (e.g. {"max_steps": 10} in tests); demos are always
            collected on the task's defaults.
    """

    tasks: tuple[str, ...] = ("marble", "phone")
    methods: tuple[str, ...] = ALL_METHODS
    demos: int = 50
    episodes: int = 100
    seed_start: int = 1000
    train: TrainConfig = TrainConfig(steps=1000)
    proxy: PolicyConfig = DEFAULT_PROXY
    gamma: float = DEFAULT_STEERING_STRENGTH
    gammas: tuple[float, ...] = GAMMAS
    robustness: tuple[str, ...] = ROBUSTNESS_METHODS
    perturb_fraction: float = 0.4
    alignment_frames: int = 32
    steering_frames: int = 3
    latency_chunks: int = 10
    latency_batches: tuple[int, ...] = (1, 100)
    num_envs: int = 4
    task_overrides: Mapping[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    def methods_to_train(self) -> list[str]:
        """Methods with a training stage of their own, in the order the bench runs them."""
        wanted = set(self.methods) | set(self.robustness)
        order = [m for m in ALL_METHODS if m in wanted and m != "base" and m not in SHARED_RUNS]
        if wanted & set(SHARED_RUNS) and "pps" not in order:
            order.insert(0, "pps")
        return order


def stage_key(**parts: Any) -> str:
    """A short, stable digest of a stage's inputs: a stage reruns when (and only when) one of them changes."""
    text = json.dumps(parts, sort_keys=True, default=_plain)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return dataclasses.asdict(value)
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    return str(value)
