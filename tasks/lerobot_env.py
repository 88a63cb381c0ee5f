"""Our tasks in lerobot-eval: the env type `ppsmm` (docs/lerobot.md, "Our tasks as gymnasium environments").

lerobot 0.4.4 builds an env from a registered `EnvConfig` subclass (`--env.type=NAME`, draccus' choice registry);
`--env.discover_packages_path=tasks` makes lerobot's parser import this package and every module in it before it
reads the command line (`lerobot.configs.parser.load_plugin`), so this module registers `ppsmm` there. lerobot then
calls `gymnasium.make(cfg.gym_id, **cfg.gym_kwargs)` (`lerobot.envs.factory.make_env`) and reads the observation
through `lerobot.envs.utils.preprocess_observation`, which knows only the keys `pixels` and `agent_pos` of ours:
hence `obs_type="pixels_agent_pos"`, and lerobot's policies see the cameras and `observation.state` alone.

Only `lerobot-eval` imports this module (it imports lerobot, which the rest of `tasks` does not need).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from ppsmm.plugins import load_plugins
from tasks.gym_envs import PIXELS_AGENT_POS, TaskEnv, gym_id, register_gym_envs


@EnvConfig.register_subclass("ppsmm")
@dataclass
class PpsmmEnv(EnvConfig):
    """`--env.type=ppsmm --env.task=NAME`: registered ppsmm task NAME (`ppsmm tasks` lists them)."""

    task: str = "phone"
    fps: int = 15
    overrides: dict[str, Any] = field(default_factory=dict)
    """the task's Config fields, as `ppsmm eval --set`: `--env.overrides='{image_size: 16}'`."""
    plugins: list[str] = field(default_factory=list)
    """modules registering more tasks, as `ppsmm --plugin`: `--env.plugins='[beacon_task]'`."""
    render_mode: str = "rgb_array"

    def __post_init__(self) -> None:
        load_plugins(self.plugins, needed_by="--env.plugins")
        register_gym_envs()
        # lerobot's policy factory takes the features from here (lerobot.envs.utils.env_to_policy_features), the
        # action's shape included, so they are read off the task the env will build.
        env = TaskEnv(self.task, obs_type=PIXELS_AGENT_POS, **self.overrides)
        try:
            space, action_shape, self.fps = env.observation_space.spaces, env.action_space.shape, \
                round(env.metadata["render_fps"])
        finally:
            env.close()
        self.features = {ACTION: PolicyFeature(FeatureType.ACTION, action_shape)}
        self.features_map = {ACTION: ACTION}
        cameras = space["pixels"].spaces if "pixels" in space else {}
        for camera, box in cameras.items():
            self.features[f"pixels/{camera}"] = PolicyFeature(FeatureType.VISUAL, box.shape)
            self.features_map[f"pixels/{camera}"] = f"{OBS_IMAGES}.{camera}"
        if "agent_pos" in space:
            self.features["agent_pos"] = PolicyFeature(FeatureType.STATE, space["agent_pos"].shape)
            self.features_map["agent_pos"] = OBS_STATE

    @property
    def package_name(self) -> str:
        return "tasks"  # imported by make_env when the id is missing; `import tasks` registers the ids

    @property
    def gym_id(self) -> str:
        return gym_id(self.task)

    @property
    def gym_kwargs(self) -> dict:
        return {"obs_type": PIXELS_AGENT_POS, "render_mode": self.render_mode, **self.overrides}
