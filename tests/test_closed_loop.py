"""Stage-1 observations from the base's own closed loop, and options that enter keys only when set."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from ppsmm.provenance import KEYED_WHEN_SET, config_key
from ppsmm.methods.pps.config import DistillConfig, PPSConfig


def test_an_option_keyed_when_set_leaves_earlier_keys_unchanged():
    assert config_key(DistillConfig()) == {"rollouts": 1, "all_states": False, "drop_noise_state": False}
    assert config_key(DistillConfig(closed_loop_episodes=3))["closed_loop_episodes"] == 3

    @dataclasses.dataclass(frozen=True)
    class Outer:
        inner: DistillConfig = DistillConfig()
        extra: tuple = dataclasses.field(default=(1, 2), metadata={KEYED_WHEN_SET: True})

    assert config_key(Outer()) == {"inner": config_key(DistillConfig())}
    assert config_key(Outer(extra=(3,)))["extra"] == (3,)


@pytest.mark.parametrize("bad", [-1, 10_001, True, 2.0])
def test_closed_loop_episodes_are_checked(bad):
    with pytest.raises(ValueError, match="distill.closed_loop_episodes"):
        DistillConfig(closed_loop_episodes=bad)


def test_recorded_closed_loop_frames_join_the_demos_for_stage_one_only(local, phone_demos, tmp_path):
    from ppsmm.data import load_dataset
    from ppsmm.methods.pps.closed_loop import base_observations, with_observations

    data = load_dataset(phone_demos)
    cache = tmp_path / "closed.safetensors"
    frames = base_observations(local, "phone", data.instruction, list(data.obs), 2, cache, num_envs=2,
                               task_overrides={"max_steps": 16})
    n = len(frames["rgb/front"])
    assert n == 2 * 16 // local.action_spec.execute_steps  # one observation per chunk of each episode
    assert {k: v.dtype for k, v in frames.items()} == {k: v.dtype for k, v in data.obs.items()}
    again = base_observations(local, "phone", data.instruction, list(data.obs), 2, cache)  # cached, no rollout
    assert all(np.array_equal(again[k], frames[k]) for k in frames)

    both = with_observations(data, frames)
    assert both.num_frames == data.num_frames + n and both.num_episodes == data.num_episodes + 1
    assert all(np.array_equal(both.obs[k][:data.num_frames], data.obs[k]) for k in data.obs)
    assert np.array_equal(both.obs["audio/mics"][data.num_frames:], frames["audio/mics"])
    assert not both.actions[data.num_frames:].any() and both.root is None
    with pytest.raises(ValueError, match="audio/mics"):
        with_observations(data, {k: v for k, v in frames.items() if k != "audio/mics"})


def test_pps_distils_on_the_closed_loop_frames_too(local, phone_demos, tmp_path, monkeypatch):
    from ppsmm.data import load_dataset
    from ppsmm.methods import pps
    from ppsmm.methods.common import RunContext
    from ppsmm.methods.pps import closed_loop
    from ppsmm.methods.pps.method import PPS
    from ppsmm.models.action_expert import ExpertConfig
    from ppsmm.models.flow_policy import PolicyConfig
    from ppsmm.training import TrainConfig

    real = closed_loop.base_observations
    monkeypatch.setattr(pps.method, "base_observations",
                        lambda *a, **kw: real(*a, **kw, num_envs=1, task_overrides={"max_steps": 8}))
    data = load_dataset(phone_demos)
    ctx = RunContext(task="phone", data=data, base=local, run_dir=tmp_path / "run",
                     train=TrainConfig(steps=2, batch_size=4),
                     proxy=PolicyConfig(token_dim=32, expert=ExpertConfig(width=32, depth=1, heads=2)))
    ctx.run_dir.mkdir()
    pps_method = PPS(PPSConfig(distill=DistillConfig(closed_loop_episodes=1)))
    stage_one = pps_method._distill_data(ctx)
    assert stage_one.num_frames == data.num_frames + 8 // local.action_spec.execute_steps
    traj = pps_method._trajectories(ctx, stage_one)
    assert traj["x"].shape[0] == stage_one.num_frames
    assert (ctx.run_dir / "closed_loop_observations.safetensors").is_file()
    assert torch.isfinite(traj["v"]).all()
