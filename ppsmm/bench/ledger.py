"""The bench's record of finished stages: `stages/<name>.json` = {key, seconds, machine, result}. A stage whose
key matches is not rerun; one whose key changed is rerun (and its stale outputs are removed by the caller). The records are
committed but a stage's outputs (datasets, trained runs) are not: a record whose outputs are gone (a new machine)
is rebuilt under the same key, the earlier record (its result and time) kept in the new one as `rebuilt_from`.
`machine` (`ppsmm.machine.host`; absent in records from before it) says where the stage ran: its wall time, and an
evaluation's episodes, belong to that machine.

Two processes working one bench directory (two `ppsmm bench` commands whose stage lists overlap, or Ray workers)
never run a stage at once: `run` holds a file lock per stage (`.locks/`, beside the records, never committed), so
the second waits and then finds the stage done. A stage's work takes other stages' locks only down the order
evaluation -> training -> data (an evaluation trains its run first, a training collects its data), never back,
so two processes cannot wait on each other."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

from filelock import FileLock, Timeout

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

    def put(self, name: str, key: str, result: Any, seconds: float, rebuilt_from: dict | None = None) -> None:
        record = {"key": key, "seconds": seconds, "machine": host(), "result": result}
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
            start = time.time()
            result = fn()
            self.put(name, key, result, time.time() - start, rebuilt_from=earlier)
            return result

    def records(self) -> dict[str, dict]:
        """Every stage record by name: `{key, seconds, machine?, result, rebuilt_from?}`."""
        paths = sorted(self.dir.glob("*.json")) if self.dir.exists() else []
        return {path.stem.replace("__", "/"): read_json(path) for path in paths}

    def results(self) -> dict[str, Any]:
        """Every recorded stage result by name (for the report)."""
        return {name: record["result"] for name, record in self.records().items()}
