"""Where a bench's stages ran, for its report: the machine each stage record names (`ppsmm.machine.host`), counted
by machine and stage kind. Rates replayed on another machine can differ by a few episodes (`ppsmm.machine`), and
wall times and latencies compare only within one machine, so a reader needs to see when a report mixes them."""
from __future__ import annotations

from typing import Any, Mapping

from ppsmm.bench.stage_clock import stage_seconds
from ppsmm.machine import UNRECORDED, describe, same_float_path

SAME, ELSEWHERE, UNKNOWN = "same machine", "another machine", "recording's machine not recorded"
"""`replay_machine_note`'s answers."""


def stage_machines(records: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """`{machine line: {"stages": n, "kinds": {"eval": n, "train": n, ...}, "hours": h, "kind_hours": {...}}}`,
    most stages first; `hours`: the stages' wall time over every attempt (`stage_clock.stage_seconds`), which is
    what the bench cost in one-thread process hours; records from before machines were kept count under "not
    recorded"."""
    out: dict[str, dict[str, Any]] = {}
    for name, record in records.items():
        entry = out.setdefault(describe(record.get("machine")),
                               {"stages": 0, "kinds": {}, "hours": 0.0, "kind_hours": {}})
        kind = name.split("/", 1)[0]
        hours = stage_seconds(record) / 3600.0
        entry["stages"] += 1
        entry["kinds"][kind] = entry["kinds"].get(kind, 0) + 1
        entry["hours"] += hours
        entry["kind_hours"][kind] = entry["kind_hours"].get(kind, 0.0) + hours
    return dict(sorted(out.items(), key=lambda kv: (kv[0] == UNRECORDED, -kv[1]["stages"], kv[0])))


def machines_section(machines: Mapping[str, Mapping[str, Any]]) -> list[str]:
    if not machines:
        return []
    lines = ["## Machines", "", "Where each stage ran (`machine` in `stages/*.json`). The same weights evaluated on "
             "another machine can end a few closed-loop episodes differently (the shipped base's Phone evaluation "
             "replayed 93 of 100 episodes exactly on a second machine of the same kind), and wall times and latencies "
             "compare only within one machine. Stage hours: each stage's wall time over every attempt, one torch "
             "thread per process (`stage_clock.stage_seconds`).", "",
             "| machine | stages | stage hours | by kind (stages, hours) |", "|---|---|---|---|"]
    for machine, entry in machines.items():
        spent = entry.get("kind_hours", {})
        kinds = ", ".join(f"{k} {n}" + (f" ({spent[k]:.1f} h)" if k in spent else "")
                          for k, n in sorted(entry["kinds"].items()))
        hours = "" if "hours" not in entry else f"{entry['hours']:.1f}"
        lines.append(f"| {machine} | {entry['stages']} | {hours} | {kinds} |")
    return lines + [""]


def replay_machine_note(recorded: Mapping[str, Any] | None, replayed: Mapping[str, Any] | None) -> str:
    """SAME / ELSEWHERE / UNKNOWN: what a replay's mismatches with its recording can mean."""
    return {True: SAME, False: ELSEWHERE, None: UNKNOWN}[same_float_path(recorded, replayed)]


def train_machines(stages: Mapping[str, Mapping[str, Any]] | None, record: Mapping[str, Any] | None) -> list[str]:
    """The machines a run's training steps ran on: its stages' own counts (`ppsmm.training.train`), else the
    machine its stage record names, else ["not recorded"]."""
    named = sorted({m for budget in (stages or {}).values() for m in (budget.get("machines") or {})})
    return named or [describe((record or {}).get("machine"))]
