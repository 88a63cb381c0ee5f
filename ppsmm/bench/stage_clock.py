"""A bench stage's wall time over every attempt, not only the last one.

Stages resume: a bench killed mid-stage (a session's clock, kill -9) picks the stage up next time, and
`Ledger.run` used to record only the attempt that finished it. On the committed bench the 16 training records said
24.4 h while the trainings' own clocks (kept across resumes) said 68.3 h; `train/marble/pps-no-vel` recorded 591 s
of a 15,989 s training. So while a stage works, `StageClock` keeps a file beside its lock
(`.locks/<stage>.clock.json`, never committed): `{key, earlier_seconds, attempts, started, alive}` (epoch
seconds), `alive` refreshed every `HEARTBEAT_SECONDS` by a daemon thread. The next attempt of the same key counts
a dead attempt's time up to its last heartbeat. `stage_seconds` reads a record's time, and corrects what it can of
the records written before the clock."""
from __future__ import annotations

import threading
import time
from pathlib import Path
from types import TracebackType
from typing import Any, Mapping

from ppsmm.checkpoint import CheckpointError, read_json, write_json

HEARTBEAT_SECONDS = 30.0  # a killed attempt loses at most this much of its time; tests set it small


class StageClock:
    """`with StageClock(path, key) as clock:` around a stage's work; `clock.seconds()` is its time over every
    attempt and `clock.attempts` how many ran. Leaving the block normally removes the clock file; an exception
    keeps it, `alive` written one last time, for the next attempt to count.

    `fresh_before` (epoch seconds): a clock file of an attempt that started before it is not counted, i.e. the
    attempts that made the record a rebuild replaces (a rebuild is a new build; its own killed attempts count)."""

    def __init__(self, path: Path, key: str, fresh_before: float | None = None):
        self.path, self.key = Path(path), key
        self.earlier, self.attempts = _earlier_attempts(self.path, key, fresh_before)
        self.started = time.time()
        self._stop = threading.Event()
        self._beat = threading.Thread(target=self._heartbeat, args=(HEARTBEAT_SECONDS,), daemon=True,
                                      name=f"stage clock {self.path.name}")

    def __enter__(self) -> StageClock:
        self.started = time.time()
        self._write(self.started)
        self._beat.start()
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None,
                 trace: TracebackType | None) -> None:
        self._stop.set()
        self._beat.join()  # no heartbeat write races the last write or the removal
        if kind is None:
            self.path.unlink(missing_ok=True)
        else:
            self._write(time.time())

    def seconds(self) -> float:
        """The earlier attempts' seconds plus this attempt's so far."""
        return self.earlier + time.time() - self.started

    def _heartbeat(self, interval: float) -> None:
        while not self._stop.wait(interval):
            self._write(time.time())

    def _write(self, alive: float) -> None:
        write_json(self.path, {"key": self.key, "earlier_seconds": self.earlier, "attempts": self.attempts,
                               "started": self.started, "alive": alive})


def _earlier_attempts(path: Path, key: str, fresh_before: float | None) -> tuple[float, int]:
    """(seconds of the attempts before this one, this attempt's number), from a clock file a dead attempt left."""
    try:
        left = read_json(path) if path.is_file() else None
    except CheckpointError as err:  # a clock is not worth failing the stage for
        print(f"[bench] {path.name}: unreadable stage clock, its attempts not counted ({err})")
        return 0.0, 1
    if not isinstance(left, dict) or left.get("key") != key:  # none, or another key's work: not this stage's
        return 0.0, 1
    if fresh_before is not None and left["started"] < fresh_before:
        return 0.0, 1
    return float(left["earlier_seconds"]) + max(0.0, left["alive"] - left["started"]), int(left["attempts"]) + 1


def stage_seconds(record: Mapping[str, Any]) -> float:
    """A stage record's wall time: its `seconds`, or for a training stage (a result with `train_seconds`) the
    larger of that and the training's own clock (less any stage copied from another run), which counts the parts
    a resumed training ran before the stage clock, or in a process whose clock file was lost (another machine's
    `.locks/`). Records from before the clock (no `attempts`) of other stages, evaluations above all, may still
    undercount: nothing kept their earlier attempts' time."""
    seconds = float(record.get("seconds") or 0.0)
    result = record.get("result")
    if not isinstance(result, Mapping) or result.get("train_seconds") is None:
        return seconds
    own = _own_train_seconds(result)
    return seconds if own is None else max(seconds, own)


def _own_train_seconds(result: Mapping[str, Any]) -> float | None:
    """`train_seconds` less the stages the run copied from another run (`adopted_stages`, e.g. pps-no-tune's
    reference from pps): their training time comes with the copy but was that run's cost. None when an adopted
    stage's time is not recorded (its `machines` counts, absent before them): the run's own part is unknown."""
    stages, adopted = result.get("stages") or {}, 0.0
    for stage in result.get("adopted_stages") or {}:
        counts = (stages.get(stage) or {}).get("machines")
        if not counts:
            return None
        adopted += sum(float(count.get("seconds") or 0.0) for count in counts.values())
    return float(result["train_seconds"]) - adopted
