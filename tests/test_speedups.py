"""The CPU training speed-ups change kernels, not maths: eval mode stays bit-identical, training stays close."""
from __future__ import annotations

import pytest
import torch

import encoders  # noqa: F401
from encoders import rgb
from ppsmm import ENCODERS
from ppsmm.models import action_expert
from ppsmm.models.action_expert import ActionExpert, ExpertConfig


def _run(fn, flag_owner, flag: str, value: bool):
    old = getattr(flag_owner, flag)
    setattr(flag_owner, flag, value)
    try:
        return fn()
    finally:
        setattr(flag_owner, flag, old)


def _expert_out(expert, x, k, cond):
    with torch.autocast("cpu", dtype=torch.bfloat16):
        return expert(x, k, cond).float()


@pytest.fixture(scope="module")
def expert_inputs():
    torch.manual_seed(0)
    expert = ActionExpert(4, 15, ExpertConfig(width=32, depth=2, heads=2))
    return expert, torch.randn(6, 15, 4), torch.rand(6), torch.randn(6, 5, 32)


def test_inference_is_bit_identical_with_and_without_the_speedups(expert_inputs):
    expert, x, k, cond = expert_inputs
    image_encoder = ENCODERS.get("rgb")((64, 64, 3)).eval()
    image = image_encoder.fake_input(4)
    expert.eval()
    try:
        on = _run(lambda: _expert_out(expert, x, k, cond), action_expert, "CPU_BF16_MATH_ATTENTION", True)
        off = _run(lambda: _expert_out(expert, x, k, cond), action_expert, "CPU_BF16_MATH_ATTENTION", False)
        assert torch.equal(on, off)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            on = _run(lambda: image_encoder(image), rgb.RGBEncoder, "contiguous_nchw", True)
            off = _run(lambda: image_encoder(image), rgb.RGBEncoder, "contiguous_nchw", False)
        assert torch.equal(on, off)
    finally:
        expert.train()


def test_training_forward_stays_close_and_uses_the_math_kernel(expert_inputs):
    expert, x, k, cond = expert_inputs
    on = _run(lambda: _expert_out(expert, x, k, cond), action_expert, "CPU_BF16_MATH_ATTENTION", True)
    off = _run(lambda: _expert_out(expert, x, k, cond), action_expert, "CPU_BF16_MATH_ATTENTION", False)
    assert torch.allclose(on, off, atol=5e-2), (on - off).abs().max()
    kernel = lambda training: type(action_expert.attention_kernel(x, training)).__name__  # noqa: E731
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert kernel(True) != "nullcontext" and kernel(False) == "nullcontext"  # eval mode: the default kernel
    assert kernel(True) == "nullcontext"  # fp32: the default kernel


def test_the_legacy_step_turns_off_every_declared_speedup_of_every_registered_encoder_and_restores_them():
    from encoders import pointcloud
    from ppsmm.benchmarks.train_step import encoder_speedups, legacy_step

    class Plugin(rgb.RGBEncoder):  # a user encoder with a speed-up of its own, beside the one it inherits
        fused: bool = True
        cpu_speedups = (*rgb.RGBEncoder.cpu_speedups, "fused")

    with ENCODERS.temporary("test-fused-rgb", Plugin):
        flags = encoder_speedups()
        assert (rgb.RGBEncoder, "contiguous_nchw") in flags and (Plugin, "fused") in flags
        assert (pointcloud.PointCloudEncoder, "pool_before_last_relu") in flags
        assert (Plugin, "contiguous_nchw") not in flags  # the flag lives on the class that defines it
        with legacy_step():
            assert not any(getattr(owner, attr) for owner, attr in flags)
            assert not action_expert.CPU_BF16_MATH_ATTENTION and not Plugin.contiguous_nchw
        assert all(getattr(owner, attr) for owner, attr in flags) and action_expert.CPU_BF16_MATH_ATTENTION
