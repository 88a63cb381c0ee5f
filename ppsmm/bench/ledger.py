"""The bench's record of finished stages: `stages/<name>.json` = {key, seconds, attempts, machine, result}. A stage
whose key matches is not rerun; one whose key changed is rerun (and its stale outputs are removed by the caller).
The records are committed but a stage's outputs (datasets, trained runs) are not: a record whose outputs are gone
(a new machine) is rebuilt under the same key, the earlier record (its result and time) kept in the new one as
`rebuilt_from`. `machine` (`ppsmm.machine.host`; absent in records from before it) says where the stage ran: its
wall time, and an evaluation's episodes, belong to that machine. `seconds` counts every attempt at the stage,
those killed before it finished included, and `attempts` says how many ran (`ppsmm.bench.stage_clock`; a rebuild
counts its own attempts, the record it replaces kept in `rebuilt_from`). Records from before the clock have no
`attempts` and only the last attempt's `seconds`: read a record's time with `stage_clock.stage_seconds`.

Two processes working one bench directory (two `ppsmm bench` commands whose stage lists overlap, or Ray workers)
never run a stage at once: `run` holds a file lock per stage (`.locks/`, beside the records, never committed), so
the second waits and then finds the stage done. A stage's work takes other stages' locks only down the order
evaluation -> training -> data (an evaluation trains its run first, a training collects its data), never back,
so two processes cannot wait on each other."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Callable

from filelock import FileLock, Timeout

from ppsmm.bench.stage_clock import StageClock
from ppsmm.checkpoint import read_json, write_json
from ppsmm.machine import host


class Ledger:
    def __init__(self, out: Path):
        self.dir = Path(out) / "stages"
        self.locks = Path(out) / ".locks"

    def _path(self, name: str) -> Path:
        return self.dir / f"{name.replace('/', '__')}.json"

    def _lock_path(self, name: str) -> Path:
        return self.locks / self._path(name).with_suffix(".lock").name

    def clock_path(self, name: str) -> Path:
        """Where stage `name`'s clock is kept while it works (`StageClock`), beside its lock."""
        return self.locks / self._path(name).with_suffix(".clock.json").name

    def running(self, name: str) -> bool:
        """True while another process (or thread) holds stage `name`'s lock, i.e. runs it now."""
        lock = self._lock_path(name)
        if not lock.exists():
            return False
        try:
            with FileLock(str(lock)).acquire(timeout=0):
                return False
        except Timeout:
            return True

    def get(self, name: str, key: str) -> Any | None:
        """The stored result of `name` if it was produced with `key`, else None."""
        record = self.record(name)
        return record["result"] if record is not None and record.get("key") == key else None

    def record(self, name: str) -> dict | None:
        """The whole stored record of `name` (`records()`'s entry), whatever its key; None if it has none."""
        path = self._path(name)
        return read_json(path) if path.exists() else None

    def stale(self, name: str, key: str) -> bool:
        """True when `name` was recorded with a different key (its outputs must not be resumed from)."""
        record = self.record(name)
        return record is not None and record.get("key") != key

    def put(self, name: str, key: str, result: Any, seconds: float, rebuilt_from: dict | None = None,
            attempts: int = 1) -> None:
        record = {"key": key, "seconds": seconds, "attempts": attempts, "machine": host(), "result": result}
        if rebuilt_from is not None:
            record["rebuilt_from"] = rebuilt_from
        write_json(self._path(name), record)

    def run(self, name: str, key: str, fn: Callable[[], Any], on_stale: Callable[[], None] | None = None,
            outputs_present: Callable[[], bool] | None = None) -> Any:
        """The cached result of stage `name`, or `fn()` (recorded) when it has not run with this key, or when
        `outputs_present()` is False (the files later stages read from it are gone)."""
        self.locks.mkdir(parents=True, exist_ok=True)
        with FileLock(str(self._lock_path(name))):  # checked and run under the lock
            done = self.get(name, key)
            if done is not None and (outputs_present is None or outputs_present()):
                return done
            earlier = read_json(self._path(name)) if done is not None else None
            if done is not None:
                print(f"[bench] {name}: recorded as done but its outputs are gone (records are kept, outputs are "
                      "not); rebuilding it under the same key")
            elif on_stale is not None and self.stale(name, key):
                on_stale()
            # A rebuild is a new build: a clock file older than the record it replaces is of the attempts that made
            # that record (a kill between writing the record and removing the clock), not counted again.
            made = self._path(name).stat().st_mtime if earlier is not None else None
            with StageClock(self.clock_path(name), key, fresh_before=made) as clock:
                result = fn()
                self.put(name, key, result, clock.seconds(), rebuilt_from=earlier, attempts=clock.attempts)
            return result

    def records(self) -> dict[str, dict]:
        """Every stage record by name: `{key, seconds, attempts?, machine?, result, rebuilt_from?}`."""
        paths = sorted(self.dir.glob("*.json")) if self.dir.exists() else []
        return {path.stem.replace("__", "/"): read_json(path) for path in paths}

    def results(self) -> dict[str, Any]:
        """Every recorded stage result by name (for the report)."""
        return {name: record["result"] for name, record in self.records().items()}
