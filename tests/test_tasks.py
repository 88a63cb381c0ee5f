"""Every registered task: observation contract, determinism, expert success (fast: 2 seeds; slow: 100 seeds)."""
from __future__ import annotations

import numpy as np
import pytest

import tasks
from ppsmm.registry import TASKS, RegistryError
from ppsmm.specs import SpecError

NAMES = TASKS.names()


def _check_obs(obs: dict, specs: dict) -> None:
    assert set(obs) == set(specs), f"keys {sorted(obs)} != specs {sorted(specs)}"
    for key, spec in specs.items():
        assert obs[key].shape == spec.shape, f"{key}: shape {obs[key].shape} != {spec.shape}"
        assert obs[key].dtype == np.dtype(spec.dtype), f"{key}: dtype {obs[key].dtype} != {spec.dtype}"
        assert np.all(np.isfinite(obs[key])), f"{key} has NaN/Inf"


def _rollout(task: tasks.TableTopTask, seed: int, actions: np.ndarray) -> list[dict]:
    obs, info = task.reset(seed=seed)
    assert info["success"] is False
    out = [obs]
    for action in actions:
        obs, reward, terminated, truncated, info = task.step(action)
        assert isinstance(info["success"], bool) and reward in (0.0, 1.0)
        assert terminated == info["success"]
        out.append(obs)
    return out


@pytest.mark.parametrize("name", NAMES)
def test_task_contract_and_determinism(name: str) -> None:
    task = tasks.make(name, image_size=32)
    try:
        assert task.action_spec.dim == task.action_space.shape[0] == 4 and task.instruction
        rng = np.random.default_rng(0)
        actions = rng.uniform(task.action_space.low, task.action_space.high, (5, 4)).astype(np.float32)
        first = _rollout(task, 7, actions)
        for obs in first:
            _check_obs(obs, task.sensor_specs)
            assert task.observation_space.contains(obs)
        second = _rollout(task, 7, actions)
        for a, b in zip(first, second):
            for key in a:
                assert np.array_equal(a[key], b[key]), f"{key} differs between two runs of seed 7"
        other = task.reset(seed=8)[0]
        assert not np.array_equal(other["rgb/front"], first[0]["rgb/front"]), "seeds 7 and 8 give the same layout"
    finally:
        task.close()


@pytest.mark.parametrize("name", NAMES)
def test_expert_succeeds_on_two_seeds(name: str) -> None:
    task = _small(name)
    try:
        assert [_run_expert(task, seed) for seed in (0, 1)] == [True, True]
    finally:
        task.close()


@pytest.mark.slow
@pytest.mark.parametrize("name", NAMES)
def test_expert_success_rate_100_seeds(name: str) -> None:
    task = _small(name)
    try:
        rate = np.mean([_run_expert(task, seed) for seed in range(100)])
    finally:
        task.close()
    assert rate >= 0.95, f"{name}: expert success {rate:.2f} < 0.95 on seeds 0-99"


def _small(name: str) -> tasks.TableTopTask:
    """The task with tiny images: the experts read simulator state only, so their success does not change."""
    fields = TASKS.get(name).Config.__dataclass_fields__
    return tasks.make(name, image_size=16, **({"cloud_size": 16} if "cloud_size" in fields else {}))


def _run_expert(task: tasks.TableTopTask, seed: int) -> bool:
    task.reset(seed=seed)
    expert = task.expert(np.random.default_rng(seed + 1000))
    for _ in range(task.max_steps):
        _, _, terminated, truncated, info = task.step(expert.act(task))
        if terminated or truncated:
            return bool(info["success"])
    return False


def test_expert_recovers_from_every_perturbation() -> None:
    task = tasks.make("pre-marble-cup-red", image_size=16, perturb_prob=1.0)
    try:
        for seed in (0, 1, 2):
            task.reset(seed=seed)
            expert = task.expert(np.random.default_rng(seed))
            start = task.perturb_target().pos(task.data)
            for _ in range(expert.perturb_at + 1):
                task.step(expert.act(task))
            assert expert.perturb_at is not None
            moved = np.linalg.norm(task.perturb_target().pos(task.data)[:2] - start[:2]) > 0.01
            assert moved or task._drop_left > 0, "the perturbation neither moved nor dropped the marble"
            assert _continue(task, expert), f"seed {seed}: no recovery after the perturbation"
    finally:
        task.close()


def _continue(task: tasks.TableTopTask, expert) -> bool:
    while task.steps < task.max_steps:
        _, _, terminated, _, info = task.step(expert.act(task))
        if terminated:
            return True
    return False


@pytest.mark.parametrize("name", tasks.PRETRAIN_TASKS)
def test_suite_outcomes_label_how_an_episode_ended(name: str) -> None:
    """Idle arm: nothing grasped / pushed; the expert: success. The labels feed the base's failure breakdown."""
    task = _small(name)
    try:
        task.reset(seed=0)
        for _ in range(2):
            task.step(np.zeros(4, np.float32))
        assert task.outcome() == ("target not moved" if "push" in name else "nothing grasped")
        assert _run_expert(task, 0) and task.outcome() == "success"
    finally:
        task.close()


def test_suite_outcome_tells_a_wrong_object_from_a_missed_placement() -> None:
    cup = _small("pre-block-cup-yellow")
    try:
        cup.reset(seed=0)
        expert = cup.expert(np.random.default_rng(0))
        for _ in range(cup.max_steps):  # the expert grasps the target and carries it up; stop once it is held
            cup.step(expert.act(cup))
            if cup.target_held:
                break
        assert not cup.target_lifted and cup.outcome() == "held the target, below the lift height"
        for _ in range(cup.max_steps):  # ... and once it is aloft
            cup.step(expert.act(cup))
            if cup.target_lifted:
                break
        assert cup.outcome() == "lifted the target, not in the cup"
        cup.objects["target"], cup.objects["distractor0"] = cup.objects["distractor0"], cup.objects["target"]
        cup.step(np.array([0, 0, 0, 1], np.float32))  # still held: now a wrong-coloured block is aloft
        assert cup.outcome() == "lifted a wrong object"
        cup.objects["target"], cup.objects["distractor0"] = cup.objects["distractor0"], cup.objects["target"]
        cup.reset(seed=0)
        expert = cup.expert(np.random.default_rng(0))
        expert.target = lambda t: t.objects["distractor0"]
        for _ in range(cup.max_steps):  # the expert grasps a wrong-coloured block; stop before it is aloft
            cup.step(expert.act(cup))
            if cup.wrong_held:
                break
        assert cup.outcome() == "grasped a wrong object, not lifted"
    finally:
        cup.close()


def test_pretraining_suite_emits_only_base_sensors() -> None:
    assert len(tasks.PRETRAIN_TASKS) >= 6 and all(n.startswith("pre-") for n in tasks.PRETRAIN_TASKS)
    for name in tasks.PRETRAIN_TASKS:
        specs = TASKS.get(name).specs_for(TASKS.get(name).Config())
        assert set(specs) == {"rgb/front", "rgb/wrist", "state/ee"}, name


def test_make_rejects_unknown_names_and_bad_input() -> None:
    with pytest.raises(SpecError, match="imgsize.*valid keys"):
        tasks.make("marble", imgsize=32)
    with pytest.raises(RegistryError, match="marble"):
        tasks.make("marbel")
    with pytest.raises(SpecError, match="ringing_index"):
        tasks.make("phone", ringing_index=3)
    task = tasks.make("pre-block-lift-green", image_size=16)
    try:
        task.reset(seed=0)
        with pytest.raises(SpecError, match=r"shape \(4,\)"):
            task.step(np.zeros(3))
        with pytest.raises(SpecError, match="perturb kind"):
            task.perturb("explode")
    finally:
        task.close()


def test_a_render_larger_than_the_offscreen_buffer_is_refused() -> None:
    # OpenGL reads a larger rectangle without complaint and leaves the pixels outside the buffer as they were
    # (uninitialised memory): the point-cloud pretraining once read a 96 px depth image of the suite's 64 px scenes.
    task = tasks.make("pre-marble-cup-red")
    try:
        task.reset(seed=0)
        assert task.rig.max_size == task.render_size() == 64
        with pytest.raises(ValueError, match=r"camera 'front'.*expected 1 to 64.*got 96"):
            task.rig.render(task.data, "front", 96, depth=True)
        depth = task.rig.render(task.data, "front", 64, depth=True).depth
        assert np.isfinite(depth).all() and depth.min() > 0
    finally:
        task.close()


@pytest.mark.slow  # ~9 s: each spawned worker imports ppsmm, whose __init__ imports torch
def test_vector_task_matches_single_process_and_runs_experts() -> None:
    from ppsmm.vector_env import VectorTask

    single = tasks.make("phone", image_size=16)
    try:
        expected = [single.reset(seed=s)[0] for s in (3, 4)]
    finally:
        single.close()
    with VectorTask("phone", {"image_size": 16}, num_envs=2) as vec:
        assert vec.sensor_specs == single.sensor_specs and vec.max_steps == single.max_steps
        for got, want in zip(vec.reset([3, 4]), expected):
            assert all(np.array_equal(got[k], want[k]) for k in want)
        vec.start_experts([0, 1])
        obs, reward, terminated, truncated, infos = vec.step(vec.expert_actions())
        assert reward.shape == terminated.shape == (2,) and len(obs) == len(infos) == 2
        with pytest.raises(ValueError, match=r"shape \(2, 4\)"):
            vec.step(np.zeros((2, 3)))
        with pytest.raises(SpecError, match="finite"):  # raised in the worker, re-raised here
            vec.step(np.full((2, 4), np.nan))
