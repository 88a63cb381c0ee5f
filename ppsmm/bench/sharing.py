"""Stage order for processes that share one bench folder: each takes, in plan order, the first stage that neither
it nor anything it needs (`ppsmm.bench.stage_graph.dependencies`, followed through) is being run by another
process now (`Ledger.running`), so two `ppsmm bench` commands of one configuration split the plan between them
instead of one waiting on every stage the other holds. A process never waits while it holds a stage, so two of
them cannot wait on each other; when every stage it has left needs one that runs elsewhere, it polls until one is
free (the other process finishes it, and this one then finds it recorded)."""
from __future__ import annotations

import time
from typing import Callable, Iterator, Mapping, Sequence, TypeVar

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
