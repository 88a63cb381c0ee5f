"""Shared test set-up: deterministic, single-threaded, headless, offline."""
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from pathlib import Path  # noqa: E402

import torch  # noqa: E402

torch.set_num_threads(1)

import pytest  # noqa: E402

TINY_BASE_SIZE = ("--width", "128", "--depth", "2")
"""The tests' base: the shipped base's modules and code path at half its width and depth (256 wide, 4 layers):
every evaluation and training in the tests runs its forward passes, and at full size they were ~80 s of the
default tier's ~400. The shipped base itself is evaluated by tests/test_schemas.py and trained against by
tests/test_marble_probe.py."""
TINY_BASE_ENV = "PPSMM_TESTS_TINY_BASE"
"""The `tiny_base` folder a parent test run already built (`tests/test_float_paths.py`): reused, not rebuilt."""
PHONE_DEMOS_ENV = "PPSMM_TESTS_PHONE_DEMOS"
"""The same for `phone_demos` (collecting them is no different on another float path)."""


@pytest.fixture(scope="session")
def tiny_base(tmp_path_factory):
    """A real base from `ppsmm pretrain-base` on tiny settings (2 demos of one suite task, 3 steps, TINY_BASE_SIZE):
    the shipped base's architecture and code path at half its size, in ~10 s."""
    from ppsmm.cli import main

    given = os.environ.get(TINY_BASE_ENV)
    if given:  # a test that reruns tests in a fresh interpreter hands them its own (pretraining has one float path)
        return Path(given)
    out = tmp_path_factory.mktemp("tiny_base")
    assert main(["pretrain-base", "--out", str(out), "--episodes-per-task", "2", "--steps", "3", "--batch-size", "8",
                 *TINY_BASE_SIZE, "--tasks", "pre-phone-lift-blue", "--workers", "1"]) == 0
    return out / "model"


@pytest.fixture(scope="session")
def phone_demos(tmp_path_factory):
    """Two scripted Phone demos written by `ppsmm collect`."""
    from ppsmm.cli import main

    given = os.environ.get(PHONE_DEMOS_ENV)
    if given:  # as TINY_BASE_ENV: a parent run's demos, for the tests it reruns in a fresh interpreter
        return Path(given)

    out = tmp_path_factory.mktemp("phone_demos") / "phone"
    assert main(["collect", "--task", "phone", "--episodes", "2", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def local(tiny_base):
    """The tiny base, loaded in fp32 (bit-exact against a served copy)."""
    from ppsmm.bases import LocalBase

    return LocalBase(tiny_base, bf16=False)


@pytest.fixture(scope="module")
def server(local):
    """`local` served on a free loopback port in a background thread."""
    from ppsmm.bases.server import ServerThread

    running = ServerThread(local)
    yield running
    running.stop()


@pytest.fixture(scope="session")
def vlm_dir(tmp_path_factory):
    """The SmolVLM folder `ppsmm make-tiny-vlm` writes (config, processor, tokenizer, random weights), in ~2 s."""
    pytest.importorskip("num2words", reason="SmolVLA's processor needs num2words (lerobot[smolvla])")
    from ppsmm.bases.tiny_vlm import write_tiny_vlm

    out = tmp_path_factory.mktemp("smolvlm")
    write_tiny_vlm(out)
    return out
