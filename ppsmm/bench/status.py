"""`ppsmm bench --status`: each planned stage of a bench directory as it stands, without running or writing
anything: `running` (another process holds its lock now; one recorded before is running again, e.g. its run being
rebuilt), `done` (recorded in `stages/`, with its wall time and machine) or `pending`. "done" is by name, as the
report's pending list is: a stage recorded under another key (a changed setting) shows as done here and is rerun
by the next `ppsmm bench`. A running stage also says how far it has got: its training stages' last checkpoints
(step of steps, seconds per step, that stage's hours to go) and those not begun yet, or, for an evaluation, the
episodes logged."""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Callable, NamedTuple, Sequence

from ppsmm.bench.ledger import Ledger
from ppsmm.bench.stage_clock import stage_seconds
from ppsmm.bench.stage_graph import dependencies
from ppsmm.checkpoint import read_json
from ppsmm.episode_log import logged_seeds
from ppsmm.machine import describe
from ppsmm.methods.run_record import stage_done
from ppsmm.registry import METHODS
from ppsmm.train_checkpoint import MANIFEST


class StageState(NamedTuple):
    name: str
    state: str  # "done" | "running" | "pending"
    seconds: float | None  # wall time of a done stage, over every attempt (`stage_seconds`)
    machine: str | None  # where a done stage ran, `ppsmm.machine.describe`'s line (None: not done)
    recorded: bool = False  # a running stage that has a record: running again (a changed key, or a rebuilt run)
    progress: tuple[str, ...] = ()  # a running stage: how far it has got, one line per training stage or log


def training_progress(run_dir: Path, stages: Sequence[str] = ()) -> list[str]:
    """One line per training stage of a run folder that has begun (a `<stage>/progress.json` checkpoint), e.g.
    `reference: 4,500 of 20,000 steps, 0.37 s/step lately, ~1.6 h to go` (the speed between its last two
    checkpoints; `so far`, over all its steps, for a checkpoint that does not record it); a finished stage: `done`.
    `stages`: the method's stages in training order (`Method.stages`), so that one not begun yet is listed too
    (`task: not started, 20,000 steps`) and the hours to go are not read as the run's; a listed stage with no
    checkpoint but a finished model (copied from another run, `Method.adopts_stages`) is `done`."""
    manifests = {p.parent.name: p for p in sorted(run_dir.glob(f"*/{MANIFEST}"))} if run_dir.is_dir() else {}
    if not manifests:
        return []
    record = run_dir / "run.json"
    # For a checkpoint written before manifests recorded the planned steps: the run's own.
    run_steps = (read_json(record).get("train") or {}).get("steps") if record.is_file() else None
    lines = []
    for name in [*stages, *(n for n in manifests if n not in stages)]:
        if name in manifests:
            lines.append(f"{name}: {_checkpoint_line(read_json(manifests[name]), run_steps)}")
        elif stage_done(run_dir / name / "model"):
            lines.append(f"{name}: done")
        else:
            lines.append(f"{name}: not started" + (f", {run_steps:,} steps" if run_steps else ""))
    return lines


def _checkpoint_line(progress: dict, run_steps: int | None) -> str:
    """How far one stage's checkpoint manifest says it has got."""
    step, seconds = progress.get("step", 0), progress.get("seconds", 0.0)
    steps = progress.get("steps", run_steps)
    where = f"{step:,} of {steps:,} steps" if steps else f"{step:,} steps"
    if steps and step >= steps:
        return f"{where}, done"
    if step <= 0:
        return where
    recent = progress.get("recent") or {}
    if recent.get("steps"):  # since the checkpoint before: today's speed, not an earlier machine's
        rate, how = recent["seconds"] / recent["steps"], "lately"
    else:
        rate, how = seconds / step, "so far"
    to_go = f", ~{(steps - step) * rate / 3600:.1f} h to go" if steps else ""
    return f"{where}, {rate:.2f} s/step {how}{to_go}"


def episodes_logged(log: Path, episodes: int) -> list[str]:
    """`37 of 100 episodes logged` from an evaluation's resumable log (its distinct seeds), if it exists."""
    return [f"{len(logged_seeds(log))} of {episodes} episodes logged"] if log.is_file() else []


def stage_states(ledger: Ledger, names: Sequence[str],
                 progress: Callable[[str], list[str]] | None = None) -> list[StageState]:
    """The state of each of `names` (the plan's stage names, in plan order); `progress(name)`, if given, the
    lines that say how far a running stage has got."""
    records = ledger.records()
    states = []
    for name in names:
        record = records.get(name)
        if ledger.running(name):  # a recorded stage may be running again (its key changed)
            lines = tuple(progress(name)) if progress is not None else ()
            states.append(StageState(name, "running", None, None, record is not None, lines))
        elif record is not None:
            states.append(StageState(name, "done", stage_seconds(record), describe(record.get("machine"))))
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
            lines += [f"             {line}" for line in s.progress]
    counts = Counter(s.state for s in states)
    again = sum(s.recorded for s in states)
    spent = sum(s.seconds or 0.0 for s in states if s.state == "done") / 3600.0
    lines.append(f"{counts['done']} of {len(states)} stages done ({spent:.1f} h of stage time), "
                 f"{counts['running']} running{f' ({again} recorded before)' if again else ''}, "
                 f"{counts['pending']} pending")
    return "\n".join(lines)


def bench_progress(bench, plan: Sequence[str] = ()) -> Callable[[str], list[str]]:
    """`progress(name)` for `stage_states` over a bench (`ppsmm.bench.runner.Bench`): a running `train/` stage's
    run folder (a `grasps/` stage's too: it rebuilds a lost run first), a running `eval/` stage's episode log; with
    the bench's `plan` (stage names in order), a running stage with nothing of its own to show names the stages it
    needs that are running now (`waits on train/marble/pps, running`: e.g. a lost run being rebuilt first)."""
    needs = dependencies(list(plan))

    def progress(name: str) -> list[str]:
        kind, task, label = name.split("/", 2)
        lines = []
        if kind in ("train", "grasps"):
            try:
                run = bench.run_dir(task, label.split("@")[0])
                lines += training_progress(run, METHODS.get(run.name)().stages)  # the folder is named for its owner
            except KeyError:  # a label no longer registered (a plugin not loaded): nothing to read
                pass
        if kind == "eval":
            lines += episodes_logged(bench.out / "evals" / task / f"{label}.jsonl", bench.cfg.episodes)
        if not lines:
            lines += [f"waits on {need}, running" for need in needs.get(name, ()) if bench.ledger.running(need)]
        return lines

    return progress
