"""The resumable episode log of an evaluation (`OUT.jsonl`): a header line with the evaluation's key, then one row
per finished episode tagged with that key's id and a checksum.

On resume only rows that validate are counted: a row cut by a kill, a hand-edited row, a row without `seed` are
rerun; a header or row of another key refuses the whole evaluation, so two configurations never mix in one result.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Iterable, Mapping, TextIO

from ppsmm.checkpoint import atomic_write_bytes
from ppsmm.provenance import KeyMismatch, canonical, key_id, require_same_key

ROW_FIELDS = ("seed", "success", "steps", "outcome")
DETAIL = "detail"
"""optional row field: the task's JSON facts about the episode (`TableTopTask.episode_detail`); checked when
present, so rows written before it existed keep their checksums."""
HOW = "use a new --out, or --restart to discard the old episodes"


def row_check(tag: str, row: Mapping[str, Any]) -> str:
    """Checksum of a row's fields under key id `tag`: an edited field no longer matches."""
    core = _core(row)
    return hashlib.sha256((tag + canonical(core)).encode()).hexdigest()[:16]


def _core(row: Mapping[str, Any]) -> dict[str, Any]:
    """The fields a row stands for: ROW_FIELDS, plus `detail` when the task gave one."""
    core = {k: row.get(k) for k in ROW_FIELDS}
    if row.get(DETAIL) is not None:
        core[DETAIL] = row[DETAIL]
    return core


def _valid(row: Mapping[str, Any], tag: str) -> bool:
    seed, steps = row.get("seed"), row.get("steps")
    return (type(seed) is int and seed >= 0 and type(steps) is int and steps >= 0
            and isinstance(row.get("success"), bool) and isinstance(row.get("outcome"), (str, type(None)))
            and row.get("check") == row_check(tag, row))


class EpisodeLog:
    """`EpisodeLog(path, key)`: `read()` the validated rows `{seed: row}`, `append(row)`, `close()`.

    Attributes: ignored (rows that failed validation in the last `read`, not counted).
    """

    def __init__(self, path: Path, key: Mapping[str, Any]):
        self.path, self.key, self.id = Path(path), dict(key), key_id(key)
        self.ignored = 0
        self._sink: TextIO | None = None
        self._has_header, self._was_read = False, False

    def read(self) -> dict[int, dict]:
        """Rows of this key by seed (first row of a seed wins); raises KeyMismatch for another key's lines."""
        self.ignored, self._has_header, self._was_read, rows = 0, False, True, {}
        lines = self.path.read_text().splitlines() if self.path.is_file() else []
        for number, line in enumerate(lines, 1):
            entry = _parse(line)
            if entry is None:
                cut_by_kill = number == len(lines)  # expected after a kill: not counted as a bad row
                self.ignored += 0 if cut_by_kill or not line.strip() else 1
            elif isinstance(entry.get("key"), dict):
                require_same_key(f"{self.path}", entry["key"], self.key, HOW)
                self._has_header = True
            elif entry.get("key_id") is not None and entry["key_id"] != self.id:
                raise KeyMismatch(f"{self.path} line {number} was written by another evaluation (key "
                                  f"{entry['key_id']}, this one {self.id}); {HOW}")
            elif _valid(entry, self.id):
                rows.setdefault(entry["seed"], _core(entry))
            else:
                self.ignored += 1
        return rows

    def append(self, row: Mapping[str, Any]) -> None:
        """Write one finished episode (opening the log, with its header, on the first row)."""
        if self._sink is None:
            self._open()
        core = _core(row)
        self._sink.write(json.dumps({**core, "key_id": self.id, "check": row_check(self.id, core)}) + "\n")
        self._sink.flush()

    def forget(self, seeds: Iterable[int]) -> None:
        """Drop the rows of `seeds` (atomically), so those episodes run again (e.g. to record them on video)."""
        seeds = set(seeds)
        if not seeds or not self.path.is_file():
            return
        kept = [line for line in self.path.read_text().splitlines()
                if (_parse(line) or {}).get("seed") not in seeds]
        atomic_write_bytes(self.path, "".join(f"{line}\n" for line in kept).encode())
        self.read()

    def _open(self) -> None:
        if not self._was_read:
            self.read()  # learn whether the file already has its header (and refuse another key's file)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        old = self.path.read_bytes() if self.path.is_file() else b""
        if not self._has_header:  # new file, or one from before keys: the header goes first, old lines are kept
            header = json.dumps({"key": self.key, "key_id": self.id}, sort_keys=True).encode() + b"\n"
            atomic_write_bytes(self.path, header + old + (b"\n" if old and not old.endswith(b"\n") else b""))
            self._has_header = True
        elif old and not old.endswith(b"\n"):
            with self.path.open("a") as f:  # a line cut by a kill: close it so new rows start on their own line
                f.write("\n")
        self._sink = self.path.open("a")

    def close(self) -> None:
        if self._sink is not None:
            self._sink.close()
            self._sink = None


def logged_seeds(path: Path) -> set[int]:
    """The seeds a log holds rows for, read without its key or row checks (how far an evaluation has got, for
    `ppsmm bench --status`); empty if there is no log yet. A line a kill cut short is skipped."""
    lines = Path(path).read_text().splitlines() if Path(path).is_file() else []
    return {row["seed"] for line in lines if type((row := _parse(line) or {}).get("seed")) is int}


def _parse(line: str) -> dict | None:
    try:
        entry = json.loads(line)
    except json.JSONDecodeError:
        return None
    return entry if isinstance(entry, dict) else None
