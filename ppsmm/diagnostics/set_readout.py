"""A readout of a set of tokens that may pick tokens: attention pooling, fitted to interchangeable targets.

The Marble probe's ridge readouts (`ppsmm.diagnostics.probe`) read a fixed vector. That suits one pooled feature
(the PointNet's token) but not an encoder whose tokens are a set in no fixed order (`encoders.pointcloud_groups`: a
token per farthest-point region, the i-th token a different region in every layout): a linear map of their
concatenation cannot ask "which token is a marble". This readout can, as the action expert's attention does:
M learned queries attend over the tokens, each pools the values of the tokens it attends to and maps them to a
position; the loss is the matched squared error (the assignment of predictions to the M interchangeable targets of
least total error), so it is never charged for naming them in another order. Over one token it reduces to a linear
readout of that token, so single-token and token-set encoders are compared by one readout.

Fitted by full-batch Adam on the standardised training tokens (a few hundred rows); the L2 weight is picked from
`WEIGHT_DECAYS` by cross-validation over folds of whole seeds, as the ridge readouts' strength is.
"""
from __future__ import annotations

import itertools
from typing import Sequence

import numpy as np
import torch
from torch import nn

WEIGHT_DECAYS = (1e-4, 1e-2, 1.0)
STEPS = 400
LEARNING_RATE = 1e-2
WIDTH = 32
FOLDS = 5


class AttentionReadout(nn.Module):
    """`(N, T, D)` tokens -> `(N, M, K)`: M queries, each a softmax over the T tokens of its key scores."""

    def __init__(self, dim: int, targets: int, out: int, width: int = WIDTH):
        super().__init__()
        self.queries = nn.Parameter(torch.randn(targets, width) / width ** 0.5)
        self.key, self.value = nn.Linear(dim, width), nn.Linear(dim, width)
        self.out = nn.Linear(width, out)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        scores = torch.einsum("ntw,mw->nmt", self.key(tokens), self.queries)  # (N, M, T)
        pooled = torch.einsum("nmt,ntw->nmw", scores.softmax(-1), self.value(tokens))
        return self.out(pooled)


def matched_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean over rows of the least total squared error over every assignment of `pred` `(N, M, K)` to `target`."""
    perms = torch.tensor(list(itertools.permutations(range(target.shape[1]))))  # (P, M)
    errors = ((pred[:, perms] - target[:, None]) ** 2).sum((-1, -2))  # (N, P)
    return errors.min(1).values.mean()


def _fit(x: torch.Tensor, y: torch.Tensor, weight_decay: float, seed: int, steps: int) -> AttentionReadout:
    torch.manual_seed(seed)
    model = AttentionReadout(x.shape[-1], y.shape[1], y.shape[2])
    opt = torch.optim.Adam(model.parameters(), lr=LEARNING_RATE)
    for _ in range(steps):
        opt.zero_grad()
        penalty = sum((p ** 2).sum() for name, p in model.named_parameters() if name.endswith("weight"))
        (matched_loss(model(x), y) + weight_decay * penalty / len(x)).backward()
        opt.step()
    return model.eval()


def _standardise(train: np.ndarray, *others: np.ndarray) -> list[torch.Tensor]:
    """Per feature (over rows and tokens) of `train` `(N, T, D)`."""
    mean, std = train.mean((0, 1)), train.std((0, 1)) + 1e-6
    return [torch.as_tensor((x - mean) / std, dtype=torch.float32) for x in (train, *others)]


def fit_predict_sets(tokens: np.ndarray, targets: np.ndarray, seeds: np.ndarray, new: np.ndarray,
                     weight_decays: Sequence[float] = WEIGHT_DECAYS, seed: int = 0, steps: int = STEPS
                     ) -> tuple[np.ndarray, float]:
    """Fit on `(N, T, D)` tokens -> `(N, M, K)` interchangeable targets, the L2 weight picked by cross-validation
    over whole `seeds` `(N,)`; predict `(R, T, D)` -> `(R, M, K)`. Returns the predictions and the weight."""
    unique = np.unique(seeds)
    if len(unique) < 2:
        raise ValueError(f"attention readout: expected at least 2 training seeds to cross-validate, got {len(unique)}")
    fold_of = {s: i % min(FOLDS, len(unique)) for i, s in enumerate(unique)}
    folds = np.array([fold_of[s] for s in seeds])
    y = torch.as_tensor(targets, dtype=torch.float32)
    scale = y.reshape(-1, y.shape[-1]).std(0) + 1e-6  # fit in target units of order one
    errors = []
    for wd in weight_decays:
        total = 0.0
        for f in np.unique(folds):
            x_tr, x_va = _standardise(tokens[folds != f], tokens[folds == f])
            model = _fit(x_tr, y[folds != f] / scale, wd, seed, steps)
            with torch.no_grad():
                total += float(matched_loss(model(x_va), y[folds == f] / scale)) * int((folds == f).sum())
        errors.append(total)
    best = float(weight_decays[int(np.argmin(errors))])
    x_tr, x_new = _standardise(tokens, new)
    model = _fit(x_tr, y / scale, best, seed, steps)
    with torch.no_grad():
        return (model(x_new) * scale).numpy(), best
