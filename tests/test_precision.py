"""bf16 only where the hardware computes it natively: inference autocast is skipped elsewhere (emulated bf16 is
several times slower than fp32), training's precision is what its config (and so its run key) says, and the
default config asks for bf16 exactly where it is native."""
from __future__ import annotations

import pytest
import torch

from ppsmm import precision
from ppsmm.training import TrainConfig


@pytest.fixture(params=[False, True], ids=["emulated", "native"])
def native(request, monkeypatch):
    monkeypatch.setattr(precision, "native_bf16", lambda device="cpu": request.param)
    return request.param


def _enabled(context) -> bool:
    with context:
        return torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16


def test_inference_autocast_only_where_bf16_is_native(native):
    assert _enabled(precision.autocast("cpu", True)) is native
    assert precision.runs_bf16(True, "cpu") is native and not precision.runs_bf16(False, "cpu")
    assert precision.precision_name("cpu") == ("bf16" if native else "fp32")
    assert precision.precision_name("cpu", enabled=False) == "fp32"
    assert not _enabled(precision.autocast("cpu", False))


def test_training_autocast_follows_its_config_on_any_cpu(native):
    assert _enabled(precision.autocast("cpu", True, only_native=False))
    assert not _enabled(precision.autocast("cpu", False, only_native=False))


def test_the_default_training_config_asks_for_bf16_where_it_is_native_and_keys_it():
    from ppsmm.provenance import config_key

    assert TrainConfig().bf16 is precision.native_bf16("cpu")
    assert config_key(TrainConfig(bf16=True))["bf16"] is True and config_key(TrainConfig(bf16=False))["bf16"] is False


def test_native_bf16_answers_for_every_device_kind():
    assert isinstance(precision.native_bf16("cpu"), bool)
    assert precision.native_bf16("meta") is False
    if not torch.cuda.is_available():
        assert precision.native_bf16("cuda") is False


def test_the_steered_policy_pairs_in_bf16_where_native_and_small_batches_in_fp32(native, tiny_base, phone_demos):
    import numpy as np

    from ppsmm.bases import LocalBase
    from ppsmm.data import load_dataset
    from ppsmm.methods.pps import Steered
    from ppsmm.methods.shared import build_proxy

    base, data = LocalBase(tiny_base, bf16=True), load_dataset(phone_demos)
    torch.manual_seed(1)
    task, ref = build_proxy(data.sensor_specs, base), build_proxy(data.sensor_specs, base)
    steered = Steered(base, data.instruction, task, ref, 0.4, bf16=True)
    seen = []
    for dtype, expert in list(steered._paired.items()):  # record which paired expert each chunk calls
        steered._paired[dtype] = lambda *a, _d=dtype, _e=expert: (seen.append(_d), _e(*a))[1]

    def chunk(batch: int) -> set:
        seen.clear()
        steered.act(data.observation(np.arange(batch) % data.num_frames),
                    torch.randn(batch, 15, 4, generator=torch.Generator().manual_seed(2)))
        return set(seen)

    large = max(Steered.PAIRED_BF16_MIN_BATCH, Steered.PAIRED_FP32_MAX_BATCH)
    assert chunk(1) == {torch.float32}  # small batches pair in fp32 everywhere
    assert chunk(large) == ({torch.bfloat16} if native else set())  # large ones: bf16 pairs, fp32 makes two calls
