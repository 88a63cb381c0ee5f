"""From in-memory demos to training tensors: observations by key, action chunks in the base's representation."""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ppsmm.data import DemoData
from ppsmm.fusion import to_tensors


def random_frames(data: DemoData, batch: int, generator: torch.Generator) -> np.ndarray:
    return torch.randint(0, data.num_frames, (batch,), generator=generator).numpy()


def observation_batch(data: DemoData, idx: np.ndarray, keys: Sequence[str]) -> dict[str, torch.Tensor]:
    """`{key: (B, *shape)}` tensors of the frames `idx`."""
    return to_tensors(data.observation(idx, keys))


def action_batch(data: DemoData, idx: np.ndarray, horizon: int, mean: np.ndarray, std: np.ndarray
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised action chunks `(B, H, A)` starting at `idx` and the valid mask `(B, H)` (False past the end)."""
    chunks, valid = data.action_chunks(idx, horizon)
    a = (torch.from_numpy(chunks).float() - torch.as_tensor(mean).float()) / torch.as_tensor(std).float()
    return a, torch.from_numpy(valid)


def masked_mse(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared error over `(B, H, A)`, ignoring chunk steps past an episode's end when `valid (B, H)` is given."""
    err = (pred.float() - target.float()).pow(2).mean(dim=-1)
    if valid is None:
        return err.mean()
    w = valid.float()
    return (err * w).sum() / w.sum().clamp_min(1.0)
