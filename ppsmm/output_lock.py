"""One writer per output: `collect`, `eval`, `train` and each task of `bench` hold a lock on what they write.

Two commands writing one output lose data without it: two `collect` into one `--out` each swap their dataset into
place (one is silently replaced), two `eval` into one file append to one log under two headers. The lock is a
file beside the output (`.NAME.lock`, so a dataset or run folder holds nothing ppsmm did not write) held with an
OS file lock: it is released when the process ends, however it ends, so a killed command never leaves a stale
lock. A second writer fails at once, naming the holder's pid and command.
"""
from __future__ import annotations

import contextlib
import json
import os
import sys
from pathlib import Path
from typing import Iterator

from filelock import FileLock, Timeout


class OutputBusy(OSError):
    """Another process holds the output's lock."""


def lock_path(output: Path) -> Path:
    """The lock file of `output` (a file or a folder): `.NAME.lock` beside it."""
    output = Path(os.path.abspath(output))
    return output.parent / f".{output.name}.lock"


def _holder(path: Path) -> str:
    """Who holds the lock, from what it wrote beside it (`pid N (command)`), or "another process"."""
    try:
        info = json.loads(path.with_suffix(".holder").read_text())
        return f"pid {info['pid']} ({info['command']})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"


@contextlib.contextmanager
def output_lock(output: Path, what: str = "--out") -> Iterator[None]:
    """Hold `output`'s lock for the block, or raise OutputBusy at once naming the holder (commands take it, once,
    around all they write to `output`)."""
    path = lock_path(output)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocker = next(p for p in (path.parent, *path.parent.parents) if p.exists() and not p.is_dir())
        raise OutputBusy(f"{what} {output}: expected a path inside folders, but {blocker} is an existing file; "
                         f"choose another {what}") from None
    lock = FileLock(str(path), timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise OutputBusy(f"{what} {output}: {_holder(path)} is writing it; wait for it to finish, or choose "
                         f"another {what}") from None
    try:
        holder = path.with_suffix(".holder")
        holder.write_text(json.dumps({"pid": os.getpid(), "command": " ".join(["ppsmm", *sys.argv[1:]])[:300]}))
        yield
    finally:
        lock.release()
