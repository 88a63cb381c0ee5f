"""Atomic writes (ppsmm/checkpoint.py): the file appears whole or not at all, with the permissions the umask gives."""
from __future__ import annotations

import os
import stat

import pytest

from ppsmm.checkpoint import atomic_write_bytes, read_json, write_json


@pytest.fixture
def restore_umask():
    saved = os.umask(0o022)
    os.umask(saved)
    yield
    os.umask(saved)


@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)],
                         ids=["022", "002", "077"])
def test_atomic_writes_respect_the_umask(tmp_path, restore_umask, mask, mode):
    os.umask(mask)
    atomic_write_bytes(tmp_path / "a.bin", b"x")
    write_json(tmp_path / "sub" / "b.json", {"k": 1})
    assert stat.S_IMODE((tmp_path / "a.bin").stat().st_mode) == mode
    assert stat.S_IMODE((tmp_path / "sub" / "b.json").stat().st_mode) == mode


def test_atomic_write_replaces_and_leaves_no_temporary(tmp_path):
    write_json(tmp_path / "c.json", {"k": 1})
    write_json(tmp_path / "c.json", {"k": 2})
    assert read_json(tmp_path / "c.json") == {"k": 2}
    assert [p.name for p in tmp_path.iterdir()] == ["c.json"]
