"""What a method adds to the bench beyond its training, evaluation and latency: its own studies.

The bench's plan is generic (`ppsmm.bench.plan`: data, then every method's stages on every task, robustness,
cost, the budget axis and the grasp studies); a method registers a `BenchStudy` in `BENCH_STUDIES` for what only
it has (PPS: the gamma sweep, its task proxy alone, velocity alignment, the steering upper bound, the first-chunk
picks; `ppsmm.methods.pps.bench`), and a `ReportSection` in `REPORT_SECTIONS` for what the report says of them.
A study's stages join the plan, and its sections the report, only when its method is in the bench's main table, so
`ppsmm bench --methods base,<a plugin method>` runs and reports no other method's stage.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

from ppsmm.registry import Registry

if TYPE_CHECKING:
    from ppsmm.bench.runner import Bench

Stage = tuple[str, Callable[[], Any]]

PHASES = ("main", "late")
"""Where a study's stages go in the plan: `main` right after its method's own stages (what a partial bench should
have early), `late` after every method's stages and the robustness evaluations, before cost and the budget axis."""


POSITIONS = ("results", "studies")
"""Where a method's report section goes: `results` after the main comparison, `studies` after robustness."""


@dataclass(frozen=True)
class BenchStudy:
    """A method's study in the bench: `stages(bench, task) -> [(name, run)]` for one task, placed at `phase`.
    Stage names are the ledger's (`stages/*.json`) and `--only`'s: keep them stable. `needs(kind, task, label)`:
    the stages a stage of a kind the study owns (`<kind>/<task>/<label>`) reads, beside the task's data (None for
    kinds it does not own): the bench's stage graph asks it for kinds it does not know."""

    method: str
    phase: str
    stages: Callable[["Bench", str], list[Stage]]
    needs: Callable[[str, str, str], list[str] | None] | None = None

    def __post_init__(self) -> None:
        if self.phase not in PHASES:
            raise ValueError(f"bench study phase: expected one of {PHASES}, got {self.phase!r}")


@dataclass(frozen=True)
class ReportSection:
    """A method's section of the bench report: `render(bench, summary, figures) -> markdown lines`, where
    `figures` is the report's figure folder (the section draws its own figures there and links them as
    `figures/<name>.png`), placed at `position`."""

    method: str
    position: str
    render: Callable[["Bench", dict, Path], list[str]]

    def __post_init__(self) -> None:
        if self.position not in POSITIONS:
            raise ValueError(f"report section position: expected one of {POSITIONS}, got {self.position!r}")


# The built-in methods' studies (each in its own folder) register on the bench's first lookup; a plugin's, when the
# plugin is imported.
BENCH_STUDIES = Registry("bench study", builtins=("ppsmm.methods.bench_studies",))
REPORT_SECTIONS = Registry("report section", builtins=("ppsmm.methods.bench_studies",))


def studies_of(method: str, phase: str) -> list[BenchStudy]:
    """The registered studies of `method` at `phase`, in registration order (the plan's order)."""
    return [s for _, s in BENCH_STUDIES.items() if s.method == method and s.phase == phase]


def study_needs(kind: str, task: str, label: str) -> list[str] | None:
    """What a stage of a study's own kind reads (`BenchStudy.needs`), or None if no registered study owns `kind`."""
    for _, study in BENCH_STUDIES.items():
        if study.needs is not None and (needs := study.needs(kind, task, label)) is not None:
            return needs
    return None


def sections_of(methods: tuple[str, ...], position: str) -> list[ReportSection]:
    """The registered report sections of the bench's main-table `methods` at `position`, in registration order."""
    return [s for _, s in REPORT_SECTIONS.items() if s.method in methods and s.position == position]
