"""Every registered task as a gymnasium env (`tasks.gym_envs`), and as lerobot-eval's env type `ppsmm`
(`tasks.lerobot_env`): ids, spaces, the evaluation's seeding, errors."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from ppsmm.dataset_layout import feature_name
from ppsmm.evaluation import episodes_of
from ppsmm.policies import ChunkPolicy
from ppsmm.registry import TASKS
from ppsmm.specs import SpecError
from tasks.gym_envs import TaskEnv, gym_id, gym_ids, register_gym_envs

ROOT = Path(__file__).resolve().parent.parent
SMALL = {"image_size": 16, "cloud_size": 16, "num_points": 32, "max_steps": 3}
"""small settings, each applied where the task's Config has the field."""
SEED = 1234


def small(name: str) -> dict:
    fields = {f.name for f in dataclasses.fields(TASKS.get(name).Config)}
    return {k: v for k, v in SMALL.items() if k in fields}


class FirstObservation(ChunkPolicy):
    """Holds still and keeps the observation of its first chunk: what the evaluation hands a policy at reset."""

    def __init__(self, action_spec):
        self.action_spec, self.first = action_spec, None

    def act(self, obs, noise: torch.Tensor) -> np.ndarray:  # obs {key: (B, ...)} -> (B, H, A) zeros
        if self.first is None:
            self.first = {k: v[0].copy() for k, v in obs.items()}
        return np.zeros(tuple(noise.shape), np.float32)


def check_makes_and_steps(name: str) -> None:
    """`gymnasium.make` (with gymnasium's env checker) builds task `name`; its observations are in the declared
    space under lerobot's names with the SensorSpecs' dtypes and shapes; it truncates at max_steps with an outcome."""
    env = gym.make(gym_id(name), render_mode="rgb_array", **small(name))
    try:
        task = env.unwrapped.ppsmm_task
        obs, info = env.reset(seed=SEED)
        assert set(obs) == {feature_name(k) for k in task.sensor_specs} and info["seed"] == SEED
        for key, spec in task.sensor_specs.items():
            assert (obs[feature_name(key)].dtype, obs[feature_name(key)].shape) == (np.dtype(spec.dtype), spec.shape)
        assert env.observation_space.contains(obs)
        assert env.action_space.shape == (task.action_spec.dim,) and env.action_space.dtype == np.float32
        hold = np.zeros(env.action_space.shape, np.float32)
        for step in range(1, task.max_steps + 1):
            obs, reward, terminated, truncated, info = env.step(hold)
            assert env.observation_space.contains(obs) and isinstance(reward, float)
            assert info["is_success"] is False and terminated is False and truncated is (step == task.max_steps)
        assert isinstance(info["outcome"], str) and info["outcome"] != "success"
        frame = env.render()
        assert frame.dtype == np.uint8 and np.array_equal(frame, obs["observation.images.front"])
        with pytest.raises(RuntimeError, match="call reset"):
            env.step(hold)
    finally:
        env.close()


def check_reset_is_the_evaluation_episode(name: str) -> None:
    """`reset(seed=S)` gives exactly the first observation that `ppsmm eval` hands a policy in episode S, and the
    same seed twice gives the same observation."""
    overrides = small(name)
    env = TaskEnv(name, **overrides)
    try:
        policy = FirstObservation(env.ppsmm_task.action_spec)
        episodes_of(name, policy, [SEED], 1, overrides)  # the evaluation's own code path, one in-process env
        obs, _ = env.reset(seed=SEED)
        assert set(obs) == {feature_name(k) for k in policy.first}
        for key, value in policy.first.items():
            got = obs[feature_name(key)]
            assert got.dtype == value.dtype and np.array_equal(got, value), key
        env.step(np.full(env.action_space.shape, 0.01, np.float32))  # move, so the reset has to undo it
        again, _ = env.reset(seed=SEED)
        assert all(np.array_equal(again[k], obs[k]) for k in obs)
        other, _ = env.reset(seed=SEED + 1)
        assert any(not np.array_equal(other[k], obs[k]) for k in obs)
    finally:
        env.close()


@pytest.mark.parametrize("name", TASKS.names())
def test_every_registered_task_makes_steps_and_stays_in_its_spaces(name):
    check_makes_and_steps(name)


@pytest.mark.parametrize("name", TASKS.names())
def test_reset_with_seed_s_is_episode_s_of_ppsmm_eval(name):
    check_reset_is_the_evaluation_episode(name)


def test_every_registered_task_has_a_registered_id():
    ids = gym_ids()
    assert len(set(ids)) == len(TASKS) and all(i in gym.envs.registry for i in ids)
    assert {"ppsmm/Phone-v0", "ppsmm/Marble-v0", "ppsmm/PreMarbleCupRed-v0"} <= set(ids)
    assert gym.envs.registry["ppsmm/Phone-v0"].kwargs == {"task": "phone"}


@pytest.mark.parametrize("name, message", [
    ("my task", r"no gymnasium id: task 'my task': expected a name of letters, digits"),
    ("pre_marble_cup_red", r"no gymnasium id for task 'pre_marble_cup_red': 'ppsmm/PreMarbleCupRed-v0' is task "
                           r"'pre-marble-cup-red''s"),
])
def test_a_name_without_its_own_id_is_skipped_with_a_warning(name, message):
    with TASKS.temporary(name, object), pytest.warns(UserWarning, match=message):
        assert len(register_gym_envs()) == len(TASKS) - 1  # nothing registered with gymnasium, nothing to undo
    assert gym.envs.registry["ppsmm/PreMarbleCupRed-v0"].kwargs == {"task": "pre-marble-cup-red"}


def test_a_plugin_task_gets_an_id_from_register_gym_envs():
    """`tests/plugins/beacon_task.py` (numpy alone, no gymnasium of its own) passes the same checks once
    `register_gym_envs()` has run after its import; in a fresh interpreter, so its registration does not linger."""
    code = ("import beacon_task, tasks; ids = tasks.register_gym_envs(); assert 'ppsmm/Beacon-v0' in ids, ids; "
            "from tests.test_gym_envs import check_makes_and_steps, check_reset_is_the_evaluation_episode; "
            "check_makes_and_steps('beacon'); check_reset_is_the_evaluation_episode('beacon'); print('ok')")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "tests" / "plugins"), str(ROOT)])}
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0 and done.stdout.endswith("ok\n"), done.stderr[-3000:]


def test_an_unseeded_reset_continues_from_the_last_seed():
    """gymnasium's convention: `reset(seed=S)`, then `reset()`, gives the same episodes every time."""
    first, second = TaskEnv("phone", image_size=16), TaskEnv("phone", image_size=16)
    try:
        runs = [(env.reset(seed=SEED), env.reset()) for env in (first, second)]
        (_, (obs_a, info_a)), (_, (obs_b, info_b)) = runs
        assert info_a["seed"] == info_b["seed"] != SEED and all(np.array_equal(obs_a[k], obs_b[k]) for k in obs_a)
    finally:
        first.close()
        second.close()


def test_an_expert_episode_terminates_with_is_success_and_the_outcome():
    env = TaskEnv("phone", image_size=16)
    try:
        env.reset(seed=SEED)
        expert, terminated, steps = env.ppsmm_task.expert(np.random.default_rng(SEED)), False, 0
        while not terminated:
            _, reward, terminated, truncated, info = env.step(expert.act(env.ppsmm_task))
            steps += 1
            assert not truncated, f"the expert did not succeed on seed {SEED} ({info.get('outcome')})"
        assert info["is_success"] is True and reward == 1.0 and info["outcome"].startswith("success")
        assert steps < env.ppsmm_task.max_steps
    finally:
        env.close()


@pytest.mark.parametrize("call, error, message", [
    (lambda e: e.step(np.zeros(3)), SpecError, r"phone: action expected shape \(4,\), got \(3,\)"),
    (lambda e: e.step(np.zeros((1, 4))), SpecError, r"action expected shape \(4,\), got \(1, 4\)"),
    (lambda e: e.step([0.0, np.nan, 0.0, 1.0]), SpecError, r"action expected finite values, got \[0.0, nan, 0.0, 1.0"),
    (lambda e: e.step(["left", 0, 0, 0]), SpecError, r"action expected a float array of shape \(4,\), got list"),
    (lambda e: e.reset(seed=-1), SpecError, r"seed: expected None or an integer from 0 to 4294967295 .* got -1"),
    (lambda e: e.reset(seed=2**32), SpecError, r"seed: expected .* got 4294967296"),
    (lambda e: e.reset(seed=1.5), SpecError, r"seed: expected .* got 1.5"),
    (lambda e: e.reset(seed=0, options={"image_size": 32}), SpecError, r"options: .* not per reset"),
], ids=["short-action", "batched-action", "nan-action", "text-action", "negative-seed", "seed-over-32-bit",
        "float-seed", "reset-options"])
def test_bad_input_names_what_was_expected_and_what_came(call, error, message):
    env = TaskEnv("phone", image_size=16)
    try:
        env.reset(seed=0)
        with pytest.raises(error, match=message):
            call(env)
    finally:
        env.close()


@pytest.mark.parametrize("kwargs, message", [
    ({"imagesize": 16}, r"unknown config key\(s\) \['imagesize'\] for task PhoneTask"),
    ({"obs_type": "pixels"}, r"obs_type: expected one of \('features', 'pixels_agent_pos'\), got 'pixels'"),
    ({"render_mode": "ansi"}, r"render_mode: expected None or 'rgb_array', got 'ansi'"),
    ({"render_camera": "top"}, r"render_camera: expected one of \['front', 'wrist'\], got 'top'"),
])
@pytest.mark.filterwarnings("ignore:.*not in the possible render_modes")  # gymnasium's, before ours
def test_bad_options_name_the_option(kwargs, message):
    with pytest.raises(SpecError, match=message):
        gym.make("ppsmm/Phone-v0", **kwargs)


def test_step_before_reset_says_so():
    env = TaskEnv("phone", image_size=16)
    with pytest.raises(RuntimeError, match="phone: call reset\\(\\) before step\\(\\) \\(no episode started yet\\)"):
        env.step(np.zeros(4, np.float32))
    env.close()


def test_lerobot_builds_reads_and_seeds_the_env_as_lerobot_eval_does():
    """lerobot's own `make_env` on `--env.type=ppsmm`: the policy features it derives, the observation it reads
    (`preprocess_observation`), seed i = episode i, and a success in `final_info` as `lerobot_eval.rollout` reads it."""
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import env_to_policy_features, preprocess_observation

    from tasks.lerobot_env import PpsmmEnv

    cfg = PpsmmEnv(task="phone", overrides={"image_size": 16})
    assert {k: (f.type.value, f.shape) for k, f in env_to_policy_features(cfg).items()} == {
        "action": ("ACTION", (4,)), "observation.images.front": ("VISUAL", (3, 16, 16)),
        "observation.images.wrist": ("VISUAL", (3, 16, 16)), "observation.state": ("STATE", (4,))}
    vec = make_env(cfg, n_envs=2)["ppsmm"][0]
    try:
        assert vec.envs[0].task_description == "pick up the ringing phone"
        obs, _ = vec.reset(seed=[SEED, SEED + 1])
        read = preprocess_observation(obs)
        one = TaskEnv("phone", image_size=16)
        for i in range(2):
            own, _ = one.reset(seed=SEED + i)
            assert torch.equal(read["observation.state"][i], torch.from_numpy(own["observation.state"]))
            front = torch.from_numpy(own["observation.images.front"]).permute(2, 0, 1).float() / 255
            assert torch.equal(read["observation.images.front"][i], front)
        one.close()
        tasks_ = [env.unwrapped.ppsmm_task for env in vec.envs]
        experts = [t.expert(np.random.default_rng(SEED)) for t in tasks_]
        for _ in range(tasks_[0].max_steps):
            _, _, terminated, _, info = vec.step(np.stack([e.act(t) for e, t in zip(experts, tasks_)]))
            if terminated[0]:
                break
        assert terminated[0] and bool(info["final_info"]["is_success"][0])
    finally:
        vec.close()


@pytest.mark.slow  # collect 2 demos, lerobot's ACT for 2 steps, lerobot-eval of 2 episodes: ~50 s on 2 cores
def test_lerobot_eval_runs_a_lerobot_policy_on_a_ppsmm_task(tmp_path):
    """docs/lerobot.md's lerobot-eval command, on 16-pixel cameras."""
    from ppsmm.cli import main

    data, act, out = tmp_path / "phone", tmp_path / "act", tmp_path / "eval"
    assert main(["collect", "--task", "phone", "--episodes", "2", "--out", str(data), "--set", "image_size=16"]) == 0
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TORCH_HOME": str(tmp_path / "torch-home"),
           "PYTHONPATH": str(ROOT)}  # this checkout's `tasks`, wherever the package is installed from
    train = ["--policy.type=act", "--policy.pretrained_backbone_weights=null", "--policy.chunk_size=15",
             "--policy.n_action_steps=8", "--policy.device=cpu", "--policy.push_to_hub=false",
             "--dataset.repo_id=ppsmm/phone", f"--dataset.root={data}", "--num_workers=0", "--eval_freq=0",
             f"--output_dir={act}", "--steps=2", "--batch_size=2"]
    done = subprocess.run([sys.executable, "-m", "lerobot.scripts.lerobot_train", *train], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=540)
    assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    evaluate = [f"--policy.path={act}/checkpoints/last/pretrained_model", "--env.discover_packages_path=tasks",
                "--env.type=ppsmm", "--env.task=phone", "--env.overrides={image_size: 16, max_steps: 10}",
                "--eval.n_episodes=2", "--eval.batch_size=2", "--policy.device=cpu", "--seed=1000",
                f"--output_dir={out}"]
    done = subprocess.run([sys.executable, "-c", "from lerobot.scripts.lerobot_eval import main; main()",
                           *evaluate], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=540)
    assert done.returncode == 0, (done.stdout + done.stderr)[-3000:]
    overall = json.loads((out / "eval_info.json").read_text())["overall"]
    assert overall["n_episodes"] == 2 and len(overall["video_paths"]) == 2
