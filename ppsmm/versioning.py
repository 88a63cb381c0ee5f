"""Which code produced a result: the git commit of the checkout (and whether it had local changes)."""
from __future__ import annotations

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
