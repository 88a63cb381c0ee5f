"""What a method adds to the bench beyond its training, evaluation and latency: its own studies.

The bench's plan is generic (`ppsmm.bench.plan`: data, then every method's stages on every task, robustness,
cost, the budget axis and the grasp studies); a method registers a `BenchStudy` in `BENCH_STUDIES` for what only
it has (PPS: the gamma sweep, its task proxy alone, velocity alignment, the steering upper bound, the first-chunk
picks; `ppsmm.methods.pps.bench`). A study's stages join the plan only when its method is in the bench's main
table, so `ppsmm bench --methods base,<a plugin method>` runs no other method's stage.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

from ppsmm.registry import Registry

if TYPE_CHECKING:
    from ppsmm.bench.runner import Bench

Stage = tuple[str, Callable[[], Any]]

PHASES = ("main", "late")
"""Where a study's stages go in the plan: `main` right after its method's own stages (what a partial bench should
have early), `late` after every method's stages and the robustness evaluations, before cost and the budget axis."""


@dataclass(frozen=True)
class BenchStudy:
    """A method's study in the bench: `stages(bench, task) -> [(name, run)]` for one task, placed at `phase`.
    Stage names are the ledger's (`stages/*.json`) and `--only`'s: keep them stable."""

    method: str
    phase: str
    stages: Callable[["Bench", str], list[Stage]]

    def __post_init__(self) -> None:
        if self.phase not in PHASES:
            raise ValueError(f"bench study phase: expected one of {PHASES}, got {self.phase!r}")


# The built-in methods' studies (each in its own folder) register on the bench's first lookup; a plugin's, when the
# plugin is imported.
BENCH_STUDIES = Registry("bench study", builtins=("ppsmm.methods.bench_studies",))


def studies_of(method: str, phase: str) -> list[BenchStudy]:
    """The registered studies of `method` at `phase`, in registration order (the plan's order)."""
    return [s for _, s in BENCH_STUDIES.items() if s.method == method and s.phase == phase]
