"""Processes that share one bench folder. A whole run holds its tasks of the folder (`TaskLocks`) and says
beside each lock what it runs; a second whole run of the same configuration joins it, one of another is refused.
Each takes, in plan order, the first stage that neither it nor anything it needs
(`ppsmm.bench.stage_graph.dependencies`, followed through) is being run by another process now
(`Ledger.running`; `shared_order`), so two `ppsmm bench` commands of one configuration split the plan between
them instead of one waiting on every stage the other holds. A process never waits while it holds a stage, so two
of them cannot wait on each other; when every stage it has left needs one that runs elsewhere, it polls until one
is free (the other process finishes it, and this one then finds it recorded)."""
from __future__ import annotations

import contextlib
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence, TypeVar

from ppsmm.output_lock import OutputBusy, holder_note, holder_of, output_lock
from ppsmm.provenance import differences

Stage = TypeVar("Stage")

# How often a process whose remaining stages all wait on another's looks again. Stages take minutes to hours
# (the shortest recorded evaluation ~2 minutes), so a 30 s poll costs nothing and idles at most that long.
POLL_S = 30.0


def closure(needs: Mapping[str, Sequence[str]]) -> Callable[[str], frozenset[str]]:
    """`name -> every stage it needs, directly or through what it needs` (memoised; `needs` is acyclic)."""
    memo: dict[str, frozenset[str]] = {}

    def of(name: str) -> frozenset[str]:
        if name not in memo:
            direct = needs.get(name, ())
            memo[name] = frozenset(direct).union(*(of(n) for n in direct))
        return memo[name]

    return of


def shared_order(stages: Sequence[tuple[str, Stage]], needs: Mapping[str, Sequence[str]],
                 running: Callable[[str], bool], poll_s: float = POLL_S,
                 sleep: Callable[[float], None] = time.sleep,
                 say: Callable[[str], None] = print) -> Iterator[tuple[str, Stage]]:
    """Yield every one of `stages` once, each as soon as it is free: the first in plan order whose name and whose
    needs (`needs`: `{stage: [stages it needs]}`, over the whole plan) no other process runs (`running`). The
    choice is made again after each yielded stage has run, so a stage another process held is taken (and found
    done) once it is released."""
    pending, needed, told, waited_on = list(stages), closure(needs), set(), None
    while pending:
        busy: set[str] = set()
        seen: dict[str, bool] = {}  # one look at each lock per pass: a stage of unknown needs needs all before it
        for i, (name, _) in enumerate(pending):
            held = sorted(n for n in (name, *needed(name)) if _looked(seen, n, running))
            if not held:
                yield pending.pop(i)
                break
            busy.update(held)
            if name not in told:
                told.add(name)
                say(f"[bench] {name}: later, another process runs {', '.join(held)}")
        else:
            if busy != waited_on:  # said once per change, not every poll of an hours-long training
                waited_on = busy
                say(f"[bench] the {len(pending)} stages left wait on {', '.join(sorted(busy))} (another "
                    f"process); looking again every {poll_s:.0f} s")
            sleep(poll_s)


def _looked(seen: dict[str, bool], name: str, running: Callable[[str], bool]) -> bool:
    if name not in seen:
        seen[name] = running(name)
    return seen[name]


class TaskLocks:
    """A whole run's hold on its tasks of the bench folder `out` (a context manager): each task's lock taken
    (`ppsmm.output_lock`, with `note` beside it: what the run is, e.g. its configuration but the task list), or the
    run that holds it joined when its note is `note`; `joined` lists those tasks. Another note is refused with an
    OutputBusy naming the holder and each setting that differs: it would rerun the holder's stages under its own
    keys, each run undoing the other's. `take_over()` (between stages) holds each joined task whose holder ended."""

    def __init__(self, out: Path, tasks: Sequence[str], note: Mapping[str, Any]):
        self.out, self.tasks, self.note = Path(out), sorted(tasks), dict(note)
        self.joined: list[str] = []
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> TaskLocks:
        try:
            for task in self.tasks:
                if not self._take(task):
                    self._join(task)
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stack.close()

    def _what(self, task: str) -> str:
        return f"bench task {task!r} in --out"

    def _take(self, task: str) -> bool:
        try:
            self._stack.enter_context(output_lock(self.out / f"task-{task}", what=self._what(task), note=self.note))
        except OutputBusy:
            return False
        return True

    def _join(self, task: str) -> None:
        target = self.out / f"task-{task}"
        theirs, holder = holder_note(target), holder_of(target)
        busy = f"{self._what(task)} {self.out / f'task-{task}'}: {holder} is writing it"
        if not theirs:
            raise OutputBusy(f"{busy} and recorded no configuration to share (a run from before sharing, or one "
                             "starting this instant: try again in a moment)")
        diff = differences(theirs, self.note)
        if diff:
            raise OutputBusy(f"{busy} with another configuration (its setting -> this run's: {'; '.join(diff)}); "
                             "the two would undo each other's stages: wait for it, or choose another --out")
        print(f"[bench] task {task!r}: joining {holder}, which holds it; the two share its stages", flush=True)
        self.joined.append(task)

    def take_over(self) -> None:
        """Hold each joined task whose holder has ended, so that once the run this one joined is gone, a run of
        another configuration is refused again rather than starting beside this one."""
        for task in list(self.joined):
            if self._take(task):
                self.joined.remove(task)
                print(f"[bench] task {task!r}: the run this one joined has ended; this one holds it now", flush=True)
