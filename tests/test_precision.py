"""One precision policy (`--precision fp32|bf16|auto`, fp32 by default) for every command, local and served bases
alike: what the command asks for is what runs, on any CPU, and no result depends on whether the CPU computes bf16
natively unless `auto` is asked for. `PPSMM_NATIVE_BF16=0|1` stands in for either kind of CPU."""
from __future__ import annotations

import pytest
import torch

from ppsmm import precision
from ppsmm.training import TrainConfig


@pytest.fixture(params=["0", "1"], ids=["no-native-bf16", "native-bf16"])
def native(request, monkeypatch):
    """Run the test as on a CPU without and with native bf16."""
    monkeypatch.setenv(precision.NATIVE_BF16_ENV, request.param)
    return request.param == "1"


def _enabled(context) -> bool:
    with context:
        return torch.is_autocast_enabled("cpu") and torch.get_autocast_dtype("cpu") == torch.bfloat16


def test_the_environment_variable_stands_in_for_the_cpu_and_a_bad_value_is_named(native, monkeypatch):
    assert precision.native_bf16("cpu") is native
    monkeypatch.setenv(precision.NATIVE_BF16_ENV, "yes")
    with pytest.raises(ValueError, match=r"PPSMM_NATIVE_BF16: expected 0 or 1, got 'yes'"):
        precision.native_bf16("cpu")


def test_precision_choices_resolve_the_same_on_any_cpu_but_auto(native):
    assert precision.resolve_precision(None) is False and precision.DEFAULT_PRECISION == "fp32"
    assert precision.resolve_precision("fp32") is False and precision.resolve_precision("bf16") is True
    assert precision.resolve_precision("auto") is native
    with pytest.raises(ValueError, match=r"--precision: expected one of fp32, bf16, auto, got 'fp16'"):
        precision.resolve_precision("fp16")


def test_autocast_runs_what_was_asked_on_any_cpu(native):
    assert _enabled(precision.autocast("cpu", True)) and not _enabled(precision.autocast("cpu", False))
    assert precision.precision_name(enabled=True) == "bf16" and precision.precision_name("cpu") == "fp32"


def test_the_default_training_config_is_fp32_on_any_cpu_and_keys_its_precision(native):
    from ppsmm.provenance import config_key

    assert TrainConfig().bf16 is False
    assert config_key(TrainConfig(bf16=True))["bf16"] is True and config_key(TrainConfig(bf16=False))["bf16"] is False


def test_native_bf16_answers_for_every_device_kind():
    assert isinstance(precision.native_bf16("cpu"), bool)
    assert precision.native_bf16("meta") is False
    if not torch.cuda.is_available():
        assert precision.native_bf16("cuda") is False


def test_the_default_base_and_its_evaluation_key_are_fp32_on_a_cpu_with_native_bf16(native, tiny_base):
    """The failure a new user met on a CPU with AVX512-BF16: the local base ran bf16 by default."""
    from ppsmm.bases import make_base
    from ppsmm.evaluation import machine_of
    from ppsmm.policies import BaseAlone

    base = make_base(str(tiny_base))
    assert base.bf16 is False and base.machine()["precision"] == "fp32"
    assert machine_of(BaseAlone(base, "pick"), "cpu")["precision"] == "fp32"
    assert make_base(str(tiny_base), "auto").bf16 is native and make_base(str(tiny_base), "bf16").bf16 is True


def test_a_served_base_in_another_precision_is_refused_naming_both(native, tiny_base):
    from ppsmm.bases import LocalBase, make_base
    from ppsmm.bases.server import ServerThread
    from ppsmm.specs import SpecError

    served = ServerThread(LocalBase(tiny_base, bf16=True))
    try:
        with pytest.raises(SpecError, match=r"server computes in bf16, this command asks for --precision fp32 "
                                            r"\(fp32\); restart it with `ppsmm serve-base --precision fp32`"):
            make_base(served.url)
        assert make_base(served.url, "bf16").bf16 is True and make_base(served.url, "auto").bf16 is True
    finally:
        served.stop()
    served = ServerThread(LocalBase(tiny_base))
    try:
        client = make_base(served.url)  # fp32 on both sides by default: the same episodes as the local base
        assert client.bf16 is False and client.machine()["precision"] == "fp32"
    finally:
        served.stop()


def test_the_steered_policy_pairs_large_batches_in_bf16_and_small_ones_in_fp32(native, tiny_base, phone_demos):
    import numpy as np

    from ppsmm.bases import LocalBase
    from ppsmm.data import load_dataset
    from ppsmm.methods.pps import Steered
    from ppsmm.methods.shared import build_proxy

    base, data = LocalBase(tiny_base, bf16=True), load_dataset(phone_demos)  # --precision bf16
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
    assert chunk(large) == {torch.bfloat16}  # large ones pair in bf16 where bf16 was asked for


def test_the_local_base_computes_in_fp32_by_default_even_where_bf16_is_native(tiny_base, monkeypatch):
    """The failure a new user met on an AVX512-BF16 CPU, reproduced on any CPU: with bf16 native, the default base
    ran bf16 while `ppsmm serve-base` ran fp32, so a served and a local base gave other episodes."""
    from ppsmm.bases import make_base

    monkeypatch.setattr(precision, "native_bf16", lambda device="cpu": True)
    assert make_base(str(tiny_base)).machine()["precision"] == "fp32"
