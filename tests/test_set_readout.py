"""The attention readout of a token set: it finds targets carried by tokens in no fixed order, which a ridge readout
of the same tokens' concatenation cannot (`ppsmm.diagnostics.set_readout`, used by the Marble probe)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from ppsmm.diagnostics.marble_probe import matched_errors
from ppsmm.diagnostics.probe import fit_predict
from ppsmm.diagnostics.set_readout import fit_predict_sets, matched_loss

torch.set_num_threads(1)


def _token_sets(rows: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """`(rows, 6, 4)` tokens: two "marble" tokens (flag 1, then their x, y) and four clutter tokens (flag 0, random),
    shuffled per row; targets `(rows, 2, 2)` the two marbles' x, y."""
    rng = np.random.default_rng(seed)
    targets = rng.uniform(-1, 1, (rows, 2, 2))
    tokens = np.concatenate([np.concatenate([np.ones((rows, 2, 1)), targets, np.zeros((rows, 2, 1))], -1),
                             np.concatenate([np.zeros((rows, 4, 1)), rng.uniform(-1, 1, (rows, 4, 3))], -1)], 1)
    for row in tokens:
        rng.shuffle(row)
    return tokens.astype(np.float32), targets


def test_matched_loss_ignores_the_order_of_the_targets():
    pred = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]])
    assert float(matched_loss(pred, pred.flip(1))) == 0.0
    assert float(matched_loss(pred, pred + 0.5)) == pytest.approx(1.0)  # 4 coordinates x 0.25


def test_attention_finds_what_a_linear_readout_of_the_set_cannot():
    tokens, targets = _token_sets(80, seed=0)
    test_tokens, test_targets = _token_sets(40, seed=1)
    seeds = np.arange(len(tokens))  # one weight and fewer steps than the probe's: the test's budget, not its recipe
    pred, weight = fit_predict_sets(tokens, targets, seeds, test_tokens, weight_decays=(1e-2,), steps=200)
    attention = matched_errors(pred, test_targets).mean()
    flat, _ = fit_predict(tokens.reshape(len(tokens), -1), np.sort(targets, 1).reshape(len(tokens), -1), seeds,
                          test_tokens.reshape(len(test_tokens), -1))
    linear = matched_errors(flat.reshape(-1, 2, 2), test_targets).mean()
    assert attention < 0.25 < linear, (attention, linear, weight)


def test_attention_readout_needs_two_seeds_to_cross_validate():
    tokens, targets = _token_sets(4, seed=0)
    with pytest.raises(ValueError, match="at least 2 training seeds"):
        fit_predict_sets(tokens, targets, np.zeros(4, int), tokens)
