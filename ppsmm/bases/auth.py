"""Access to a served base: the optional shared-secret token and the loopback-only default.

The token never travels on a command line (where `ps` and shell history would show it): the server and every
client read it from the `PPSMM_SERVE_TOKEN` environment variable, or from a file named by `--token-file` (server)
or `PPSMM_SERVE_TOKEN_FILE` (both). Clients present it as an HTTP `Authorization: Bearer` header in the websocket
handshake, so a client without it is refused before it sees any metadata.
"""
from __future__ import annotations

import ipaddress
import os
import re
from pathlib import Path

TOKEN_ENV = "PPSMM_SERVE_TOKEN"
TOKEN_FILE_ENV = "PPSMM_SERVE_TOKEN_FILE"
TOKEN_PATTERN = re.compile(r"[\x21-\x7e]{8,4096}")  # printable ASCII, no spaces: it travels in an HTTP header


def _checked(token: str, where: str) -> str:
    if not TOKEN_PATTERN.fullmatch(token):
        raise ValueError(f"{where}: expected a token of 8 to 4096 printable ASCII characters without spaces, "
                         f"got {len(token)} characters" + (" (with spaces or non-ASCII)" if token else ""))
    return token


def _from_file(path: Path, where: str) -> str:
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{where} {str(path)!r}: expected a readable UTF-8 token file, got "
                         f"{type(err).__name__}: {getattr(err, 'strerror', None) or err}") from None
    return _checked(text.strip(), f"{where} {str(path)!r}")


def read_token(token_file: Path | str | None = None) -> str | None:
    """The shared secret: from `token_file` if given, else `$PPSMM_SERVE_TOKEN`, else the file named by
    `$PPSMM_SERVE_TOKEN_FILE`; None when none is set (no authentication)."""
    if token_file is not None:
        return _from_file(Path(token_file), "--token-file")
    if os.environ.get(TOKEN_ENV):
        return _checked(os.environ[TOKEN_ENV], f"${TOKEN_ENV}")
    if os.environ.get(TOKEN_FILE_ENV):
        return _from_file(Path(os.environ[TOKEN_FILE_ENV]), f"${TOKEN_FILE_ENV}")
    return None


def is_loopback(host: str) -> bool:
    """True only for names that cannot be reached from another machine (`localhost`, 127.0.0.0/8, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # any other host name (or "" = every interface) may resolve to a public address
        return False


def check_bind(host: str, allow_remote: bool) -> None:
    """Refuse a non-loopback `host` unless the caller opted in: the served base answers anyone who reaches it."""
    if not allow_remote and not is_loopback(host):
        raise ValueError(f"--host: expected a loopback address (127.0.0.1, ::1, localhost), got {host!r}; "
                         "pass --allow-remote to serve the base to other machines (and set a token)")
