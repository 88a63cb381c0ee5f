"""Every registered task as a gymnasium environment: `gymnasium.make("ppsmm/Phone-v0")`.

Ids: the task name in CamelCase, its `-`, `_` and `.` dropped, in namespace `ppsmm`, version 0
(`"phone" -> "ppsmm/Phone-v0"`, `"pre-marble-cup-red" -> "ppsmm/PreMarbleCupRed-v0"`); `gym_ids()` lists them.
`import tasks` registers the built-ins' ids; gymnasium 1.4 loads no plugin entry points (its `make` only imports a
module named in the id, `"tasks:ppsmm/Phone-v0"`), and a plugin's tasks get ids from `register_gym_envs()`.

One step is one control step with the physical action as the task takes it. `reset(seed=S)` is the reset of
episode i of `ppsmm eval` with `seed_start + i = S`: the same `make_task` and `task.reset(seed=S)` calls that
`ppsmm.evaluation.episodes_of` makes. Observations carry lerobot's names (`ppsmm.dataset_layout`), or, with
`obs_type="pixels_agent_pos"`, the raw layout lerobot's `envs.utils.preprocess_observation` reads (lerobot-eval).
"""
from __future__ import annotations

import numbers
import re
import warnings
from typing import Any, Callable

import gymnasium as gym
import numpy as np

from ppsmm.dataset_layout import ROBOT_STATE_KEY, feature_name
from ppsmm.envs import MAX_SEED, make_task
from ppsmm.registry import TASKS
from ppsmm.specs import SensorSpec, SpecError
from tasks.spaces import sensor_space

NAMESPACE, VERSION = "ppsmm", 0
FEATURES, PIXELS_AGENT_POS = "features", "pixels_agent_pos"
OBS_TYPES = (FEATURES, PIXELS_AGENT_POS)


def gym_id(task: str) -> str:
    """The gymnasium id of registered task `task`: `"pre-phone-lift-blue" -> "ppsmm/PrePhoneLiftBlue-v0"`."""
    camel = "".join(part[:1].upper() + part[1:] for part in re.split(r"[-_.]", task))
    if not re.fullmatch(r"[A-Za-z0-9]+", camel):
        raise SpecError(f"task {task!r}: expected a name of letters, digits, '-', '_' and '.' to derive a gymnasium "
                        f"id from, got {camel!r} after dropping the separators")
    return f"{NAMESPACE}/{camel}-v{VERSION}"


def register_gym_envs() -> list[str]:
    """Register an id for every task in `TASKS` that has none yet (call it again after loading a plugin); returns
    `gym_ids()`. A name that makes no id, or the id of another task, is skipped with a warning: `import tasks` runs
    this, and one plugin's odd name must not stop every task from loading."""
    for name in TASKS.names():
        try:
            env_id = gym_id(name)
        except SpecError as err:
            warnings.warn(f"no gymnasium id: {err}", stacklevel=2)
            continue
        spec = gym.envs.registry.get(env_id)
        if spec is None:
            # order_enforce=False: gymnasium's wrappers forward no attributes, and lerobot-eval reads
            # `task_description` with hasattr on the env gymnasium.make returns (lerobot.envs.utils.add_envs_task);
            # TaskEnv refuses a step before reset itself. No max_episode_steps: the task truncates at its own
            # `max_steps`, which its options may change.
            gym.register(env_id, entry_point=TaskEnv, kwargs={"task": name}, order_enforce=False)
        elif spec.kwargs.get("task") != name:
            warnings.warn(f"no gymnasium id for task {name!r}: {env_id!r} is task {spec.kwargs.get('task')!r}'s; "
                          "rename one", stacklevel=2)
    return gym_ids()


def gym_ids() -> list[str]:
    """The ids `gymnasium.make` takes now: those of the registered tasks, in `TASKS.names()` order."""
    ids = []
    for name in TASKS.names():
        try:
            env_id = gym_id(name)
        except SpecError:
            continue
        spec = gym.envs.registry.get(env_id)
        if spec is not None and spec.kwargs.get("task") == name:
            ids.append(env_id)
    return ids


class TaskEnv(gym.Env):
    """Registered task `task` built with `overrides` (its `Config` fields, e.g. `image_size=32`), as a gymnasium env.

    Observations: `obs_type="features"` keys every sensor by its lerobot name (`rgb/front` ->
    `observation.images.front`, `state/ee` -> `observation.state`, `audio/mics` -> `observation.audio.mics`), with
    the dtype and shape of its SensorSpec; `"pixels_agent_pos"` gives `{"pixels": {camera: (H, W, 3) uint8},
    "agent_pos": state/ee}` only. Action: `(A,)` float32 of the task's action dimension. `info` holds the task's
    own entries plus `is_success` (and, from `reset`, the episode's `seed`); `outcome` is the task's label of how
    the episode ended, where it gives one.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(self, task: str, render_mode: str | None = None, obs_type: str = FEATURES,
                 render_camera: str | None = None, **overrides: Any):
        if render_mode not in (None, "rgb_array"):
            raise SpecError(f"render_mode: expected None or 'rgb_array', got {render_mode!r}")
        if obs_type not in OBS_TYPES:
            raise SpecError(f"obs_type: expected one of {OBS_TYPES}, got {obs_type!r}")
        self.ppsmm_task = make_task(task, **overrides)
        # lerobot-eval reads `task` and `task_description` (lerobot.envs.utils.add_envs_task): name and instruction
        self.task, self.task_description = task, str(self.ppsmm_task.instruction)
        self.render_mode, self.obs_type = render_mode, obs_type
        self.sensor_specs: dict[str, SensorSpec] = dict(self.ppsmm_task.sensor_specs)
        self.render_key = _camera_key(self.sensor_specs, render_camera)
        spaces = {key: sensor_space(spec) for key, spec in self.sensor_specs.items()}
        self.observation_space = gym.spaces.Dict(_layout(spaces, obs_type, gym.spaces.Dict))
        if not self.observation_space.spaces:
            raise SpecError(f"obs_type {obs_type!r}: expected a task with a camera ('rgb/...') or {ROBOT_STATE_KEY!r}, "
                            f"got {task!r} with sensors {sorted(self.sensor_specs)}")
        self.action_space = _action_space(self.ppsmm_task)
        spec = self.ppsmm_task.action_spec
        self.metadata = {**self.metadata, "render_fps": spec.control_hz}
        self._max_episode_steps = int(self.ppsmm_task.max_steps)  # lerobot_eval.rollout reads it by this name
        self._raw: dict[str, np.ndarray] | None = None  # the task's last observation; None before reset
        self._ended = False

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """`seed`: episode seed as in `ppsmm eval` (0 .. 2**32 - 1); None draws one from the env's generator, so
        `reset(seed=S)` then `reset()` repeat too. `info["seed"]` is the episode's seed."""
        _check_seed(seed)
        if options:
            raise SpecError(f"options: a ppsmm task takes its settings when built (gymnasium.make(id, "
                            f"image_size=...)), not per reset; got {options!r}")
        super().reset(seed=seed)
        episode_seed = int(seed) if seed is not None else int(self.np_random.integers(MAX_SEED + 1))
        raw, info = self.ppsmm_task.reset(seed=episode_seed)  # the evaluation's reset (ppsmm.evaluation.InlinePool)
        self._raw, self._ended = self._checked(raw), False
        return self._convert(raw), {**info, "is_success": False, "seed": episode_seed}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        if self._raw is None or self._ended:
            raise RuntimeError(f"{self.task}: call reset() before step() "
                               f"({'the episode has ended' if self._ended else 'no episode started yet'})")
        raw, reward, terminated, truncated, info = self.ppsmm_task.step(self._checked_action(action))
        self._raw, self._ended = self._checked(raw), bool(terminated or truncated)
        info = {**info, "is_success": bool(info.get("success", False))}
        return self._convert(raw), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray | None:
        """(H, W, 3) uint8: the current observation's `render_camera` image (`rgb/front` unless chosen)."""
        if self.render_mode is None:
            gym.logger.warn(f"{self.task}: render() without a render_mode; make the env with render_mode='rgb_array'")
            return None
        if self.render_key is None:
            raise SpecError(f"{self.task}: render() shows a camera, and the task declares none (no 'rgb/' sensor)")
        if self._raw is None:
            raise RuntimeError(f"{self.task}: call reset() before render()")
        return self._raw[self.render_key].copy()

    def close(self) -> None:
        self.ppsmm_task.close()

    # ---- conversions and checks ----------------------------------------------------------------------------
    def _convert(self, raw: dict[str, np.ndarray]) -> dict[str, Any]:
        return _layout(raw, self.obs_type, dict)

    def _checked(self, raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """`raw` after checking it against the task's declared sensors (a plugin task's slip named here)."""
        if set(raw) != set(self.sensor_specs):
            raise SpecError(f"{self.task}: observation keys expected {sorted(self.sensor_specs)}, got {sorted(raw)}")
        for key, spec in self.sensor_specs.items():
            value = np.asarray(raw[key])
            if value.shape != spec.shape or value.dtype != np.dtype(spec.dtype):
                raise SpecError(f"{self.task}: observation {key!r} expected {spec.dtype} {spec.shape}, got "
                                f"{value.dtype} {value.shape}")
        return raw

    def _checked_action(self, action: Any) -> np.ndarray:
        shape = self.action_space.shape
        try:
            value = np.asarray(action, dtype=np.float32)
        except (TypeError, ValueError):
            raise SpecError(f"{self.task}: action expected a float array of shape {shape}, got "
                            f"{type(action).__name__} {action!r}") from None
        if value.shape != shape:
            raise SpecError(f"{self.task}: action expected shape {shape}, got {value.shape}")
        if not np.all(np.isfinite(value)):
            raise SpecError(f"{self.task}: action expected finite values, got {value.tolist()}")
        return value


def _layout(per_sensor: dict[str, Any], obs_type: str, group: Callable[[dict], Any]) -> dict[str, Any]:
    """Sensor-keyed values (arrays, or spaces) under the names of `obs_type`; `group` nests the cameras of
    `pixels_agent_pos` (`dict` for arrays, `gym.spaces.Dict` for spaces)."""
    if obs_type == FEATURES:
        return {feature_name(key): value for key, value in per_sensor.items()}
    out: dict[str, Any] = {}
    cameras = {key.split("/", 1)[1]: value for key, value in per_sensor.items() if key.startswith("rgb/")}
    if cameras:
        out["pixels"] = group(cameras)
    if ROBOT_STATE_KEY in per_sensor:
        out["agent_pos"] = per_sensor[ROBOT_STATE_KEY]
    return out


def _action_space(task: Any) -> gym.spaces.Box:
    """The task's own action Box where it declares one of its action dimension, else an unbounded float32 Box."""
    dim = int(task.action_spec.dim)
    own = getattr(task, "action_space", None)
    if isinstance(own, gym.spaces.Box) and own.shape == (dim,):
        return gym.spaces.Box(own.low.astype(np.float32), own.high.astype(np.float32), dtype=np.float32)
    return gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)


def _camera_key(specs: dict[str, SensorSpec], camera: str | None) -> str | None:
    """The `rgb/<camera>` key render() shows: `camera`, else `front`, else the first camera (None: no camera)."""
    cameras = [key for key in specs if key.startswith("rgb/")]
    if camera is not None:
        if f"rgb/{camera}" not in cameras:
            raise SpecError(f"render_camera: expected one of {[k[4:] for k in cameras]}, got {camera!r}")
        return f"rgb/{camera}"
    return "rgb/front" if "rgb/front" in cameras else (cameras[0] if cameras else None)


def _check_seed(seed: Any) -> None:
    if seed is None:
        return
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not 0 <= int(seed) <= MAX_SEED:
        raise SpecError(f"seed: expected None or an integer from 0 to {MAX_SEED} (ppsmm eval's seeds), got {seed!r}")
