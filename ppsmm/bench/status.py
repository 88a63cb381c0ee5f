"""`ppsmm bench --status`: each planned stage of a bench directory as it stands, without running or writing
anything: `running` (another process holds its lock now; one recorded before is running again, e.g. its run being
rebuilt), `done` (recorded in `stages/`, with its wall time and machine) or `pending`. "done" is by name, as the
report's pending list is: a stage recorded under another key (a changed setting) shows as done here and is rerun
by the next `ppsmm bench`."""
from __future__ import annotations

from collections import Counter
from typing import NamedTuple, Sequence

from ppsmm.bench.ledger import Ledger
from ppsmm.machine import describe


class StageState(NamedTuple):
    name: str
    state: str  # "done" | "running" | "pending"
    seconds: float | None  # wall time of a done stage
    machine: str | None  # where a done stage ran, `ppsmm.machine.describe`'s line (None: not done)
    recorded: bool = False  # a running stage that has a record: running again (a changed key, or a rebuilt run)


def stage_states(ledger: Ledger, names: Sequence[str]) -> list[StageState]:
    """The state of each of `names` (the plan's stage names, in plan order)."""
    records = ledger.records()
    states = []
    for name in names:
        record = records.get(name)
        if ledger.running(name):  # a recorded stage may be running again (its key changed)
            states.append(StageState(name, "running", None, None, record is not None))
        elif record is not None:
            states.append(StageState(name, "done", record.get("seconds"), describe(record.get("machine"))))
        else:
            states.append(StageState(name, "pending", None, None))
    return states


def format_status(states: Sequence[StageState]) -> str:
    """One line per stage (`done` ones with their hours and machine), then the counts."""
    lines = []
    for s in states:
        if s.state == "done":
            hours = "" if s.seconds is None else f"{s.seconds / 3600:6.2f} h"
            lines.append(f"  done     {s.name:<44} {hours:>8}  {s.machine}")
        else:
            again = "  (recorded before: running again)" if s.recorded else ""
            lines.append(f"  {s.state:<8} {s.name}{again}")
    counts = Counter(s.state for s in states)
    again = sum(s.recorded for s in states)
    lines.append(f"{counts['done']} of {len(states)} stages done, {counts['running']} running"
                 f"{f' ({again} recorded before)' if again else ''}, {counts['pending']} pending")
    return "\n".join(lines)
