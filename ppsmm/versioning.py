"""Which code produced a result: the git commit of the checkout (and whether it had local changes)."""
from __future__ import annotations

import functools
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def git_commit(root: Path = ROOT) -> str:
    """`<sha>` or `<sha>+dirty`; `unknown` outside a git checkout. Changes under `results/` do not count: the
    benchmark rewrites its committed report there while it runs, which says nothing about the code."""
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True,
                             timeout=10).stdout.strip()
        code = ["--", ".", ":(exclude)results"]
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", *code], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@functools.cache
def commit_at_start(root: Path = ROOT) -> str:
    """`git_commit(root)` as it was on this process's first call (the command line makes that call when it
    starts), kept for the process's life: results record the code the process loaded, not a checkout moved
    under a long-running bench since."""
    return git_commit(root)
