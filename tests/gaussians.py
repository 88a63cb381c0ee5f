"""Exact marginal velocity fields of Gaussian mixtures under the linear path `x_k = k*eps + (1-k)*a`.

For one component a ~ N(mu, s^2): x_k ~ N(m, var) with m = (1-k) mu, var = k^2 + (1-k)^2 s^2, and
E[eps - a | x] = (k - (1-k) s^2) (x - m) / var - mu. A mixture weights the components by their posterior at x.
"""
from __future__ import annotations

import torch


def mixture_velocity(weights: list[float], means: list[float], stds: list[float]):
    """`v(x, k)` for 1-D data a ~ sum_j w_j N(mu_j, s_j^2); x `(B, 1, 1)`, k `(B,)`."""
    w = torch.tensor(weights, dtype=torch.float64)
    mu = torch.tensor(means, dtype=torch.float64)
    s2 = torch.tensor(stds, dtype=torch.float64) ** 2

    def velocity(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        xx = x.reshape(-1, 1).double()
        kk = k.reshape(-1, 1).double()
        m = (1 - kk) * mu
        var = kk**2 + (1 - kk) ** 2 * s2
        log_post = torch.log(w) - 0.5 * torch.log(var) - 0.5 * (xx - m) ** 2 / var
        post = torch.softmax(log_post, dim=1)
        v_j = (kk - (1 - kk) * s2) * (xx - m) / var - mu
        return (post * v_j).sum(dim=1).reshape(x.shape).to(x.dtype)

    return velocity
