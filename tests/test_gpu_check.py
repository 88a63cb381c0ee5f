"""The prepared device check (`python -m ppsmm.benchmarks.gpu`) runs on the CPU too, so it is ready whenever a GPU
machine is lent; its sensor shapes are the tasks' own."""
import json

import pytest

from ppsmm.benchmarks import gpu
from ppsmm.registry import TASKS


@pytest.mark.parametrize("task", sorted(gpu.SPECS))
def test_the_check_builds_each_task_s_sensors_as_the_task_declares_them(task):
    import tasks  # noqa: F401  (registers the tasks)

    cls = TASKS.get(task)
    declared = dict(cls.specs_for(cls.Config()))
    assert {k: (s.modality, tuple(s.shape), s.dtype) for k, s in gpu.SPECS[task].items()} == {
        k: (s.modality, tuple(s.shape), s.dtype) for k, s in declared.items()}


def test_the_device_check_runs_on_the_cpu_and_writes_every_figure(tmp_path, capsys):
    assert gpu.main(["--out", str(tmp_path), "--device", "cpu", "--repeats", "1", "--batches", "1",
                     "--train-batch", "8", "--warmup", "1"]) == 0
    result = json.loads((tmp_path / "gpu.json").read_text())
    assert result["passed"] and result["device"].startswith("cpu") and result["train_batch"] == 8
    assert len(result["checks"]) == 3 * len(gpu.SPECS) and all(v <= gpu.TOLERANCE for v in result["checks"].values())
    for task in gpu.SPECS:
        assert set(result["train_step_ms"][task]) == {"fp32", "bf16"}
        assert set(result["chunk_ms"][task]) == {"constant", "interval:0.5,1"}
        row = result["chunk_ms"][task]["constant"]["batch_1"]
        assert row["base_ms"] > 0 and row["ratio"] == pytest.approx(row["pps_ms"] / row["base_ms"], abs=1e-3)
    assert json.loads(capsys.readouterr().out) == result


def test_cuda_asked_for_without_a_gpu_is_a_one_line_error(tmp_path, capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    with pytest.raises(SystemExit) as exit_:
        gpu.main(["--out", str(tmp_path), "--device", "cuda"])
    assert exit_.value.code == 2 and "CUDA is not available" in capsys.readouterr().err
