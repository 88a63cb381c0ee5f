"""The privileged-proxy upper bound and the first-chunk pick analysis (ppsmm.diagnostics.privileged, .first_chunk)."""
import functools

import numpy as np
import pytest
import torch

import tasks
from ppsmm import flow
from ppsmm.bases import make_base
from ppsmm.diagnostics.first_chunk import candidate_chunks, classify, first_chunk_set, pick_share
from ppsmm.diagnostics.privileged import TARGET_KEY, PrivilegedAlone, PrivilegedSteered, privileged_velocity
from ppsmm.evaluation import PRIVILEGED, run_episodes
from ppsmm.policies import BaseAlone, ChunkPolicy
from ppsmm.specs import SpecError
from ppsmm.vector_env import _handle

SEEDS = [1000, 1001, 1002]


@pytest.fixture(scope="module")
def base():
    return make_base()


@pytest.mark.parametrize("steps,jitter", [(10, False), (3, False), (10, True)])
def test_privileged_field_integrates_to_its_target(steps, jitter):
    g = torch.Generator().manual_seed(0)
    target = torch.randn(4, 15, 4, generator=g)
    for scale in (1.0, 5.0):
        noise = scale * torch.randn(4, 15, 4, generator=g)
        times = flow.time_grid(4, steps, jitter=jitter, generator=g)
        out = flow.sample(privileged_velocity(target), noise, steps, times)
        torch.testing.assert_close(out, target, rtol=0.0, atol=1e-5)
        assert not torch.allclose(noise, target, atol=0.1)  # the field moved it there


def test_privileged_field_rejects_another_shape():
    with pytest.raises(SpecError, match=r"expected the target's shape \(2, 15, 4\)"):
        privileged_velocity(torch.zeros(2, 15, 4))(torch.zeros(3, 15, 4), torch.ones(3))


@pytest.mark.parametrize("task,state", [("phone", {"ringing": (), "target": (3,)}),
                                        ("marble", {"marbles": (2, 3), "cup": (3,)})])
def test_privileged_rollout_leaves_the_episode_untouched(task, state):
    """The expert's chunk is planned on a copy: an episode that asks for it every chunk steps exactly as one that
    never does."""
    asked, plain = tasks.make(task), tasks.make(task)
    try:
        asked.reset(seed=1000), plain.reset(seed=1000)
        privileged = _handle(asked, {}, "privileged", None)  # the subprocess worker's command
        assert {k: v.shape for k, v in privileged.items()} == {"expert_chunk": (15, 4), "ee": (3,), **state}
        chunk = privileged["expert_chunk"]
        rng = np.random.default_rng(0)
        for step in range(20):
            if step % 8 == 0:
                assert asked.privileged()["expert_chunk"].shape == (15, 4)
            action = chunk[step] if step < 15 else rng.uniform(-0.02, 0.02, 4).astype(np.float32)
            obs_a, obs_p = asked.step(action)[0], plain.step(action)[0]
            assert np.array_equal(asked.data.qpos, plain.data.qpos)
            assert all(np.array_equal(obs_a[k], obs_p[k]) for k in obs_p)
    finally:
        asked.close(), plain.close()


def test_classifier_assigns_each_expert_chunk_to_itself(base):
    env = tasks.make("phone")
    try:
        env.reset(seed=1003)
        names, chunks = candidate_chunks(env)
        assert names == ["phone0", "phone1", "phone2"]
        np.testing.assert_array_equal(chunks[env.ringing], env.privileged()["expert_chunk"])
    finally:
        env.close()
    candidates = np.repeat(chunks[None], 3, 0)  # (S=3, N=3, H, A): seed i's chunk is candidate i
    pick, dist = classify(chunks, candidates, base.normalizer)
    assert pick.tolist() == [0, 1, 2] and np.allclose(dist[[0, 1, 2], [0, 1, 2]], 0.0)
    assert dist.min(1).max() == 0.0 and np.all(dist[~np.eye(3, dtype=bool)] > 0.1)


def test_privileged_alone_heads_for_the_ringing_phone(base):
    data = first_chunk_set("phone", SEEDS, base.normalizer)
    assert data.right.tolist() == data.privileged["ringing"].tolist()
    assert all(PRIVILEGED not in k for k in data.obs)
    result = pick_share(PrivilegedAlone(base.normalizer, base.action_spec), data, base.normalizer)
    assert result["right_share"] == 1.0 and result["right_distance"] < 1e-4


def test_privileged_steering_spans_the_base_and_the_oracle(base):
    """gamma = 0 is the base sampler bit for bit; gamma = 1 with the base as reference is the oracle alone."""
    data = first_chunk_set("phone", SEEDS[:2], base.normalizer)
    obs = {**data.obs, **{PRIVILEGED + k: v for k, v in data.privileged.items()}}
    noise = torch.randn(2, 15, 4, generator=torch.Generator().manual_seed(1))
    instruction = tasks.TASKS.get("phone").instruction
    np.testing.assert_array_equal(PrivilegedSteered(base, instruction, None, 0.0).act(obs, noise),
                                  BaseAlone(base, instruction).act(data.obs, noise))
    np.testing.assert_allclose(PrivilegedSteered(base, instruction, None, 1.0).act(obs, noise),
                               data.privileged["expert_chunk"], rtol=0.0, atol=1e-5)
    with pytest.raises(SpecError, match=TARGET_KEY):
        PrivilegedSteered(base, instruction, None, 0.4).act(data.obs, noise)


class KeyRecorder(ChunkPolicy):
    """Records the observation keys it is given and holds the gripper still (the expert's chunk if it has one)."""

    def __init__(self, reads_privileged: bool):
        self.reads_privileged, self.action_spec, self.seen = reads_privileged, tasks.make("phone").action_spec, set()

    def act(self, obs, noise):
        self.seen |= set(obs)
        if TARGET_KEY in obs:
            return np.asarray(obs[TARGET_KEY], np.float32)
        return np.zeros((noise.shape[0], self.action_spec.horizon, self.action_spec.dim), np.float32)


@pytest.mark.parametrize("asks", [False, True])
def test_privileged_state_reaches_only_a_policy_that_asks(asks):
    policy = KeyRecorder(asks)
    sensors = set(tasks.make("phone").sensor_specs)
    run_episodes(functools.partial(tasks.make, "phone", max_steps=16), policy, [1000, 1001], 2)
    privileged = {k for k in policy.seen if k.startswith(PRIVILEGED)}
    assert policy.seen - privileged == sensors
    assert privileged == ({PRIVILEGED + k for k in ("expert_chunk", "ee", "ringing", "target")} if asks else set())


def test_proxies_come_from_a_run_or_from_model_folders_not_both(base, tmp_path):
    from ppsmm.diagnostics.privileged import load_proxies

    assert load_proxies(base) == (None, None)
    with pytest.raises(ValueError, match="not both"):
        load_proxies(base, run=tmp_path, reference=tmp_path)
