"""`ppsmm serve-base [--host 127.0.0.1] [--port 8765] [--base CKPT]`: serve the frozen base for velocity queries.

Clients connect with `make_base("ws://HOST:PORT")` or `--base ws://HOST:PORT` (protocol in `ppsmm/bases/server.py`).
Loopback only unless `--allow-remote`; a shared-secret token, when set, comes from `$PPSMM_SERVE_TOKEN`,
`$PPSMM_SERVE_TOKEN_FILE` or `--token-file` (never the command line, where `ps` shows it). Serves until SIGINT or
SIGTERM, then closes every connection and exits 0.
"""
from __future__ import annotations

import argparse
import sys

from ppsmm.bases.auth import TOKEN_ENV, check_bind, is_loopback, read_token
from ppsmm.bases.factory import make_base
from ppsmm.bases.server import BaseServer, ServerLimits, serve_forever, url_of
from ppsmm.commands.errors import CommandError
from ppsmm.commands.options import add_allow_sighted_argument, add_device_argument, add_precision_argument
from ppsmm.precision import precision_name, resolve_device

MAX_PORT = 65535


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    # Loopback by default: anyone who reaches the port can query the base, so exposing it is an explicit choice.
    parser.add_argument("--host", default="127.0.0.1", help="interface to bind (default: loopback only)")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow a non-loopback --host (the base is then reachable from other machines)")
    parser.add_argument("--port", type=int, default=8765, help="TCP port in 1..65535 (0: any free port, printed)")
    parser.add_argument("--base", default=None,
                        help="base to serve: a checkpoint folder or lerobot:PATH (a lerobot flow-matching VLA); "
                             "default: the shipped base")
    add_allow_sighted_argument(parser)
    parser.add_argument("--token-file", default=None, metavar="FILE",
                        help=f"file holding the token clients must present (default: ${TOKEN_ENV} if set)")
    parser.add_argument("--max-batch", type=int, default=256, help="largest batch one request may carry")
    parser.add_argument("--max-connections", type=int, default=8, help="clients served at once; more are refused")
    parser.add_argument("--idle-timeout", type=int, default=300, metavar="SECONDS",
                        help="close a connection that sends nothing for this long (its client reconnects when it "
                             "next asks), so idle clients cannot hold every slot")
    add_device_argument(parser)
    add_precision_argument(parser)


def check_args(args: argparse.Namespace) -> str | None:
    """Validate everything before the base is loaded or a socket is opened; returns the token (None: none)."""
    if not 0 <= args.port <= MAX_PORT:
        raise CommandError(f"--port: expected an integer in 0..{MAX_PORT} (0: any free port), got {args.port}")
    for option, value in (("--max-batch", args.max_batch), ("--max-connections", args.max_connections),
                          ("--idle-timeout", args.idle_timeout)):
        if value < 1:
            raise CommandError(f"{option}: expected an integer >= 1, got {value}")
    check_bind(args.host, args.allow_remote)
    resolve_device(args.device)
    return read_token(args.token_file)


def warn_if_exposed(host: str, token: str | None) -> None:
    if is_loopback(host):
        return
    print(f"warning: serving on {host!r}, reachable from other machines; traffic is unencrypted"
          + ("" if token else f", and anyone can query the base (set ${TOKEN_ENV} or --token-file)"),
          file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    token = check_args(args)
    device = resolve_device(args.device)
    # a movable base is placed on --device
    base = make_base(args.base, args.precision, device, allow_sighted_base=args.allow_sighted_base)
    limits = ServerLimits.for_base(base, max_batch=args.max_batch, max_connections=args.max_connections,
                                   idle_seconds=args.idle_timeout)
    server = BaseServer(base, limits, token=token)
    warn_if_exposed(args.host, token)

    def ready(port: int) -> None:
        print(f"serving base {base.source} (sha256 {base.fingerprint()[:12]}) at {url_of(args.host, port)} "
              f"(max batch {args.max_batch}, max connections {args.max_connections}, "
              f"{precision_name(enabled=base.bf16)} on {device}, {'token required' if token else 'no token'}); "
              "Ctrl-C to stop",
              flush=True)

    try:
        serve_forever(server, args.host, args.port, on_ready=ready)
    except OSError as err:  # e.g. the port is taken
        raise CommandError(f"cannot serve on {args.host}:{args.port}: {err}") from None
    print("base server stopped", flush=True)
    return 0
