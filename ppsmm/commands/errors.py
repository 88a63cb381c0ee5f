"""The error a command raises for a user's mistake: printed as one line by `ppsmm.cli`, exit code 2."""
from __future__ import annotations


class CommandError(Exception):
    """A user-facing failure: printed as one line, exit code 2."""
