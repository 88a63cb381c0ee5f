"""The `base` method: the frozen RGB-only base alone, with its own sampler."""
from __future__ import annotations

from pathlib import Path

from ppsmm.bases.interface import BasePolicy
from ppsmm.methods.common import LoadOptions, Method, RunContext
from ppsmm.policies import BaseAlone, ChunkPolicy
from ppsmm.registry import METHODS


@METHODS.register("base")
class Base(Method):
    """The frozen RGB-only base alone, with its own sampler (no training)."""

    needs_training = False

    def train(self, ctx: RunContext) -> None:
        return None

    def load(self, run_dir: Path, base: BasePolicy, instruction: str,
             options: LoadOptions = LoadOptions()) -> ChunkPolicy:
        return BaseAlone(base, instruction)  # no network of its own: `options.device` is the base's business
