"""One writer per output: `collect`, `eval`, `train` and each task of `bench` hold a lock on what they write.

Two commands writing one output lose data without it: two `collect` into one `--out` each swap their dataset into
place (one is silently replaced), two `eval` into one file append to one log under two headers. The lock is a
file beside the output (`.ppsmm-lock.NAME`, so a dataset or run folder holds nothing ppsmm did not write) held with an
OS file lock: it is released when the process ends, however it ends, so a killed command never leaves a stale
lock (only its file, which the next holder reuses and removes). A second writer fails at once, naming the holder's pid and command.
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
    """The lock file of `output` (a file or a folder): `.ppsmm-lock.NAME` beside it."""
    output = Path(os.path.abspath(output))
    return output.parent / f".ppsmm-lock.{output.name}"


def _holder(path: Path) -> str:
    """Who holds the lock, from what it wrote beside it (`pid N (command)`), or "another process"."""
    try:
        info = json.loads(path.with_name(path.name + ".holder").read_text())
        return f"pid {info['pid']} ({info['command']})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"


def holder_of(output: Path) -> str:
    """Who holds `output`'s lock: `pid N (command)`, or "another process" when it wrote nothing beside it."""
    return _holder(lock_path(output))


def holder_note(output: Path) -> dict:
    """What the holder of `output`'s lock said of its work (`output_lock(note=...)`); {} if it said nothing, or
    if nobody holds it, or if the holder has not written it yet (a new holder writes it just after locking)."""
    try:
        note = json.loads(lock_path(output).with_name(lock_path(output).name + ".holder").read_text()).get("note")
    except (OSError, ValueError, AttributeError):
        return {}
    return note if isinstance(note, dict) else {}


def make_folder(folder: Path, what: str) -> None:
    """`folder` and its parents created; a file where a folder must be is an OSError naming that file (not
    `[Errno 17] File exists`)."""
    try:
        Path(folder).mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocker = next(p for p in (Path(folder), *Path(folder).parents) if p.exists() and not p.is_dir())
        raise OSError(f"{what}: expected a path inside folders, but {blocker} is an existing file; choose "
                      "another path") from None


@contextlib.contextmanager
def output_lock(output: Path, what: str = "--out", note: dict | None = None) -> Iterator[None]:
    """Hold `output`'s lock for the block, or raise OutputBusy at once naming the holder (commands take it, once,
    around all they write to `output`). `note`: JSON that a second command may read (`holder_note`) to decide
    whether it can share the output (a bench run of the same configuration)."""
    path = lock_path(output)
    make_folder(path.parent, f"{what} {output}")
    lock = FileLock(str(path), timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise OutputBusy(f"{what} {output}: {_holder(path)} is writing it; wait for it to finish, or choose "
                         f"another {what}") from None
    holder = path.with_name(path.name + ".holder")
    try:
        holder.write_text(json.dumps({"pid": os.getpid(), "command": " ".join(["ppsmm", *sys.argv[1:]])[:300],
                                      **({} if note is None else {"note": note})}))
        yield
    finally:
        # Removed while still held, so a command leaves nothing beside its output (a process that opened the old
        # file in the instant before could still lock it: a window of microseconds, and only for a second writer
        # started at the very moment the first ends).
        holder.unlink(missing_ok=True)
        path.unlink(missing_ok=True)
        lock.release()
