"""Flow matching helpers and the Euler sampler against exact Gaussian velocity fields."""
import pytest
import torch

from ppsmm import flow
from tests.gaussians import mixture_velocity


def test_noising_and_target_hand_computed():
    a = torch.tensor([[[1.0, -2.0]]])
    eps = torch.tensor([[[0.5, 0.5]]])
    k = torch.tensor([0.25])
    assert torch.allclose(flow.noise_actions(a, eps, k), torch.tensor([[[0.875, -1.375]]]))
    assert torch.equal(flow.velocity_target(a, eps), torch.tensor([[[-0.5, 2.5]]]))


def test_integrating_the_target_velocity_recovers_the_action():
    # On the linear path d x_k / dk = eps - a is constant, so Euler is exact for any step count.
    a, eps = torch.randn(4, 15, 4), torch.randn(4, 15, 4)
    out = flow.sample(lambda x, k: flow.velocity_target(a, eps), eps, steps=10)
    assert torch.allclose(out, a, atol=1e-5)


def test_time_sampling_matches_beta_1p5_1():
    k = flow.sample_time(200_000, torch.Generator().manual_seed(0))
    assert k.min() >= 0.001 and k.max() <= 1.0
    # Beta(1.5, 1): mean 0.6, P(x < 0.5) = 0.5^1.5; shifted by *0.999 + 0.001.
    assert abs(k.mean().item() - (0.6 * 0.999 + 0.001)) < 3e-3
    assert abs((k < 0.5 * 0.999 + 0.001).float().mean().item() - 0.5**1.5) < 3e-3


def test_time_grid_uniform_and_jittered():
    grid = flow.time_grid(3, steps=10)
    assert torch.allclose(grid[0], torch.linspace(1, 0, 11))
    jit = flow.time_grid(500, steps=10, jitter=True, generator=torch.Generator().manual_seed(0))
    assert torch.all(jit[:, 0] == 1) and torch.all(jit[:, -1] == 0)
    assert torch.all(jit[:, :-1] > jit[:, 1:])  # strictly decreasing
    lo, hi = torch.linspace(0.9, 0.0, 10), torch.linspace(1.0, 0.1, 10)
    inner = jit[:, 1:10]
    assert torch.all(inner > lo[1:]) and torch.all(inner <= hi[1:])
    assert inner.std(dim=0).min() > 0.02  # really jittered


def test_trajectory_records_every_visited_state():
    calls = []
    traj = flow.sample_trajectory(lambda x, k: calls.append(k) or torch.ones_like(x), torch.zeros(2, 15, 4))
    assert traj.x.shape == (10, 2, 15, 4) and traj.k.shape == (10, 2) and traj.v.shape == (10, 2, 15, 4)
    assert torch.allclose(traj.k[:, 0], torch.linspace(1, 0.1, 10))
    assert torch.allclose(traj.actions, -torch.ones(2, 15, 4))
    assert len(calls) == 10


def test_wrong_time_grid_shape_is_an_error():
    with pytest.raises(ValueError, match="times must have shape"):
        flow.sample(lambda x, k: x, torch.zeros(2, 15, 4), steps=10, times=torch.zeros(2, 5))


# Euler's discretisation error shrinks the spread at 10 steps: measured std 0.433 (10 steps), 0.466 (20),
# 0.495 (100) for a N(1.5, 0.5^2) target, seed 1, 20k samples. The mean is unaffected.
@pytest.mark.parametrize("steps,std_tol", [(10, 0.08), (100, 0.01)])
def test_sampler_reproduces_a_gaussian(steps, std_tol):
    v = mixture_velocity([1.0], [1.5], [0.5])
    x = flow.sample(v, torch.randn(20_000, 1, 1, generator=torch.Generator().manual_seed(1)), steps=steps)
    assert abs(x.mean().item() - 1.5) < 0.01
    assert abs(x.std().item() - 0.5) < std_tol


def test_sampler_reproduces_mixture_mode_weights():
    v = mixture_velocity([0.3, 0.7], [-2.0, 2.0], [0.3, 0.3])
    x = flow.sample(v, torch.randn(5_000, 1, 1, generator=torch.Generator().manual_seed(2)), steps=10).flatten()
    assert abs((x > 0).float().mean().item() - 0.7) < 0.03
    right = x[x > 0]
    assert abs(right.mean().item() - 2.0) < 0.1 and abs(right.std().item() - 0.3) < 0.1
