"""`make_base(spec)`: the one way callers build a base policy (docs/design.md section 4, `--base`).

A spec is a checkpoint folder (the local base; default: the shipped base) or `SCHEME:...` for a base class in the
`BASES` registry that lists SCHEME in its `schemes` (`ws://HOST:PORT`: a base served by `ppsmm serve-base`). A new
kind of base (e.g. `lerobot:PATH` for a lerobot flow-matching VLA) registers a class with its scheme and a
`from_spec` classmethod; nothing here changes.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import torch

from ppsmm.bases.interface import BasePolicy
from ppsmm.bases.lerobot_vla import LerobotBase  # noqa: F401  (registers the "lerobot" scheme; lerobot loads lazily)
from ppsmm.bases.local import LocalBase, default_base_path
from ppsmm.bases.remote import RemoteBase  # noqa: F401  (registers the "ws" scheme)
from ppsmm.precision import DEFAULT_PRECISION, precision_name, resolve_precision
from ppsmm.provenance import sighted_base
from ppsmm.registry import BASES
from ppsmm.specs import SpecError

# Two characters at least, so a Windows drive letter (C:\...) is never read as a scheme.
SCHEME = re.compile(r"([A-Za-z][A-Za-z0-9+.-]+):")


def scheme_of(spec: str) -> str | None:
    """`"ws"` for `ws://h:1`, None for a folder (an existing folder wins even if its name has a colon)."""
    match = SCHEME.match(spec)
    if match is None or Path(spec).is_dir():
        return None
    return match.group(1).lower()


def known_schemes() -> dict[str, str]:
    """Scheme -> the `BASES` name of the class that handles it."""
    return {scheme: name for name in BASES.names() for scheme in getattr(BASES.get(name), "schemes", ())}


def make_base(spec: str | os.PathLike | None = None, precision: str = DEFAULT_PRECISION,
              device: torch.device | str = "cpu", allow_sighted_base: bool = False) -> BasePolicy:
    """The base a spec names: a checkpoint folder (None or "": the shipped base) or `ws://HOST:PORT`.

    `precision` (`--precision fp32|bf16|auto`, `ppsmm.precision`) is what the base computes in on `device`, where
    a movable base (`BasePolicy.movable`) is placed. A
    served base computes as its server was started: it must be the precision asked for (`auto` follows the
    server), else a SpecError names both, so a served and a local base never give other episodes unnoticed. A spec
    that names nothing usable raises a one-line FileNotFoundError or ValueError that quotes it. A base that reads a
    sensor beyond cameras and robot state (`ppsmm.provenance.sighted_base`: e.g. a lerobot policy trained on a
    dataset with `observation.audio.mics`) is refused with a SpecError naming the feature, unless
    `allow_sighted_base` (`--allow-sighted-base`).
    """
    base = _build(spec, precision, device)
    check_blind(base, allow_sighted_base)
    return base


def _build(spec: str | os.PathLike | None, precision: str, device: torch.device | str) -> BasePolicy:
    bf16 = resolve_precision(precision, device)
    if spec is None or str(spec) == "":
        return LocalBase.from_spec(str(default_base_path()), bf16=bf16).to(device)
    text = os.fspath(spec)
    scheme = scheme_of(text)
    if scheme is None:
        return LocalBase.from_spec(text, bf16=bf16).to(device)
    schemes = known_schemes()
    if scheme not in schemes:
        listed = ", ".join(f"{s}:... ({schemes[s]})" for s in sorted(schemes))
        raise ValueError(f"base {text!r}: unknown scheme {scheme + ':'!r}; expected a checkpoint folder or one of "
                         f"{listed} (write ./{text} for a folder whose name has a colon)")
    base = BASES.get(schemes[scheme]).from_spec(text, bf16=bf16)
    check_served_precision(base, precision, bf16)
    return base.to(device) if base.movable else base


def check_blind(base: BasePolicy, allow_sighted_base: bool) -> None:
    """A base that could already see a sensor the proxies are meant to add is no base to steer with it (paper
    Sec. 3); a one-line SpecError naming the feature unless `allow_sighted_base`."""
    sighted = sighted_base(base)
    if sighted and not allow_sighted_base:
        raise SpecError(f"--base {base.source}: the base reads {', '.join(map(repr, sighted))}, a sensor the "
                        "proxies are meant to add (expected only cameras and observation.state); train it on "
                        "`ppsmm convert --base-view rgb` data, or pass --allow-sighted-base to use it anyway")


def check_served_precision(base: BasePolicy, precision: str, bf16: bool) -> None:
    """A base with a precision of its own (`base.serves_own_precision`: a served base, a lerobot VLA) must compute
    in the precision asked for, unless `precision` is `auto`: what a result records is what ran."""
    if not base.serves_own_precision or precision == "auto" or base.bf16 == bf16:
        return
    theirs, ours = precision_name(enabled=base.bf16), precision_name(enabled=bf16)
    remedy = base.precision_remedy.format(precision=precision)
    raise SpecError(f"--base {base.source}: {base.precision_owner} computes in {theirs}, this command asks for "
                    f"--precision {precision} ({ours}); {remedy}pass --precision {theirs} (or auto, to follow it)")
