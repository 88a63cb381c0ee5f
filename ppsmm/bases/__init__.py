"""Base policies behind the query-only interface: local checkpoints and a network client, built by `make_base`."""
from ppsmm.bases.factory import make_base
from ppsmm.bases.interface import BasePolicy, Context
from ppsmm.bases.local import LocalBase, default_base_path
from ppsmm.bases.remote import RemoteBase

__all__ = ["BasePolicy", "Context", "LocalBase", "RemoteBase", "default_base_path", "make_base"]
