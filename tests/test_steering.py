"""The steering rule v_base + gamma (v_task - v_ref) against hand-computed fields (paper Eq. 4)."""
import pytest
import torch

from ppsmm import flow
from ppsmm.steering import steer, steer_pair, steered_velocity
from tests.gaussians import mixture_velocity

BASE = mixture_velocity([0.5, 0.5], [-2.0, 2.0], [0.3, 0.3])
TASK = mixture_velocity([0.05, 0.95], [-2.0, 2.0], [0.3, 0.3])


def _noise(n=4_000, seed=0):
    return torch.randn(n, 1, 1, generator=torch.Generator().manual_seed(seed))


def test_hand_computed_residual():
    v = steered_velocity(torch.tensor([1.0]), torch.tensor([3.0]), torch.tensor([2.0]), 0.5)
    assert v.item() == 1.5


def test_gamma_zero_is_the_base_sampler_bit_for_bit():
    noise = _noise()
    base = flow.sample(BASE, noise)
    assert torch.equal(flow.sample(steer(BASE, TASK, BASE, 0.0), noise), base)


def test_identical_proxies_give_the_base_sampler_bit_for_bit():
    noise = _noise()
    base = flow.sample(BASE, noise)
    for gamma in (0.4, 1.0, 3.0):
        assert torch.equal(flow.sample(steer(BASE, TASK, TASK, gamma), noise), base)


def test_gamma_one_with_ref_equal_base_is_the_task_sampler():
    noise = _noise()
    steered = flow.sample(steer(BASE, TASK, BASE, 1.0), noise)
    # v_base + (v_task - v_base) equals v_task up to float rounding (measured max 4e-5 after 10 steps).
    assert torch.allclose(steered, flow.sample(TASK, noise), atol=1e-4)


def test_mode_share_rises_monotonically_with_gamma():
    noise = _noise(6_000, seed=3)
    shares = [(flow.sample(steer(BASE, TASK, BASE, g), noise) > 0).float().mean().item()
              for g in (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)]
    assert all(b > a for a, b in zip(shares, shares[1:])), shares
    assert abs(shares[0] - 0.5) < 0.03 and shares[-1] > 0.9


def test_pair_form_equals_three_function_form():
    noise = _noise(500)
    a = flow.sample(steer(BASE, TASK, BASE, 0.4), noise)
    b = flow.sample(steer_pair(BASE, lambda x, k: (TASK(x, k), BASE(x, k)), 0.4), noise)
    assert torch.equal(a, b)


@pytest.mark.parametrize("gamma", [-0.1, float("nan"), "0.4"])
def test_bad_gamma_is_an_error(gamma):
    with pytest.raises(ValueError, match="gamma"):
        steer(BASE, TASK, BASE, gamma)


def test_shape_mismatch_is_an_error_not_a_broadcast():
    with pytest.raises(ValueError, match="velocity shapes differ"):
        steered_velocity(torch.zeros(2, 15, 4), torch.zeros(1, 15, 4), torch.zeros(2, 15, 4), 0.4)
