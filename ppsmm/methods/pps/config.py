"""PPS's own config (`--set pps.<field>=...`, keyed in the run): how stage 1 uses the base's trajectories."""
from __future__ import annotations

from dataclasses import dataclass, field

from ppsmm.methods.pps.recipes import TaskStageConfig
from ppsmm.provenance import KEYED_WHEN_SET


@dataclass(frozen=True)
class DistillConfig:
    """How stage 1 uses the base's trajectories (paper Sec. 4.3; the authors' public code for the choices).

    Attributes:
        rollouts: base rollouts per demo frame, each from fresh noise (the authors rerun the teacher every step).
        all_states: supervise every visited state of a rollout in one step, encoding its observation once
            (`batch // states` observations per step, so a step sees about `batch` states either way); False: one
            random state per sampled observation.
        drop_noise_state: leave out the first visited state, `k = 1` (pure noise), as the authors do.
        closed_loop_episodes: episodes of the base's own closed loop on the task whose chunk-start observations
            join the demo frames as stage-1 observations (`ppsmm.methods.pps.closed_loop`), so the reference also
            matches the base where the base itself goes; 0: the demo frames only.

    The defaults are ppsmm's measured choice: on Phone at 1,000 steps the authors' recipe (4 rollouts, all states,
    k = 1 dropped) and 50 closed-loop episodes on top changed neither PPS (35 / 39 / 35%) nor the reference's
    alignment with the base on held-out frames (0.961 / 0.947 / 0.946), and dropping k = 1 lowered it at the first
    step our sampler takes (0.98 -> 0.91; results/proxy-recipe).
    """

    rollouts: int = 1
    all_states: bool = False
    drop_noise_state: bool = False
    closed_loop_episodes: int = field(default=0, metadata={KEYED_WHEN_SET: True})

    def __post_init__(self) -> None:
        for name in ("all_states", "drop_noise_state"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"pps.distill.{name}: expected true/false, got {getattr(self, name)!r}")
        if isinstance(self.rollouts, bool) or not isinstance(self.rollouts, int) or not 1 <= self.rollouts <= 64:
            raise ValueError(f"pps.distill.rollouts: expected an integer from 1 to 64, got {self.rollouts!r}")
        episodes = self.closed_loop_episodes
        if isinstance(episodes, bool) or not isinstance(episodes, int) or not 0 <= episodes <= 10_000:
            raise ValueError(f"pps.distill.closed_loop_episodes: expected an integer from 0 to 10000, got {episodes!r}")


@dataclass(frozen=True)
class PPSConfig:
    """Attributes:
        distill: how stage 1 (reference distillation) uses the base's trajectories (`--set pps.distill.rollouts=4`).
        task: stage 2's recipe, how far the task proxy may move from the reference (`--set pps.task.recipe=pathway`,
            `--set pps.task.anchor=0.1`; `ppsmm.methods.pps.recipes`).

    Stage 2's peak learning rate is still `train.stage_lr.task` (9e-4 by default) beside the other stages' rates.
    """

    distill: DistillConfig = DistillConfig()
    task: TaskStageConfig = TaskStageConfig()
