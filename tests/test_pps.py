"""PPS on a real (tiny) base and trained proxies: the exactness properties of the steered sampler, the
reference distillation and clear errors for bad inputs."""
import numpy as np
import pytest
import torch

from ppsmm import flow
from ppsmm.bases import LocalBase
from ppsmm.data import load_dataset
from ppsmm.models.action_expert import ExpertConfig
from ppsmm.models.flow_policy import PolicyConfig
from ppsmm.methods import RunContext, load_run, train_run
from ppsmm.methods.pps import Steered
from ppsmm.methods.pps.stages import base_trajectories, distillation_loss
from ppsmm.methods.shared import build_proxy, copy_proxy
from ppsmm.policies import BaseAlone
from ppsmm.specs import ActionSpec, FlowSchedule, SpecError
from ppsmm.training import TrainConfig, train

TINY = TrainConfig(steps=4, batch_size=8, warmup=1, checkpoint_every=2, log_every=2, bf16=False)


@pytest.fixture(scope="module")
def setup(tiny_base, phone_demos, tmp_path_factory):
    base = LocalBase(tiny_base)
    data = load_dataset(phone_demos)
    run = tmp_path_factory.mktemp("pps_run")
    train_run("pps", RunContext("phone", data, base, run, TINY), {"instruction": data.instruction})
    return base, data, run


def _obs(data, n=3):
    return data.observation(np.arange(n))


def test_gamma_zero_gives_exactly_the_base(setup):
    base, data, run = setup
    policy, _ = load_run(run, base, gamma=0.0)
    noise = torch.randn(3, 15, 4, generator=torch.Generator().manual_seed(0))
    expected = BaseAlone(base, data.instruction).act(_obs(data), noise)
    assert np.array_equal(policy.act(_obs(data), noise), expected)


def test_identical_proxies_give_exactly_the_base(setup):
    base, data, run = setup
    policy, _ = load_run(run, base, gamma=0.4)
    same = Steered(base, data.instruction, policy.reference, copy_proxy(policy.reference).eval(), 0.4)
    noise = torch.randn(3, 15, 4, generator=torch.Generator().manual_seed(1))
    assert np.array_equal(same.act(_obs(data), noise), BaseAlone(base, data.instruction).act(_obs(data), noise))


def test_steering_changes_actions_when_the_proxies_differ(setup):
    base, data, run = setup
    policy, _ = load_run(run, base, gamma=0.4)
    noise = torch.randn(3, 15, 4, generator=torch.Generator().manual_seed(2))
    steered, plain = policy.act(_obs(data), noise), BaseAlone(base, data.instruction).act(_obs(data), noise)
    assert steered.shape == (3, 15, 4) and np.isfinite(steered).all()
    assert np.abs(steered - plain).max() > 1e-4


def test_base_trajectories_are_cached_and_on_policy(setup, tmp_path):
    base, data, _ = setup
    cache = tmp_path / "traj.safetensors"
    traj = base_trajectories(base, data, cache, seed=0)
    n = data.num_frames
    assert traj["x"].shape == (n, 10, 15, 4) and traj["k"].shape == (n, 10)
    # the recorded velocity is the base's at the recorded state: the path is the base's own sampler
    frame = 0
    v = base.velocity(traj["x"][frame:frame + 1, 3], traj["k"][frame:frame + 1, 3], data.observation(np.array([0])),
                      [data.instruction])
    assert torch.allclose(v, traj["v"][frame:frame + 1, 3], atol=1e-5)
    assert torch.equal(base_trajectories(base, data, cache, seed=99)["x"], traj["x"])  # computed once


def test_distillation_brings_the_reference_to_the_base(setup, tmp_path):
    """Velocity error on held-out frames after distillation vs an untrained proxy (the issue asks for the ratio)."""
    base, data, _ = setup
    traj = base_trajectories(base, data, tmp_path / "traj.safetensors", seed=0)
    # a narrow proxy keeps this a fast-tier test; the property does not depend on the width
    small = PolicyConfig(keys=("rgb/front", "state/ee"), token_dim=32, expert=ExpertConfig(width=32, depth=1, heads=2))
    torch.manual_seed(0)  # the untrained error depends on the initialisation: fix it so the test is deterministic
    ref = build_proxy(data.sensor_specs, base, small)
    held_out = data.num_frames - 8
    train_data_loss = distillation_loss(ref, data, {k: v[:held_out] for k, v in traj.items()}, 16)

    def error():
        with torch.no_grad():
            frames = torch.arange(held_out, data.num_frames)
            cond = ref.condition({k: torch.from_numpy(v) for k, v in data.observation(frames.numpy(),
                                                                                      ref.obs_encoder.keys).items()})
            errs = [((ref.velocity(traj["x"][frames, i], traj["k"][frames, i], cond) - traj["v"][frames, i]) ** 2)
                    .mean() for i in range(10)]
            return torch.stack(errs).mean().item()

    before = error()
    train(ref, train_data_loss, TrainConfig(steps=60, batch_size=16, lr=2e-3, warmup=10, checkpoint_every=60,
                                            log_every=30, bf16=False), tmp_path / "distill")
    after = error()
    print(f"held-out velocity MSE: untrained {before:.4f}, distilled {after:.4f}, ratio {after / before:.3f}")
    assert after < 0.25 * before, (before, after)


def test_bad_inputs_are_clear_errors(setup, tmp_path):
    base, data, run = setup
    with pytest.raises(ValueError, match="gamma"):
        load_run(run, base, gamma=-0.1)
    with pytest.raises(SpecError, match="trained for task 'phone', got --task 'marble'"):
        load_run(run, base, gamma=0.4, task="marble")
    with pytest.raises(SpecError, match="lacks observation keys"):
        data.require_keys(["pointcloud/front"])

    class OtherBase:
        action_spec, schedule = ActionSpec(dim=4, horizon=10), FlowSchedule()

    policy, _ = load_run(run, base, gamma=0.4)
    with pytest.raises(SpecError, match=r"\(A1\).*action horizon: base=10 vs task_proxy=15"):
        Steered(OtherBase(), data.instruction, policy.task_proxy, policy.reference, 0.4)


def test_training_time_counts_the_base_trajectories(tiny_base, phone_demos, tmp_path):
    from ppsmm.bases import LocalBase
    from ppsmm.checkpoint import read_timings
    from ppsmm.data import load_dataset
    from ppsmm.methods import RunContext, train_run
    from ppsmm.methods.common import stage_seconds
    from ppsmm.training import TrainConfig

    ctx = RunContext(task="phone", data=load_dataset(phone_demos), base=LocalBase(tiny_base), run_dir=tmp_path / "run",
                     train=TrainConfig(steps=1, batch_size=4, warmup=1))
    train_run("pps", ctx, {"instruction": ctx.data.instruction})
    timings = read_timings(ctx.run_dir)
    assert set(timings) == {"base_trajectories"} and timings["base_trajectories"] > 0
    assert stage_seconds(ctx.run_dir) > timings["base_trajectories"]


def test_several_rollouts_per_frame_use_fresh_noise(setup, tmp_path):
    base, data, _ = setup
    traj = base_trajectories(base, data, tmp_path / "traj2.safetensors", seed=0, rollouts=2)
    n = data.num_frames
    assert traj["x"].shape[0] == 2 * n and torch.equal(traj["frame"], torch.arange(n).repeat(2))
    assert not torch.allclose(traj["x"][:n, 0], traj["x"][n:, 0])  # other noise for the same frame


def test_all_states_batch_equals_the_base_state_by_state(setup, tmp_path):
    """The all-visited-states distillation batch: each (observation, state) pair is regressed onto exactly what the
    base returns for that observation at that state; k = 1 is left out when asked."""
    from ppsmm.methods.pps.config import DistillConfig

    base, data, _ = setup
    traj = base_trajectories(base, data, tmp_path / "traj3.safetensors", seed=0, rollouts=2)
    seen = {}

    class Recorder(torch.nn.Module):
        """A reference whose velocity records its inputs, so the batch the loss builds can be checked."""

        def __init__(self, proxy):
            super().__init__()
            self.proxy, self.obs_encoder = proxy, proxy.obs_encoder

        def condition(self, obs):
            seen["frames"] = obs["state/ee"]
            return self.proxy.condition(obs)

        def velocity(self, x, k, cond):
            seen.update(x=x, k=k)
            return torch.zeros_like(x)

    proxy = build_proxy(data.sensor_specs, base, PolicyConfig(keys=("rgb/front", "state/ee"), token_dim=32,
                                                              expert=ExpertConfig(width=32, depth=1, heads=2)))
    loss_fn = distillation_loss(Recorder(proxy), data, traj, 18, config=DistillConfig(all_states=True,
                                                                                      drop_noise_state=True))
    loss, _ = loss_fn(0, torch.Generator().manual_seed(0))
    assert seen["x"].shape == (2 * 9, 15, 4)  # 18 // 9 observations x 9 states (k = 1 dropped)
    assert (seen["k"] < 1.0).all()
    state_of_obs = seen["frames"].repeat_interleave(9, dim=0)
    for j in range(len(seen["x"])):
        frame = int(np.flatnonzero((data.observation(np.arange(data.num_frames), ["state/ee"])["state/ee"]
                                    == state_of_obs[j].numpy()).all(1))[0])
        v = base.velocity(seen["x"][j:j + 1], seen["k"][j:j + 1], data.observation(np.array([frame])),
                          [data.instruction])
        row = ((traj["x"] == seen["x"][j]).flatten(2).all(2)).nonzero()[0]
        assert int(traj["frame"][row[0]]) == frame
        assert torch.allclose(v, traj["v"][row[0], row[1]][None], atol=1e-5)
    # the loss is the mean square of the base's velocities at those states (the recorder predicts zero)
    assert torch.isclose(loss, torch.stack([traj["v"][tuple(((traj["x"] == x).flatten(2).all(2)).nonzero()[0])]
                                            for x in seen["x"]]).pow(2).mean(), atol=1e-6)


@pytest.mark.parametrize("bad", [dict(rollouts=0), dict(rollouts=True), dict(all_states="yes")])
def test_bad_distill_config_names_the_key(bad):
    from ppsmm.methods.pps.config import DistillConfig

    with pytest.raises(ValueError, match=f"distill.{next(iter(bad))}"):
        DistillConfig(**bad)
