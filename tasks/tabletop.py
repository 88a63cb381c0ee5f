"""`TableTopTask`: the gymnasium env every task of the family is (one scene family, one robot, one action space).

A subclass supplies its bodies (`build_bodies`), a seeded layout (`sample_layout`), a success test on simulator
state (`is_success`), a scripted expert (`expert`) and the object a perturbation acts on (`perturb_target`).
Seeds: `reset(seed)` draws the layout from `default_rng(seed)`; sensor noise and FPS use `default_rng([seed, 1])`,
perturbations `default_rng([seed, 2])`, so an extra stream (the Phone's ringing index) never shifts the layout.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np

from ppsmm.specs import ActionSpec, SensorSpec, SpecError
from tasks import scene
from tasks.layout import PERTURB_HI, PERTURB_LO, sample_xy, yaw_quat
from tasks.render import CameraRig, Frame
from tasks.robot import CONTROL_HZ, GRIPPER_HOME, MAX_STEP, Gripper
from tasks.spaces import sensor_space

ACTION_SPEC = ActionSpec(dim=4, horizon=15, execute_steps=8, control_hz=CONTROL_HZ)


@dataclass(frozen=True)
class TaskConfig:
    """Settings shared by every task; subclasses add fields and change defaults."""

    image_size: int = 64
    """side of `rgb/front` and `rgb/wrist` (pixels)."""
    max_steps: int = 120
    """step budget at 15 Hz; `truncated` is set when it runs out (0: the task's `default_max_steps()`)."""
    perturb_prob: float = 0.0
    """fraction of expert episodes in which the expert calls `task.perturb()` once at a random step."""
    drop_steps: int = 6
    """control steps a "drop" perturbation holds the gripper open."""


class ObjectHandle:
    """A free body of the scene: read and set its pose (privileged state for experts and success tests)."""

    def __init__(self, model: mujoco.MjModel, name: str):
        self.name = name
        self.body_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"{name}_joint")
        if self.body_id < 0 or joint < 0:
            raise KeyError(f"no free body {name!r} in the scene")
        self.qpos = int(model.jnt_qposadr[joint])
        self.qvel = int(model.jnt_dofadr[joint])
        self.geoms = {g for g in range(model.ngeom) if model.geom_bodyid[g] == self.body_id}
        self.geom_id = min(self.geoms)
        self.mat_id = int(model.geom_matid[self.geom_id])

    def pos(self, data: mujoco.MjData) -> np.ndarray:
        return data.xpos[self.body_id].copy()

    def set_pose(self, data: mujoco.MjData, pos: np.ndarray, quat: np.ndarray = (1.0, 0.0, 0.0, 0.0)) -> None:
        data.qpos[self.qpos: self.qpos + 3] = pos
        data.qpos[self.qpos + 3: self.qpos + 7] = quat
        data.qvel[self.qvel: self.qvel + 6] = 0.0


class TableTopTask(gym.Env):
    """Base of every task. Observations: dict keyed `modality/name` exactly as `sensor_specs` declares."""

    Config: ClassVar[type] = TaskConfig
    instruction: ClassVar[str] = ""
    action_spec: ClassVar[ActionSpec] = ACTION_SPEC
    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}
    demo_tail_steps: ClassVar[int] = 0
    """expert steps a demo keeps recording after the success step (`ppsmm collect`); 0: the demo ends there."""

    def __init__(self, config: TaskConfig | None = None):
        self.config = config if config is not None else self.Config()
        if not isinstance(self.config, self.Config):
            raise SpecError(f"{type(self).__name__} needs a {self.Config.__name__}, got {type(self.config).__name__}")
        self.sensor_specs: dict[str, SensorSpec] = self.specs_for(self.config)
        self.max_steps = int(self.config.max_steps) if self.config.max_steps else self.default_max_steps()
        self.observation_space = gym.spaces.Dict({k: sensor_space(s) for k, s in self.sensor_specs.items()})
        self.action_space = gym.spaces.Box(np.array([-MAX_STEP] * 3 + [-1.0], np.float32),
                                           np.array([MAX_STEP] * 3 + [1.0], np.float32), dtype=np.float32)
        bodies, materials = self.build_bodies()
        self.model = mujoco.MjModel.from_xml_string(scene.scene_xml(bodies, materials, self.render_size()))
        scene.apply_table_texture(self.model)
        self.data = mujoco.MjData(self.model)
        self.gripper = Gripper(self.model, scene.WORKSPACE_LO, scene.WORKSPACE_HI)
        self._rig: CameraRig | None = None  # built on first render, so a task can be created in a parent process
        self.steps = 0
        self.seed: int | None = None
        self._drop_left = 0
        self._seed_source = np.random.default_rng()
        self._privileged_expert: "ScriptedExpert | None" = None  # noqa: F821 (made by the first `privileged()`)

    # ---- hooks for subclasses -------------------------------------------------------------------------------
    @classmethod
    def specs_for(cls, config: TaskConfig) -> dict[str, SensorSpec]:
        """The sensors a task with `config` emits (the base sees only these three in the pretraining suite)."""
        s = config.image_size
        return {"rgb/front": SensorSpec("rgb", (s, s, 3), "uint8", CONTROL_HZ),
                "rgb/wrist": SensorSpec("rgb", (s, s, 3), "uint8", CONTROL_HZ),
                "state/ee": SensorSpec("state", (4,), "float32", CONTROL_HZ)}

    def build_bodies(self) -> tuple[str, str]:
        """(bodies MJCF, materials MJCF) of the task's objects."""
        raise NotImplementedError

    def sample_layout(self, rng: np.random.Generator) -> None:
        """Place objects (qpos, static body_pos, material colours) for a new episode."""
        raise NotImplementedError

    def is_success(self) -> bool:
        raise NotImplementedError

    def expert(self, rng: np.random.Generator) -> "ScriptedExpert":  # noqa: F821
        raise NotImplementedError

    def outcome(self) -> str:
        """A short label of how the episode stands, for failure analysis (tasks refine it): success or not."""
        return "success" if self.is_success() else "failure"

    def track(self) -> None:
        """Called after every step, before success is checked: tasks record what their `outcome` needs (the
        step's action, after any perturbation override, is `self.last_action`)."""

    def episode_detail(self) -> dict[str, Any]:
        """JSON-ready facts about how the episode went, beyond `outcome` (`info["detail"]` at its end)."""
        return {}

    def perturb_target(self) -> ObjectHandle:
        """The object a perturbation displaces or knocks out of the gripper."""
        raise NotImplementedError

    def extra_observations(self, front: Frame) -> dict[str, np.ndarray]:
        """Task sensors beyond RGB + state (point cloud, audio); `front` is this step's front frame."""
        return {}

    def privileged_state(self) -> dict[str, np.ndarray]:
        """Task-specific simulator state for `privileged()` (the ringing phone's position, the marbles' and cup's)."""
        return {}

    def default_max_steps(self) -> int:
        """Step budget used when `config.max_steps` is 0."""
        return 120

    def render_size(self) -> int:
        return self.config.image_size

    def front_needs_depth(self) -> bool:
        return False

    # ---- gymnasium API ---------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode; the same seed gives the same initial state and observation, bit for bit."""
        super().reset(seed=seed)
        self.seed = int(seed) if seed is not None else int(self._seed_source.integers(2**31))
        mujoco.mj_resetData(self.model, self.data)
        layout_rng = np.random.default_rng(self.seed)
        home = GRIPPER_HOME + np.append(layout_rng.uniform(-0.03, 0.03, 2), layout_rng.uniform(-0.02, 0.02))
        self.gripper.reset(self.data, home)
        self.sample_layout(layout_rng)
        self.sensor_rng = np.random.default_rng([self.seed, 1])
        self.perturb_rng = np.random.default_rng([self.seed, 2])
        self.steps, self._drop_left = 0, 0
        self._privileged_expert = None
        mujoco.mj_forward(self.model, self.data)
        return self.observe(), {"success": False, "seed": self.seed}

    def step(self, action: np.ndarray, observe: bool = True) -> tuple[dict | None, float, bool, bool, dict]:
        """One control step. `observe=False` (`ppsmm.envs.step_unobserved`: an evaluation step inside a chunk, whose
        observation no policy reads) returns None for the observation and only advances the sensor streams
        (`skip_observation`), so every later observation is the one observing at every step gives, bit for bit."""
        action = self._check_action(action)
        if self._drop_left > 0:  # a "drop" perturbation overrides the gripper command
            action = action.copy()
            action[3] = -1.0
            self._drop_left -= 1
        if self._privileged_expert is not None:  # keep its phase machine on the real states (see `privileged`)
            self._privileged_expert.plan(self)
        self.gripper.step(self.model, self.data, action)
        self.steps += 1
        self.last_action = action
        self.track()
        success = self.is_success()
        truncated = not success and self.steps >= self.max_steps
        info = {"success": success}
        if success or truncated:  # the episode ends: say how (evaluation tallies these)
            info["outcome"] = self.outcome()
            info["detail"] = self.episode_detail()
        obs = self.observe() if observe else self.skip_observation()
        return obs, float(success), success, truncated, info

    skips_observations: ClassVar[bool] = True
    """`step(action, observe=False)` is supported (`ppsmm.envs.step_unobserved` asks for it by this flag)."""

    def skip_observation(self) -> None:
        """Advance every stream `observe()` draws from, as observing would, without building the observation. RGB
        and state draw nothing; a task whose `extra_observations` draw from a stream overrides this with the
        draws alone (Phone, Marble). One that does not is observed in full and the result dropped: exact, if
        no cheaper (skipping saves the renders: observing was 1.7 of Phone's 2.6 ms per step, measured)."""
        if type(self).extra_observations is not TableTopTask.extra_observations:
            self.observe()
        return None

    def observe(self) -> dict[str, np.ndarray]:
        """The observation dict of the current simulator state."""
        size = self.config.image_size
        rig = self.rig
        front = rig.render(self.data, "front", size, depth=self.front_needs_depth())
        obs = {"rgb/front": front.rgb, "rgb/wrist": rig.render(self.data, "wrist", size).rgb,
               "state/ee": self.gripper.state(self.data)}
        obs.update(self.extra_observations(front))
        return obs

    @property
    def rig(self) -> CameraRig:
        if self._rig is None:
            self._rig = CameraRig(self.model, self.render_size())
        return self._rig

    def close(self) -> None:
        if self._rig is not None:
            self._rig.close()
            self._rig = None

    # ---- privileged information (diagnostics: the privileged-proxy upper bound) --------------------------------
    def privileged(self) -> dict[str, np.ndarray]:
        """What an oracle task proxy may read at the start of a chunk; never part of `observe()`.

        `expert_chunk` (H, 4): the actions of `privileged_expert()` over the next H = action_spec.horizon steps,
        rolled out on a copy of the simulator; `ee` (3,): the end-effector position; plus `privileged_state()`.
        The first call of an episode creates the expert; from then on every `step` updates its phases on the
        real states, so the next chunk's plan continues from where the episode is.
        """
        ee = self.gripper.ee_pos(self.data).astype(np.float32)
        return {"expert_chunk": self.expert_chunk(), "ee": ee, **self.privileged_state()}

    def privileged_expert(self) -> "ScriptedExpert":  # noqa: F821
        """This episode's scripted expert for `privileged()`: drawn from its own stream `default_rng([seed, 5])`,
        so the layout, sensor and perturbation streams are untouched; without action noise (noise carries no
        information about the task) and without perturbations (a rollout must never change the real episode)."""
        if self.seed is None:
            raise RuntimeError(f"{type(self).__name__}.privileged_expert(): call reset(seed) first")
        if self._privileged_expert is None:
            expert = self.expert(np.random.default_rng([self.seed, 5]))
            expert.noise_std, expert.perturb_at = 0.0, None
            self._privileged_expert = expert
        return self._privileged_expert

    def expert_chunk(self, expert: "ScriptedExpert | None" = None,  # noqa: F821
                     horizon: int | None = None) -> np.ndarray:
        """(horizon, 4) float32 actions of a copy of `expert` (default `privileged_expert()`) stepping a copy of
        the simulator from the current state; neither the env nor `expert` changes."""
        expert = copy.deepcopy(expert if expert is not None else self.privileged_expert())
        horizon = self.action_spec.horizon if horizon is None else horizon
        real, actions = self.data, []
        self.data = copy.copy(real)  # MjData's copy is a deep copy: the experts read `task.data`, so swap it in
        try:
            for _ in range(horizon):
                actions.append(expert.act(self))
                self.gripper.step(self.model, self.data, actions[-1])
        finally:
            self.data = real
        return np.stack(actions).astype(np.float32)

    # ---- perturbations ---------------------------------------------------------------------------------------
    def perturb(self, kind: str = "default") -> None:
        """Mid-rollout perturbation. "displace": teleport the target object to a free random spot on the table;
        "drop": hold the gripper open for `drop_steps` steps (knocks a grasped object out); "default": drop if
        the target is held and `drop_is_safe()`, else displace."""
        kinds = ("default", "displace", "drop")
        if kind not in kinds:
            raise SpecError(f"perturb kind must be one of {kinds}, got {kind!r}")
        target = self.perturb_target()
        if kind == "default":
            kind = "drop" if self.is_held(target) and self.drop_is_safe() else "displace"
        if kind == "drop":
            self._drop_left = self.config.drop_steps
            return
        occupied = self.occupied_footprints(exclude=target)
        xy = sample_xy(self.perturb_rng, [self.footprint(target)], occupied, gap=0.03, lo=PERTURB_LO,
                       hi=PERTURB_HI)[0]
        is_sphere = self.model.geom_type[target.geom_id] == mujoco.mjtGeom.mjGEOM_SPHERE
        quat = self.data.xquat[target.body_id].copy() if is_sphere else yaw_quat(self.perturb_rng.uniform(-0.3, 0.3))
        target.set_pose(self.data, np.array([*xy, self.rest_height(target)]), quat)
        mujoco.mj_forward(self.model, self.data)

    def drop_is_safe(self) -> bool:
        """Whether an object dropped from the gripper now lands on free table (not leaning on the cup)."""
        return True

    def occupied_footprints(self, exclude: ObjectHandle | None = None) -> list[tuple[np.ndarray, float]]:
        """(xy, radius) of static things and free objects other than `exclude`, plus the gripper."""
        return [(self.gripper.ee_pos(self.data)[:2], 0.05)]

    def footprint(self, obj: ObjectHandle) -> float:
        """Radius of the object's footprint on the table (m)."""
        return float(self.model.geom_rbound[obj.geom_id])

    def rest_height(self, obj: ObjectHandle) -> float:
        """Centre height of `obj` resting on the table."""
        g = obj.geom_id
        size, kind = self.model.geom_size[g], self.model.geom_type[g]
        half = {int(mujoco.mjtGeom.mjGEOM_SPHERE): size[0], int(mujoco.mjtGeom.mjGEOM_CYLINDER): size[1]}.get(
            int(kind), size[2])
        return scene.TABLE_Z + float(half)

    # ---- privileged state helpers ----------------------------------------------------------------------------
    def is_held(self, obj: ObjectHandle) -> bool:
        """Both fingers touch `obj` and the fingers are not closed on nothing."""
        left, right = self.gripper.fingers_touching(self.data, obj.geoms)
        return left and right and self.gripper.opening(self.data) > 0.006

    @classmethod
    def describe(cls) -> str:
        """One line for `ppsmm tasks`: the instruction and the sensors."""
        specs = cls.specs_for(cls.Config())
        sensors = ", ".join(f"{k}{list(s.shape)}" for k, s in specs.items())
        return f'"{cls.instruction}"  [{sensors}]'

    def _check_action(self, action: np.ndarray) -> np.ndarray:
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (4,):
            raise SpecError(f"action must have shape (4,) = [dx, dy, dz, grip], got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise SpecError(f"action must be finite, got {action.tolist()}")
        return action

