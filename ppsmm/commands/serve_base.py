"""`ppsmm serve-base [--host 127.0.0.1] [--port 8765] [--base CKPT]`: serve the frozen base for velocity queries.

Clients connect with `RemoteBase("ws://HOST:PORT")` (protocol in `ppsmm/bases/server.py`). Serves until SIGINT or
SIGTERM, then closes every connection and exits 0.
"""
from __future__ import annotations

import argparse

from ppsmm.bases.local import LocalBase, default_base_path
from ppsmm.bases.server import BaseServer, ServerLimits, serve_forever
from ppsmm.cli import CommandError


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    # Loopback by default: the protocol has no authentication, so exposing it is an explicit choice.
    parser.add_argument("--host", default="127.0.0.1", help="interface to bind (default: loopback only)")
    parser.add_argument("--port", type=int, default=8765, help="TCP port (0: any free port, printed)")
    parser.add_argument("--base", default=None, help="base checkpoint directory (default: the shipped base)")
    parser.add_argument("--max-batch", type=int, default=256, help="largest batch one request may carry")
    parser.add_argument("--bf16", action="store_true",
                        help="run the base under bf16 autocast (~2.6x faster on CPU; fp32 by default, bit-exact)")


def run(args: argparse.Namespace) -> int:
    if args.max_batch < 1:
        raise CommandError(f"--max-batch: expected >= 1, got {args.max_batch}")
    path = args.base or default_base_path()
    base = LocalBase(path, bf16=args.bf16)
    server = BaseServer(base, ServerLimits.for_base(base, max_batch=args.max_batch))

    def ready(port: int) -> None:
        print(f"serving base {path} at ws://{args.host}:{port} (max batch {args.max_batch}, "
              f"{'bf16' if args.bf16 else 'fp32'}); Ctrl-C to stop", flush=True)

    try:
        serve_forever(server, args.host, args.port, on_ready=ready)
    except OSError as err:  # e.g. the port is taken
        raise CommandError(f"cannot serve on {args.host}:{args.port}: {err}") from None
    print("base server stopped", flush=True)
    return 0
