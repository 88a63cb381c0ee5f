"""The paired expert (both proxies in one batched call) against two separate forward passes."""
import pytest
import torch

from ppsmm.models.action_expert import ActionExpert, ExpertConfig
from ppsmm.methods.pps.paired import PairedExpert, can_pair


def _experts(config=ExpertConfig()):
    torch.manual_seed(0)
    return ActionExpert(4, 15, config).eval(), ActionExpert(4, 15, config).eval()


@pytest.mark.parametrize("batch", [1, 7])
def test_paired_matches_two_calls_in_float32(batch):
    first, second = _experts()
    x, k, cond = torch.randn(batch, 15, 4), torch.rand(batch), torch.randn(2, batch, 5, 128)
    with torch.no_grad():
        want = torch.stack([first(x, k, cond[0]), second(x, k, cond[1])])
    got = PairedExpert(first, second)(x, k, cond)
    assert got.shape == (2, batch, 15, 4) and got.dtype == torch.float32
    torch.testing.assert_close(got, want, atol=2e-6, rtol=1e-5)


def test_paired_bf16_stays_within_tolerance():
    first, second = _experts()
    x, k, cond = torch.randn(3, 15, 4), torch.rand(3), torch.randn(2, 3, 5, 128)
    with torch.no_grad():
        want = torch.stack([first(x, k, cond[0]), second(x, k, cond[1])])
    got = PairedExpert(first, second, torch.bfloat16)(x, k, cond)
    assert (got - want).abs().max() < 0.05 * want.abs().max()


def test_identical_experts_give_identical_velocities():
    first, _ = _experts()
    x, k, c = torch.randn(4, 15, 4), torch.rand(4), torch.randn(1, 4, 5, 128)
    v = PairedExpert(first, first)(x, k, c.expand(2, -1, -1, -1))
    assert torch.equal(v[0], v[1])


def test_different_configs_cannot_pair():
    first, _ = _experts()
    other = ActionExpert(4, 15, ExpertConfig(depth=2))
    assert not can_pair(first, other)
    with pytest.raises(ValueError, match="identical configs"):
        PairedExpert(first, other)


def test_steered_policy_with_paired_experts_matches_two_calls(tiny_base, phone_demos):
    import numpy as np

    from ppsmm.bases import LocalBase
    from ppsmm.data import load_dataset
    from ppsmm.methods.pps import Steered
    from ppsmm.methods.shared import build_proxy

    base, data = LocalBase(tiny_base), load_dataset(phone_demos)
    torch.manual_seed(1)
    task, ref = build_proxy(data.sensor_specs, base), build_proxy(data.sensor_specs, base)
    obs, noise = data.observation(np.arange(3)), torch.randn(3, 15, 4, generator=torch.Generator().manual_seed(2))
    paired = Steered(base, data.instruction, task, ref, 0.7, bf16=False).act(obs, noise)
    two_calls = Steered(base, data.instruction, task, ref, 0.7, bf16=False, paired=False).act(obs, noise)
    np.testing.assert_allclose(paired, two_calls, atol=1e-4, rtol=1e-4)
