"""`--device cpu|cuda|auto`: parsing, the cuda-absent error before anything is loaded, and the base placed on the
chosen device (CUDA-only checks skip with a reason on a machine without a GPU)."""
from __future__ import annotations

import pytest
import torch

from ppsmm.cli import main
from ppsmm.precision import resolve_device

CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="needs a CUDA GPU; this machine has none")


def test_auto_is_cuda_when_available_else_cpu_and_cpu_is_cpu():
    assert resolve_device("auto").type == ("cuda" if CUDA else "cpu")
    assert resolve_device(None) == resolve_device("auto")
    assert resolve_device("cpu") == torch.device("cpu")


@pytest.mark.parametrize("bad", ["gpu", "tpu", "cuda:x", ""])
def test_an_unknown_device_names_the_choices_and_the_value(bad):
    with pytest.raises(ValueError, match=rf"--device: expected one of auto, cpu, cuda.*got {bad!r}"):
        resolve_device(bad)


@pytest.mark.skipif(CUDA, reason="checks the error of a machine without CUDA")
def test_cuda_without_a_gpu_is_a_clear_error():
    with pytest.raises(ValueError, match="--device cuda: CUDA is not available on this machine"):
        resolve_device("cuda")


@pytest.mark.skipif(CUDA, reason="checks the error of a machine without CUDA")
@pytest.mark.parametrize("command", [
    ["train", "--task", "phone", "--method", "pps", "--data", "nowhere", "--out", "nowhere"],
    ["eval", "--task", "phone", "--method", "base", "--episodes", "1", "--out", "nowhere.json"],
    ["bench", "--tasks", "phone", "--out", "nowhere"],
    ["serve-base", "--port", "0"],
])
def test_every_command_refuses_cuda_without_a_gpu_in_one_line(command, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(command + ["--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert "--device cuda: CUDA is not available" in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # refused before anything was written


def test_a_local_base_on_cpu_answers_as_before(local):
    obs = {k: torch.zeros((1, *s.shape), dtype=getattr(torch, s.dtype)) for k, s in local.sensor_specs.items()}
    x = torch.randn(1, local.action_spec.horizon, local.action_spec.dim)
    k = torch.full((1,), 0.5)
    before = local.velocity(x, k, obs, ["pick up the phone"])
    assert local.to(resolve_device("cpu")).device == torch.device("cpu")
    assert torch.equal(local.velocity(x, k, obs, ["pick up the phone"]), before)


@needs_cuda
def test_a_local_base_on_cuda_matches_cpu_and_returns_where_x_lives(local):
    obs = {k: torch.zeros((1, *s.shape), dtype=getattr(torch, s.dtype)) for k, s in local.sensor_specs.items()}
    x = torch.randn(1, local.action_spec.horizon, local.action_spec.dim)
    k = torch.full((1,), 0.5)
    on_cpu = local.velocity(x, k, obs, ["pick up the phone"])
    try:
        on_gpu = local.to("cuda").velocity(x, k, obs, ["pick up the phone"])
    finally:
        local.to("cpu")
    assert on_gpu.device == x.device
    torch.testing.assert_close(on_gpu, on_cpu, rtol=1e-3, atol=1e-4)
